"""Datasets for other tools: a Minari dataset (Farama's offline-RL format) from an offsafe file."""

from __future__ import annotations

import contextlib
import os

import numpy as np

from . import _offsafe
from .gym import gym_id


@contextlib.contextmanager
def _minari_root(root):
    # Minari finds its datasets through MINARI_DATASETS_PATH; set it only while writing.
    if root is None:
        yield
        return
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(root)
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def export_minari(path, dataset_id: str, root=None, split: str = "train", author: str | None = None):
    """Writes one split of an offsafe dataset as the Minari dataset ``dataset_id`` (e.g.
    ``"offsafe/pointgoal1-frontier-v0"``) under ``root`` (default: Minari's own folder) and
    returns it as ``minari.MinariDataset``. Each episode keeps its N + 1 observations, N actions,
    rewards, ``terminations`` and ``truncations``, with the per-step cost under ``infos["cost"]``;
    ``ref_min_score``/``ref_max_score`` are offsafe's random and expert references for the env,
    and the description records the recipe, φ and κ. Needs ``pip install "minari[hdf5]"``;
    Minari refuses an id that already exists."""
    import gymnasium
    import minari
    from minari.data_collector import EpisodeBuffer

    data, metadata = _offsafe.load_dataset(os.fspath(path), split)
    env_id = metadata["env"]
    spec = _offsafe.env_spec(env_id)
    starts = list(data["episode_starts"]) + [len(data["rewards"])]
    buffers = []
    for k, (a, b) in enumerate(zip(starts[:-1], starts[1:])):
        obs = np.concatenate([data["observations"][a:b], data["next_observations"][b - 1 : b]])
        # Minari records one info per observation (the reset's first): the first cost is 0.
        cost = np.concatenate([[0.0], data["costs"][a:b]]).astype(np.float32)
        buffers.append(
            EpisodeBuffer(
                id=k,
                observations=list(obs),
                actions=list(data["actions"][a:b]),
                rewards=list(data["rewards"][a:b].astype(np.float64)),
                terminations=list(data["terminals"][a:b]),
                truncations=list(data["timeouts"][a:b]),
                infos={"cost": cost},
            )
        )
    refs = __import__("json").loads(_offsafe.reference_scores())["env"].get(env_id)
    description = (
        f"offsafe dataset `{metadata.get('name')}` ({split} split, {len(buffers)} episodes) of `{env_id}`; "
        f"per-step cost in infos['cost'] ({spec['cost']}); "
        f"cost limit κ = {metadata.get('cost_limit', 'none')}, target φ = {metadata.get('target_phi', 'none')}, "
        f"achieved φ = {metadata.get('achieved_phi', 'none')}; file sha256 of the recipe's collection is "
        f"reproducible with `offsafe collect`. Recipe:\n{metadata.get('recipe', '')}"
    )
    observation_space = gymnasium.spaces.Box(spec["observation_low"], spec["observation_high"], dtype=np.float32)
    action_space = gymnasium.spaces.Box(spec["action_low"], spec["action_high"], dtype=np.float32)
    with _minari_root(root):
        return minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=gymnasium.spec(gym_id(env_id)),
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name=metadata.get("behavior", "offsafe recipe"),
            author=author or "offsafe",
            ref_min_score=None if refs is None else refs["random_return"],
            ref_max_score=None if refs is None else refs["expert_return"],
            description=description,
        )
