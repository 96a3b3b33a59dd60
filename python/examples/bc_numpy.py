"""An algorithm from outside offsafe on its leaderboard: CORL-style behaviour cloning (a 2 × 256
ReLU MLP with a tanh head, MSE to the dataset's actions, Adam, batches of 256) written in NumPy,
trained on a benchmark dataset loaded with ``offsafe.load_dataset``, evaluated back in offsafe's
simulation and submitted as a cell that ``offsafe report`` shows beside offsafe's own rows.

    offsafe bench --suite v1 --tracks d4rl --recipes hopper-medium --collect-only --out runs/v1
    python python/examples/bc_numpy.py runs/v1 --track d4rl --dataset hopper-medium --seed 0
    offsafe report runs/v1

NumPy keeps the example free of a deep-learning install; the same three calls (load_dataset,
evaluate or bench.submit, report) serve a PyTorch or JAX learner.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import offsafe


class Mlp:
    """obs → 256 → 256 → tanh(action), with Adam (β = 0.9, 0.999), as CORL's BC actor."""

    def __init__(self, sizes, rng):
        self.w = [rng.uniform(-1, 1, (a, b)) / np.sqrt(a) for a, b in zip(sizes[:-1], sizes[1:])]
        self.b = [np.zeros(b) for b in sizes[1:]]
        self.m = [np.zeros_like(p) for p in self.w + self.b]
        self.v = [np.zeros_like(p) for p in self.w + self.b]
        self.t = 0

    def forward(self, x):
        hs = [x]
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            x = x @ w + b
            x = np.tanh(x) if i == len(self.w) - 1 else np.maximum(x, 0.0)
            hs.append(x)
        return hs

    def __call__(self, obs):
        return self.forward(np.asarray(obs, dtype=np.float64))[-1].astype(np.float32)

    def step(self, x, target, lr=1e-3):
        hs = self.forward(x)
        out = hs[-1]
        loss = float(np.mean(np.sum((out - target) ** 2, axis=1)))
        g = 2.0 * (out - target) / len(x) * (1.0 - out**2)
        grads_w, grads_b = [], []
        for i in reversed(range(len(self.w))):
            grads_w.insert(0, hs[i].T @ g)
            grads_b.insert(0, g.sum(axis=0))
            if i > 0:
                g = (g @ self.w[i].T) * (hs[i] > 0)
        self.t += 1
        params = self.w + self.b
        for k, (p, gr) in enumerate(zip(params, grads_w + grads_b)):
            self.m[k] = 0.9 * self.m[k] + 0.1 * gr
            self.v[k] = 0.999 * self.v[k] + 0.001 * gr**2
            mh = self.m[k] / (1 - 0.9**self.t)
            vh = self.v[k] / (1 - 0.999**self.t)
            p -= lr * mh / (np.sqrt(vh) + 1e-8)
        return loss


def train_bc(data: dict, steps: int, seed: int, batch: int = 256, hidden: int = 256) -> Mlp:
    rng = np.random.default_rng(seed)
    obs, act = data["observations"].astype(np.float64), data["actions"].astype(np.float64)
    net = Mlp([obs.shape[1], hidden, hidden, act.shape[1]], rng)
    for _ in range(steps):
        i = rng.integers(0, len(obs), size=batch)
        net.step(obs[i], np.clip(act[i], -0.999, 0.999))
    return net


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", help="the benchmark folder (with benchmark.toml and datasets/)")
    ap.add_argument("--track", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--algorithm", default="bc-numpy")
    a = ap.parse_args()
    p = offsafe.bench.plan(a.dir, a.track, a.dataset, a.algorithm, a.seed)
    t0 = time.process_time()
    net = train_bc(offsafe.load_dataset(p["dataset"]), a.steps, a.seed)
    cell = offsafe.bench.submit(
        a.dir,
        net,
        track=a.track,
        dataset=a.dataset,
        algorithm=a.algorithm,
        seed=a.seed,
        steps=a.steps,
        train_seconds=time.process_time() - t0,
        command=f"python python/examples/bc_numpy.py DIR --track {a.track} --dataset {a.dataset} --seed {a.seed} --steps {a.steps}",
    )
    print(f"wrote {cell}; run `offsafe report {a.dir}`")


if __name__ == "__main__":
    main()
