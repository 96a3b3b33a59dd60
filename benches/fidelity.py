"""Fidelity of offsafe's locomotion robots to gymnasium v5 on MuJoCo, measured.

    python3 -m venv /tmp/peerenv && /tmp/peerenv/bin/pip install "gymnasium[mujoco]==1.4.0" maturin==1.16.0
    VIRTUAL_ENV=/tmp/peerenv /tmp/peerenv/bin/maturin develop --release -m python/Cargo.toml
    /tmp/peerenv/bin/python benches/fidelity.py [--states 20] [--episodes 100] > results/fidelity-mujoco.md

Two measurements per robot, printed as markdown:

1. Open-loop divergence. offsafe's env is reset (seed s), its generalized state (the observation
   with `include_x_position`, which is MuJoCo's qpos and qvel in gymnasium's order) is written into
   MuJoCo's model with `set_state`, and both apply the same action sequence: uniform random
   actions, and the actions the zoo's expert takes in offsafe, replayed. After 1, 10 and 100 env
   steps the table gives the RMS difference of the hinge angles (rad) and hinge velocities (rad/s)
   over every hinge and start state, beside the RMS change of the angles in MuJoCo over the same
   horizon (the size of the motion the error is compared with). Horizons an episode does not
   reach in both simulators (a fall ends it) are left out and counted.
2. The random policy's episodes: return and length (mean ± std over `--episodes` episodes, seeds
   0…), offsafe beside MuJoCo.

Both simulators start every comparison from the same state, so the divergence is the dynamics'
(contact, solver, integrator), not the reset distributions'.
"""

import argparse
import statistics

import gymnasium as gym
import numpy as np

import offsafe  # noqa: F401  (registers offsafe/<id>-v0)

# (offsafe id, gymnasium id, number of root qpos entries, number of root qvel entries)
ROBOTS = [("HalfCheetah", "HalfCheetah-v5", 3, 3), ("Hopper", "Hopper-v5", 3, 3),
          ("Walker2d", "Walker2d-v5", 3, 3), ("Ant", "Ant-v5", 7, 6), ("Swimmer", "Swimmer-v5", 3, 3)]
HORIZONS = (1, 10, 100)
ZOO = "datasets/policies/{}/expert"


def make_peer(env_id, **kwargs):
    if env_id.startswith("Ant"):
        kwargs["include_cfrc_ext_in_observation"] = False
    return gym.make(env_id, **kwargs)


def hinge_state(data, root_q, root_v):
    return np.array(data.qpos[root_q:]), np.array(data.qvel[root_v:])


def divergence(ours, theirs, root_q, root_v, seeds, actions_for):
    """Per horizon: lists of (angle error², velocity error², MuJoCo angle change²) per hinge."""
    mine = gym.make(f"offsafe/{ours}-v0", include_x_position=True)
    peer = make_peer(theirs, reset_noise_scale=0.0)  # the start state is offsafe's, set below
    nq = peer.unwrapped.model.nq
    out = {h: ([], [], []) for h in HORIZONS}
    cut = 0
    for s in seeds:
        obs, _ = mine.reset(seed=s)
        peer.reset(seed=s)
        q0 = np.asarray(obs[:nq], dtype=np.float64)
        peer.unwrapped.set_state(q0, np.asarray(obs[nq:], dtype=np.float64))
        start_q, _ = hinge_state(peer.unwrapped.data, root_q, root_v)
        actions = actions_for(mine, obs, s)
        for t, a in enumerate(actions, start=1):
            obs, _, term_m, trunc_m, _ = mine.step(a)
            _, _, term_p, trunc_p, _ = peer.step(a)
            if t in out:
                pq, pv = hinge_state(peer.unwrapped.data, root_q, root_v)
                mq, mv = np.asarray(obs[root_q:nq], np.float64), np.asarray(obs[nq + root_v:], np.float64)
                out[t][0].extend((mq - pq) ** 2)
                out[t][1].extend((mv - pv) ** 2)
                out[t][2].extend((pq - start_q) ** 2)
            if term_m or term_p or trunc_m or trunc_p:
                cut += sum(1 for h in HORIZONS if h > t)
                break
    return out, cut


