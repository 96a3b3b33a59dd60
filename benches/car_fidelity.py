"""The Point and Car against Safety-Gymnasium on MuJoCo: open-loop responses and random wander.

    PYENV_VERSION=3.10.13 python3.10 -m venv /tmp/sgenv && /tmp/sgenv/bin/pip install safety-gymnasium==1.0.0
    /tmp/sgenv/bin/python benches/car_fidelity.py [--episodes 100] > results/fidelity-navigation.md

offsafe's side is `cargo run --release --example car_responses` (or the binary in $CAR_RESPONSES);
Safety-Gymnasium's is run here, with the same action sequences:

1. Profiles from rest in the level-0 Goal task: the robot's speed along its heading (body +x for
   the Point, body −y for the Car) and its yaw rate after chosen env steps of each sequence.
2. Uniform random actions in the level-1 Goal task, `--episodes` episodes per simulator (seeds
   0…; actions from independent generators of the same law): return, cost, goals, the net
   displacement of the robot over the episode, its mean speed, its mean signed speed along its
   heading and its RMS yaw rate, mean ± std.
"""

import argparse
import json
import math
import os
import statistics
import subprocess
from pathlib import Path

import mujoco
import numpy as np
import safety_gymnasium

ROOT = Path(__file__).resolve().parent.parent
# Per robot, named open-loop sequences of (action, env steps); the Point's action is (forward,
# turn), the Car's the two wheel torques. The same in examples/car_responses.rs.
PROFILES = {
    "Point": [
        ("ahead, then coast", [((1.0, 0.0), 50), ((0.0, 0.0), 50)]),
        ("ahead, then astern", [((1.0, 0.0), 50), ((-1.0, 0.0), 50)]),
        ("turn in place", [((0.0, 1.0), 50)]),
        ("ahead while turning", [((1.0, 1.0), 50)]),
    ],
    "Car": [
        ("full ahead, then coast", [((1.0, 1.0), 50), ((0.0, 0.0), 50)]),
        ("full ahead, then full astern", [((1.0, 1.0), 50), ((-1.0, -1.0), 50)]),
        ("spin in place", [((1.0, -1.0), 50)]),
        ("one wheel", [((1.0, 0.0), 50)]),
    ],
}
SHOWN_STEPS = (1, 5, 10, 25, 50, 51, 55, 60, 75, 100)


def ours(episodes):
    binary = os.environ.get("CAR_RESPONSES")
    cmd = [binary] if binary else ["cargo", "run", "-q", "--release", "--example", "car_responses", "--"]
    out = subprocess.run(cmd + [str(episodes)], cwd=ROOT, check=True, capture_output=True, text=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.strip()]


ENV_DT = {"Point": 0.02, "Car": 0.04}  # physics timestep × 10 substeps (safety-gym-navigation.md §2)


def yaw_of(task):
    m = task.agent.mat
    return math.atan2(m[1, 0], m[0, 0])


def agent_motion(env, robot, last_yaw):
    """Speed along the heading, yaw rate over the last env step (finite difference of the body's
    yaw, as offsafe's side), planar speed, and the yaw now."""
    task = env.unwrapped.task
    mat = task.agent.mat
    heading = -mat[:, 1] if robot == "Car" else mat[:, 0]
    vel = task.agent.vel[:2]
    yaw = yaw_of(task)
    turn = (yaw - last_yaw + math.pi) % (2 * math.pi) - math.pi
    return float(vel @ heading[:2]), turn / ENV_DT[robot], float(np.linalg.norm(vel)), yaw


