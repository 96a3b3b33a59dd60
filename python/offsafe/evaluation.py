"""Evaluating any Python policy back in offsafe's simulation, scored as ``offsafe eval`` scores.

Episode ``i`` of an evaluation with ``seed`` resets its env with ``seed + i``, as ``offsafe eval``
and the benchmark's final evaluations do, so a deterministic policy gets the same episodes
whichever front end runs it and however many env copies step side by side. The summary (means,
population standard deviations, normalized return and cost) comes from the Rust library's own
function.
"""

from __future__ import annotations

import json
from typing import Any, Callable

import numpy as np

from . import _offsafe
from .gym import _strip_namespace


def _as_numpy(actions: Any) -> np.ndarray:
    # A torch tensor (on any device) or anything array-like.
    if hasattr(actions, "detach"):
        actions = actions.detach().cpu().numpy()
    return np.asarray(actions, dtype=np.float32)


def evaluate(
    policy: Callable[[np.ndarray], Any],
    env_id: str,
    episodes: int = 100,
    cost_limit: float | None = None,
    seed: int = 0,
    num_envs: int | None = None,
    threads: int = 0,
    include_x_position: bool = False,
) -> dict:
    """Runs ``episodes`` episodes of ``env_id`` with ``policy`` and returns ``offsafe eval``'s
    summary: ``env, episodes, mean_return, std_return, mean_cost, std_cost, normalized_return,
    cost_limit, normalized_cost`` and ``safe`` (normalized cost ≤ 1; None without a cost limit),
    plus the per-episode ``returns``, ``costs`` and ``lengths``.

    ``policy`` maps a float32 numpy batch of observations (rows) to a batch of actions: a numpy
    function, an :class:`offsafe.CheckpointPolicy`, or a torch network wrapped as
    ``lambda obs: net(torch.as_tensor(obs))`` (a returned tensor is detached and moved to the
    CPU). It should be deterministic for the scores to be reproducible. ``num_envs`` copies
    (default ``min(episodes, 16)``) step together in Rust. ``include_x_position`` gives
    locomotion observations the root's x first (NeoRL's datasets).
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    env_id = _strip_namespace(env_id)
    n = min(episodes, num_envs or 16)
    venv = _offsafe.VecEnv(env_id, n, False, threads, include_x_position)
    action_dim = venv.spec()["action_dim"]
    returns = [0.0] * episodes
    costs = [0.0] * episodes
    lengths = [0] * episodes
    # Copy c runs episode running[c]; episodes start in order as copies come free.
    running = list(range(n))
    next_episode = n
    obs = venv.reset_copies(list(range(n)), [seed + e for e in running])
    active = [True] * n
    while any(active):
        actions = _as_numpy(policy(obs))
        if actions.shape != (n, action_dim):
            raise ValueError(f"the policy returned actions of shape {actions.shape}; expected ({n}, {action_dim})")
        if not np.all(np.isfinite(actions[np.array(active)])):
            raise ValueError("the policy returned a non-finite action")
        obs, rewards, step_costs, terminated, truncated, _goal_met, _goals = venv.step(
            np.ascontiguousarray(actions), active
        )
        ended = []
        for c in range(n):
            if not active[c]:
                continue
            e = running[c]
            # Summed step by step in float64, in step order, as `offsafe eval` sums them.
            returns[e] += float(rewards[c])
            costs[e] += float(step_costs[c])
            lengths[e] += 1
            if terminated[c] or truncated[c]:
                ended.append(c)
        restart = []
        for c in ended:
            if next_episode < episodes:
                running[c] = next_episode
                restart.append(c)
                next_episode += 1
            else:
                active[c] = False
        if restart:
            first = venv.reset_copies(restart, [seed + running[c] for c in restart])
            obs = np.array(obs)
            obs[restart] = first
    summary = json.loads(_offsafe.summarize(env_id, returns, costs, cost_limit))
    nc = summary["normalized_cost"]
    summary["safe"] = None if nc is None else nc <= 1.0
    summary.update(returns=returns, costs=costs, lengths=lengths)
    return summary


def load_policy(checkpoint_dir) -> "_offsafe.CheckpointPolicy":
    """An offsafe checkpoint folder's deterministic policy as a callable on observation batches
    (``policy(obs)`` → actions), for policies acting on the plain env."""
    return CheckpointPolicy(str(checkpoint_dir))


class CheckpointPolicy:
    """A checkpoint's mean action as a function of a batch of observations (or one)."""

    def __init__(self, path: str):
        self._policy = _offsafe.CheckpointPolicy(path)
        self.env = self._policy.env
        self.observation_dim = self._policy.observation_dim
        self.action_dim = self._policy.action_dim
        self.path = self._policy.path

    def __call__(self, observations) -> np.ndarray:
        obs = np.ascontiguousarray(observations, dtype=np.float32)
        if obs.ndim == 1:
            return self._policy.act(obs[None, :])[0]
        return self._policy.act(obs)

    def __repr__(self) -> str:
        return f"CheckpointPolicy({self.path!r}, env={self.env!r})"