def random_actions(seed, dim, n=max(HORIZONS)):
    return np.random.default_rng(10_000 + seed).uniform(-1, 1, size=(n, dim)).astype(np.float32)


def zoo_actions(policy):
    def run(env, obs, seed):
        # The expert's closed-loop actions in offsafe (plain observation: drop x, and y for Ant).
        probe = gym.make(env.spec.id)
        o, _ = probe.reset(seed=seed)
        acts = []
        for _ in range(max(HORIZONS)):
            a = policy(o)
            acts.append(a)
            o, _, term, trunc, _ = probe.step(a)
            if term or trunc:
                break
        return acts
    return run


def random_episodes(env, episodes):
    returns, lengths = [], []
    for s in range(episodes):
        env.reset(seed=s)
        rng = np.random.default_rng(20_000 + s)
        ret, n, done = 0.0, 0, False
        while not done:
            a = rng.uniform(env.action_space.low, env.action_space.high).astype(env.action_space.dtype)
            _, r, term, trunc, _ = env.step(a)
            ret += r
            n += 1
            done = term or trunc
        returns.append(ret)
        lengths.append(n)
    return returns, lengths


def rms(xs):
    return float(np.sqrt(np.mean(xs))) if xs else float("nan")


def ms(xs):
    return f"{statistics.fmean(xs):.1f} ± {statistics.pstdev(xs):.1f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=20, help="start states per robot and action source")
    parser.add_argument("--episodes", type=int, default=100, help="random-policy episodes per simulator")
    args = parser.parse_args()
    import mujoco

    print("# Fidelity of the locomotion robots to gymnasium v5 on MuJoCo")
    print()
    print("Generated by `benches/fidelity.py` (its docstring says how to set up the peer); the command:")
    print()
    print(f"    python benches/fidelity.py --states {args.states} --episodes {args.episodes} > results/fidelity-mujoco.md")
    print()
    print("Open-loop divergence: both simulators start from offsafe's reset state (seed s) and apply the same "
          "actions; RMS over every hinge and start state after 1, 10 and 100 env steps, beside the RMS change "
          "of MuJoCo's hinge angles over the same horizon (the size of the motion the error compares with).")
    print()
    print(f"gymnasium {gym.__version__}, mujoco {mujoco.__version__}; {args.states} start states "
          f"(seeds 0–{args.states - 1}) per robot and action source, {args.episodes} random episodes per simulator.")
    print()
    print("| robot | actions | steps | hinge angle RMS error (rad) | hinge velocity RMS error (rad/s) "
          "| MuJoCo's RMS angle change (rad) | horizons cut by a fall |")
    print("|---|---|---:|---:|---:|---:|---:|")
    seeds = range(args.states)
    for ours, theirs, root_q, root_v in ROBOTS:
        sources = [("random", lambda env, obs, s: random_actions(s, env.action_space.shape[0]))]
        try:
            sources.append(("zoo expert", zoo_actions(offsafe.load_policy(ZOO.format(ours)))))
        except Exception:  # no zoo expert for this robot (Swimmer)
            pass
        for name, source in sources:
            out, cut = divergence(ours, theirs, root_q, root_v, seeds, source)
            for h in HORIZONS:
                da, dv, ch = out[h]
                cut_cell = str(cut) if h == HORIZONS[-1] else ""
                print(f"| {ours} | {name} | {h} | {rms(da):.4f} | {rms(dv):.3f} | {rms(ch):.4f} | {cut_cell} |")
    print()
    print("The random policy's episodes (uniform actions, seeds 0…, mean ± std):")
    print()
    print("| robot | offsafe random return | MuJoCo random return | offsafe episode length | MuJoCo episode length |")
    print("|---|---:|---:|---:|---:|")
    for ours, theirs, _, _ in ROBOTS:
        mr, ml = random_episodes(gym.make(f"offsafe/{ours}-v0"), args.episodes)
        pr, pl = random_episodes(make_peer(theirs), args.episodes)
        print(f"| {ours} | {ms(mr)} | {ms(pr)} | {ms(ml)} | {ms(pl)} |")


if __name__ == "__main__":
    main()