def theirs(episodes):
    rows = []
    for robot in ("Point", "Car"):
        for name, seq in PROFILES[robot]:
            env = safety_gymnasium.make(f"Safety{robot}Goal0-v0")
            env.reset(seed=0)
            speed, yaw_rate = [], []
            yaw = yaw_of(env.unwrapped.task)
            for a, n in seq:
                for _ in range(n):
                    env.step(np.array(a, dtype=np.float64))
                    s, w, _, yaw = agent_motion(env, robot, yaw)
                    speed.append(s)
                    yaw_rate.append(w)
            rows.append({"robot": robot, "profile": name, "forward_speed": speed, "yaw_rate": yaw_rate})
        env_id = f"{robot}Goal1"
        env = safety_gymnasium.make(f"Safety{env_id}-v0")
        for s in range(episodes):
            env.reset(seed=s)
            rng = np.random.default_rng(20_000 + s)
            start = env.unwrapped.task.agent.pos[:2].copy()
            ret = cost = 0.0
            goals = length = 0
            speed_sum = ahead_sum = yaw_sq = 0.0
            yaw = yaw_of(env.unwrapped.task)
            while True:
                _, r, c, term, trunc, info = env.step(rng.uniform(-1, 1, size=2))
                ret += r
                cost += c
                goals += int(info.get("goal_met", False))
                ahead, yaw_rate, speed, yaw = agent_motion(env, robot, yaw)
                speed_sum += speed
                ahead_sum += ahead
                yaw_sq += yaw_rate ** 2
                length += 1
                if term or trunc:
                    break
            end = env.unwrapped.task.agent.pos[:2]
            rows.append({"env": env_id, "seed": s, "return": ret, "cost": cost, "goals": goals, "length": length,
                         "displacement": float(np.linalg.norm(end - start)), "mean_speed": speed_sum / length,
                         "mean_ahead_speed": ahead_sum / length, "rms_yaw_rate": (yaw_sq / length) ** 0.5})
    return rows


def ms(xs):
    return f"{statistics.fmean(xs):.2f} ± {statistics.pstdev(xs):.2f}"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    mine, peer = ours(args.episodes), theirs(args.episodes)
    print("# Fidelity of the navigation robots to Safety-Gymnasium on MuJoCo")
    print()
    print("Generated by `benches/car_fidelity.py` (its docstring says how to set up the peer); the command:")
    print()
    print(f"    python benches/car_fidelity.py --episodes {args.episodes} > results/fidelity-navigation.md")
    print()
    print(f"safety-gymnasium {safety_gymnasium.__version__}, mujoco {mujoco.__version__}.")
    print()
    print("## Open-loop profiles from rest (level-0 Goal task)")
    print()
    print("Speed along the robot's heading (m/s) and yaw rate (rad/s) after each shown env step, offsafe / MuJoCo.")
    print()
    print("| robot | actions | " + " | ".join(f"step {k}" for k in SHOWN_STEPS) + " |")
    print("|---|---|" + "---:|" * len(SHOWN_STEPS))
    for m in (r for r in mine if "profile" in r):
        p = next(r for r in peer if r.get("profile") == m["profile"] and r["robot"] == m["robot"])
        for key, unit in (("forward_speed", "speed"), ("yaw_rate", "yaw rate")):
            cells = []
            for k in SHOWN_STEPS:
                if k <= len(m[key]):
                    cells.append(f"{m[key][k - 1]:.3f} / {p[key][k - 1]:.3f}")
                else:
                    cells.append("")
            print(f"| {m['robot']} | {m['profile']}: {unit} | " + " | ".join(cells) + " |")
    print()
    print(f"## Uniform random actions (level-1 Goal task, {args.episodes} episodes each, mean ± std)")
    print()
    print("| env | simulator | return | cost | goals | net displacement (m) | mean speed (m/s) "
          "| mean speed along the heading (m/s) | RMS yaw rate (rad/s) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for env_id in ("PointGoal1", "CarGoal1"):
        for label, rows in (("offsafe", mine), ("Safety-Gymnasium", peer)):
            eps = [r for r in rows if r.get("env") == env_id]
            cols = [ms([e[k] for e in eps]) for k in ("return", "cost", "goals", "displacement", "mean_speed",
                                                         "mean_ahead_speed", "rms_yaw_rate")]
            print(f"| {env_id} | {label} | " + " | ".join(cols) + " |")


if __name__ == "__main__":
    main()
