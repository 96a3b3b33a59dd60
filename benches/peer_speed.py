"""offsafe against its peers, side by side: locomotion steps/s against gymnasium v5 on MuJoCo and
a CQL update at CORL's sizes against PyTorch, interleaved in one process tree on one pinned core.

    python3 -m venv /tmp/peerenv && /tmp/peerenv/bin/pip install "gymnasium[mujoco]==1.4.0" torch==2.15.0
    cargo build --release && /tmp/peerenv/bin/python benches/peer_speed.py [--reps 3] [--core 1]

Each repetition times the peer and then offsafe, so both see the same machine load; the table
gives every repetition's rate and the median of the per-repetition ratios (offsafe / peer).
Without gymnasium[mujoco] or torch the peer column says "absent" and only offsafe's rates print.

Like is compared with like:
- environments: uniform random actions, resets included, one thread. The peer is gymnasium's
  Python loop over MuJoCo; offsafe's is `offsafe rollout --threads 1` (the Rust loop a dataset
  collection runs) and, when the `offsafe` Python package is importable, the same gymnasium loop
  over `gymnasium.make("offsafe/<id>-v0")`. Ant is compared at 27 observation dimensions
  (gymnasium's `include_cfrc_ext_in_observation=False`), offsafe's layout.
- CQL: one gradient step of actor, α and twin critics, batch 256, obs 17, act 6, 3×256 layers,
  10 uniform + 10 policy + 10 next-policy actions in the log-sum-exp (CORL's `cql.py`), one
  thread; offsafe's rate is `cargo bench --bench algorithms -- "CQL (CORL sizes)"`'s 1-thread
  column.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = [("HalfCheetah", "HalfCheetah-v5"), ("Hopper", "Hopper-v5"), ("Walker2d", "Walker2d-v5"),
          ("Ant", "Ant-v5"), ("Swimmer", "Swimmer-v5")]


def offsafe_binary():
    env = os.environ.get("OFFSAFE_BIN")
    if env:
        return env
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    path = target / "release" / "offsafe"
    if not path.exists():
        sys.exit(f"no offsafe binary at {path}: run `cargo build --release` or set OFFSAFE_BIN")
    return str(path)


def peer_env_rate(gym, env_id, steps, seed):
    kwargs = {"include_cfrc_ext_in_observation": False} if env_id.startswith("Ant") else {}
    env = gym.make(env_id, **kwargs)
    return gym_loop_rate(env, steps, seed)


def gym_loop_rate(env, steps, seed):
    import numpy as np

    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(steps, low.shape[0])).astype(env.action_space.dtype)
    start = time.perf_counter()
    env.reset(seed=seed)
    episode = 0
    for t in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[t])
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def offsafe_rollout_rate(binary, env_id, episodes):
    out = subprocess.run([binary, "rollout", "--env", env_id, "--episodes", str(episodes), "--threads", "1",
                          "--json"], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["steps_per_second"]


def torch_cql_rate(torch, seconds):
    """One CORL-style CQL update (actor, α, twin critics with the conservative term), repeated."""
    nn = torch.nn
    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs_dim, act_dim, batch, n_actions, hidden = 17, 6, 256, 10, 256

    def mlp(i, o):
        return nn.Sequential(nn.Linear(i, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                             nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, o))

    actor = mlp(obs_dim, 2 * act_dim)
    critics = [mlp(obs_dim + act_dim, 1) for _ in range(2)]
    targets = [mlp(obs_dim + act_dim, 1) for _ in range(2)]
    for t, c in zip(targets, critics):
        t.load_state_dict(c.state_dict())
    log_alpha = torch.zeros(1, requires_grad=True)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=3e-5)
    alpha_opt = torch.optim.Adam([log_alpha], lr=3e-5)
    critic_opt = torch.optim.Adam([p for c in critics for p in c.parameters()], lr=3e-4)
    s, s2 = torch.randn(batch, obs_dim), torch.randn(batch, obs_dim)
    a, r, d = torch.rand(batch, act_dim) * 2 - 1, torch.randn(batch, 1), torch.zeros(batch, 1)

    def policy(obs):
        mean, log_std = actor(obs).chunk(2, -1)
        std = log_std.clamp(-5, 2).exp()
        pre = mean + std * torch.randn_like(mean)
        act = torch.tanh(pre)
        logp = (-0.5 * ((pre - mean) / std) ** 2 - std.log() - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1)
        logp = logp - (2 * (torch.log(torch.tensor(2.0)) - pre - nn.functional.softplus(-2 * pre))).sum(-1)
        return act, logp

    def q(net, obs, act):
        return net(torch.cat([obs, act], -1)).squeeze(-1)

    def update():
        pi, logp = policy(s)
        alpha_loss = -(log_alpha * (logp.detach() - act_dim)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        alpha = log_alpha.exp().detach()
        actor_loss = (alpha * logp - torch.min(q(critics[0], s, pi), q(critics[1], s, pi))).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        with torch.no_grad():
            a2, logp2 = policy(s2)
            target = r.squeeze(-1) + 0.99 * (1 - d.squeeze(-1)) * torch.min(q(targets[0], s2, a2), q(targets[1], s2, a2))
            rep = lambda x: x.unsqueeze(1).repeat(1, n_actions, 1).view(batch * n_actions, -1)
            s_rep, s2_rep = rep(s), rep(s2)
            rand_a = torch.rand(batch * n_actions, act_dim) * 2 - 1
            cur_a, cur_logp = policy(s_rep)
            next_a, next_logp = policy(s2_rep)
        loss = 0
        for c in critics:
            q_data = q(c, s, a)
            q_rand = q(c, s_rep, rand_a).view(batch, n_actions) - act_dim * torch.log(torch.tensor(0.5))
            q_cur = q(c, s_rep, cur_a).view(batch, n_actions) - cur_logp.view(batch, n_actions)
            q_next = q(c, s_rep, next_a).view(batch, n_actions) - next_logp.view(batch, n_actions)
            lse = torch.logsumexp(torch.cat([q_rand, q_cur, q_next], 1), 1)
            loss = loss + 0.5 * ((q_data - target) ** 2).mean() + 10.0 * (lse - q_data).mean()
        critic_opt.zero_grad()
        loss.backward()
        critic_opt.step()
        with torch.no_grad():
            for t, c in zip(targets, critics):
                for tp, cp in zip(t.parameters(), c.parameters()):
                    tp.mul_(0.995).add_(0.005 * cp)

    update()  # warm up
    start, n = time.perf_counter(), 0
    while time.perf_counter() - start < seconds or n < 2:
        update()
        n += 1
    return n / (time.perf_counter() - start)


def offsafe_cql_rate(seconds):
    cargo = shutil.which("cargo")
    if cargo is None:
        return None
    env = dict(os.environ, OFFSAFE_BENCH_SECS=str(seconds))
    out = subprocess.run([cargo, "bench", "-q", "--bench", "algorithms", "--", "CQL (CORL"], cwd=ROOT, env=env,
                         check=True, capture_output=True, text=True).stdout
    row = next(line for line in out.splitlines() if line.startswith("CQL (CORL sizes)"))
    return float(row[len("CQL (CORL sizes)"):].split()[0])


def fmt(rates):
    if not rates:
        return "absent"
    return " / ".join(f"{x:,.1f}" if x < 100 else f"{x:,.0f}" for x in rates)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--core", type=int, default=None, help="pin this process tree to one core")
    parser.add_argument("--steps", type=int, default=20_000, help="environment steps per repetition")
    parser.add_argument("--cql-seconds", type=float, default=10.0)
    parser.add_argument("--skip-cql", action="store_true")
    args = parser.parse_args()
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})
    binary = offsafe_binary()
    try:
        import gymnasium as gym
        import mujoco  # noqa: F401
    except ImportError:
        gym = None
    try:
        import torch
    except ImportError:
        torch = None
    try:
        import offsafe  # noqa: F401  (registers offsafe/<id>-v0)
        has_package = gym is not None
    except ImportError:
        has_package = False

    print(f"peers: gymnasium[mujoco] {'present' if gym else 'absent'}, torch {'present' if torch else 'absent'}, "
          f"offsafe Python package {'present' if has_package else 'absent'}; {args.reps} interleaved repetitions, "
          f"core {args.core if args.core is not None else 'any'}")
    print()
    print("| what | peer | offsafe | median ratio |")
    print("|---|---:|---:|---:|")
    for ours, theirs in ROBOTS:
        peer, rust, python = [], [], []
        for rep in range(args.reps):
            if gym is not None:
                peer.append(peer_env_rate(gym, theirs, args.steps, 1000 * rep))
            rust.append(offsafe_rollout_rate(binary, ours, max(1, args.steps // 1000)))
            if has_package:
                python.append(gym_loop_rate(gym.make(f"offsafe/{ours}-v0"), args.steps, 1000 * rep))
        ratio = f"{statistics.median(r / p for r, p in zip(rust, peer)):.2f}×" if peer else "—"
        print(f"| {ours} steps/s, Rust loop vs {theirs} | {fmt(peer)} | {fmt(rust)} | {ratio} |")
        if has_package:
            ratio = f"{statistics.median(r / p for r, p in zip(python, peer)):.2f}×" if peer else "—"
            print(f"| {ours} steps/s, gymnasium loop over offsafe vs {theirs} | {fmt(peer)} | {fmt(python)} | {ratio} |")
        sys.stdout.flush()
    if not args.skip_cql:
        peer, ours = [], []
        for _ in range(args.reps):
            if torch is not None:
                peer.append(torch_cql_rate(torch, args.cql_seconds))
            rate = offsafe_cql_rate(args.cql_seconds)
            if rate is not None:
                ours.append(rate)
        ratio = f"{statistics.median(o / p for o, p in zip(ours, peer)):.2f}×" if peer and ours else "—"
        print(f"| CQL updates/s, CORL sizes, 1 thread (torch {torch.__version__ if torch else 'absent'}) "
              f"| {fmt(peer)} | {fmt(ours)} | {ratio} |")


if __name__ == "__main__":
    main()
