"""offsafe for Python: the Rust suite's environments, datasets and evaluation.

>>> import offsafe, gymnasium
>>> env = gymnasium.make("offsafe/PointGoal1-v0")            # gymnasium API, cost in info["cost"]
>>> env = offsafe.make("SafetyPointGoal1-v0")                 # Safety-Gymnasium 6-tuple step
>>> venv = offsafe.make_vec("PointGoal1", num_envs=8)         # stepped in Rust, GIL released
>>> data = offsafe.load_dataset("pointgoal1.mcap")            # the D4RL/DSRL dict
>>> offsafe.evaluate(policy, "PointGoal1", episodes=100, cost_limit=20)

The Rust library is the one source of truth: everything here calls it.
"""

from __future__ import annotations

import json
import os

from . import _offsafe
from . import bench
from .evaluation import CheckpointPolicy, evaluate, load_policy
from .export import export_minari
from .gym import OffsafeEnv, OffsafeVectorEnv, SafetyEnv, env_ids, gym_id, make, make_vec, register_envs

__version__ = _offsafe.__version__

__all__ = [
    "CheckpointPolicy",
    "OffsafeEnv",
    "OffsafeVectorEnv",
    "SafetyEnv",
    "bench",
    "collect",
    "env_ids",
    "env_spec",
    "evaluate",
    "export_minari",
    "gym_id",
    "load_dataset",
    "load_policy",
    "make",
    "make_vec",
    "reference_scores",
    "register_envs",
]


def load_dataset(path: str | os.PathLike, split: str = "train", with_metadata: bool = False):
    """One split (``"train"`` or ``"validation"``) of an offsafe MCAP dataset as the D4RL/DSRL
    dict: ``observations, next_observations, actions, rewards, costs`` (float32) and
    ``terminals, timeouts`` (bool), one row per transition, plus ``episode_starts`` (each
    episode's first row), and ``behaviour_log_probs`` (float32, log μ(a|s) per row) where the
    file records the behaviour's densities (a checkpoint collecting with ``sample=1``). With
    ``with_metadata`` also returns the file's metadata (the recipe, φ, κ, the collection's
    hashes) as a second value."""
    data, metadata = _offsafe.load_dataset(os.fspath(path), split)
    return (data, metadata) if with_metadata else data


def collect(recipe: str | os.PathLike, out: str | os.PathLike | None = None, threads: int = 0, force: bool = False):
    """Collects a dataset recipe into ``out`` (default ``<recipe name>.mcap``), byte for byte as
    ``offsafe collect`` does; refuses to replace an existing file unless ``force``."""
    _offsafe.collect(os.fspath(recipe), None if out is None else os.fspath(out), threads, force)


def env_spec(env_id: str) -> dict:
    """An id's facts: dims, bounds, ``max_episode_steps``, ``dt``, the cost's meaning, aliases."""
    return _offsafe.env_spec(env_id)


def reference_scores() -> dict:
    """The random and expert references that normalized returns are computed from."""
    return json.loads(_offsafe.reference_scores())


register_envs()
