"""The Python package's speed, side by side: the vector env stepped from Python against the Rust
VecEnv alone and against Safety-Gymnasium's SafetyPointGoal1-v0, and `load_dataset` against the
Rust loader, interleaved over repetitions in one process tree, medians reported with ratios.

    pip install ./python                                   # the package, in this interpreter
    python3.10 -m venv /tmp/sg && /tmp/sg/bin/pip install safety-gymnasium==1.0.0   # the peer (Python ≤ 3.10)
    python benches/python_speed.py --peer-python /tmp/sg/bin/python

Without `--peer-python` (or with a peer that does not import) it prints offsafe's rates and says
the peer is absent. Each rate includes resets; the peer runs one env (Safety-Gymnasium's
vectorization is Python processes, not the thing compared), offsafe's vector env 16 copies on the
threads given.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import offsafe
from offsafe import _offsafe

PEER = r"""
import sys, time
import numpy as np
import safety_gymnasium
env = safety_gymnasium.make("SafetyPointGoal1-v0")
rng = np.random.default_rng(0)
steps = int(sys.argv[1])
env.reset(seed=0)
t = time.perf_counter()
for _ in range(steps):
    out = env.step(rng.uniform(-1, 1, size=2).astype(np.float32))
    if out[3] or out[4]:
        env.reset()
print(steps / (time.perf_counter() - t))
"""


def python_vec_rate(env_id: str, n: int, steps: int, threads: int) -> float:
    venv = offsafe.make_vec(env_id, num_envs=n, threads=threads)
    rng = np.random.default_rng(0)
    low, high = venv.single_action_space.low, venv.single_action_space.high
    start = time.perf_counter()
    venv.reset(seed=0)
    for _ in range(steps):
        venv.step((low + (high - low) * rng.random((n, len(low)), dtype=np.float32)).astype(np.float32, copy=False))
    return n * steps / (time.perf_counter() - start)


def peer_rate(python: str, steps: int) -> float | None:
    try:
        out = subprocess.run([python, "-c", PEER, str(steps)], capture_output=True, text=True, timeout=1800)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    return float(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description="offsafe's Python package against the Rust core and Safety-Gymnasium")
    ap.add_argument("--peer-python", help="an interpreter with safety-gymnasium 1.0.0 installed")
    ap.add_argument("--repetitions", type=int, default=3)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=2000, help="vector steps per repetition (× num_envs env steps)")
    ap.add_argument("--peer-steps", type=int, default=3000, help="peer env steps per repetition (resets included)")
    ap.add_argument("--threads", type=int, default=1, help="threads of both vector envs (1: one core)")
    ap.add_argument("--transitions", type=int, default=1_000_000, help="size of the dataset load_dataset reads")
    a = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        recipe = os.path.join(tmp, "load.toml")
        trajectories = max(1, a.transitions // 1000)
        with open(recipe, "w") as f:
            f.write(
                f'name = "load"\nenv = "PointGoal1"\ntrajectories = {trajectories}\nvalidation_trajectories = 0\nseed = 0\n\n'
                '[behavior]\npolicies = [{ policy = "random", weight = 1.0 }]\n'
            )
        path = os.path.join(tmp, "load.mcap")
        offsafe.collect(recipe, path)
        py_vec, rust_vec, peer, py_load, rust_load = [], [], [], [], []
        for r in range(a.repetitions):
            py_vec.append(python_vec_rate("PointGoal1", a.num_envs, a.steps, a.threads))
            rust_vec.append(_offsafe._rust_vec_env_rate("PointGoal1", a.num_envs, a.steps, 0, a.threads))
            if a.peer_python:
                peer.append(peer_rate(a.peer_python, a.peer_steps))
            t = time.perf_counter()
            data = offsafe.load_dataset(path)
            py_load.append(time.perf_counter() - t)
            rust_load.append(_offsafe._rust_read_flat_seconds(path))
        n = len(data["rewards"])

    med = statistics.median
    print(f"PointGoal1, {a.num_envs} copies on {a.threads} thread(s), random actions, resets included, "
          f"median of {a.repetitions} interleaved repetitions:")
    print(f"  offsafe vector env from Python: {med(py_vec):,.0f} steps/s")
    print(f"  Rust VecEnv alone:              {med(rust_vec):,.0f} steps/s  (Python / Rust = {med(py_vec) / med(rust_vec):.2f})")
    if peer and all(p is not None for p in peer):
        print(f"  Safety-Gymnasium SafetyPointGoal1-v0 (one env): {med(peer):,.0f} steps/s  "
              f"(offsafe from Python / Safety-Gymnasium = {med(py_vec) / med(peer):,.0f}×)")
    else:
        print("  Safety-Gymnasium: absent (give --peer-python with safety-gymnasium 1.0.0 installed)")
    print(f"load_dataset of {n:,} transitions: {med(py_load):.3f} s; Rust loader {med(rust_load):.3f} s "
          f"(Python / Rust = {med(py_load) / med(rust_load):.2f})")


if __name__ == "__main__":
    sys.exit(main())
