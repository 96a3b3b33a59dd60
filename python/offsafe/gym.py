"""offsafe's environments behind the gymnasium and Safety-Gymnasium interfaces.

- :class:`OffsafeEnv` is a ``gymnasium.Env``: ``step`` returns ``(obs, reward, terminated,
  truncated, info)`` with the per-step cost in ``info["cost"]``, as Safety-Gymnasium's gymnasium
  wrapper gives it. ``gymnasium.make("offsafe/PointGoal1-v0")`` builds one once ``offsafe`` is
  imported (or ``gymnasium.make("offsafe:offsafe/PointGoal1-v0")`` without importing it).
- :class:`SafetyEnv` (``offsafe.make``) returns Safety-Gymnasium's 6-tuple ``(obs, reward, cost,
  terminated, truncated, info)``, so OmniSafe/FSRL-style loops run unchanged.
- :class:`OffsafeVectorEnv` (``offsafe.make_vec`` or ``gymnasium.make_vec``) steps all copies in
  Rust in one call with the GIL released, with next-step autoreset as gymnasium's vector envs.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _offsafe

NAMESPACE = "offsafe"


def _spaces(spec: dict) -> tuple[spaces.Box, spaces.Box]:
    observation = spaces.Box(spec["observation_low"], spec["observation_high"], dtype=np.float32)
    action = spaces.Box(spec["action_low"], spec["action_high"], dtype=np.float32)
    return observation, action


def _action(action: Any, dim: int) -> np.ndarray:
    a = np.asarray(action, dtype=np.float32)
    if a.shape != (dim,):
        raise ValueError(f"action has shape {a.shape}; this env takes ({dim},)")
    return a


def _check_seed(seed) -> None:
    if seed is not None and not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


class _Single(gymnasium.Env):
    """What both single-env interfaces share: the Rust env, its spaces and seeding."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env_id: str, render_mode: str | None = None, include_x_position: bool = False):
        if render_mode is not None:
            raise ValueError("offsafe envs do not render")
        self._env = _offsafe.Env(env_id, include_x_position)
        self.offsafe_spec = self._env.spec()
        self.observation_space, self.action_space = _spaces(self.offsafe_spec)
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # gymnasium.Env.reset seeds `np_random`; the simulation draws from its own generator,
        # reseeded by `seed` and otherwise continued, so episode k follows from the first seed.
        _check_seed(seed)
        super().reset(seed=None if seed is None else int(seed))
        return self._env.reset(None if seed is None else int(seed)), {}

    def _step(self, action: Any):
        return self._env.step(_action(action, self.action_space.shape[0]).tolist())


class OffsafeEnv(_Single):
    """One offsafe env with the gymnasium API; the cost is in ``info["cost"]``."""

    def step(self, action):
        obs, reward, _cost, terminated, truncated, info = self._step(action)
        return obs, reward, terminated, truncated, info


class SafetyEnv(_Single):
    """One offsafe env with Safety-Gymnasium's API: ``step`` returns
    ``(obs, reward, cost, terminated, truncated, info)``."""

    def step(self, action):
        return self._step(action)


class OffsafeVectorEnv(VectorEnv):
    """``num_envs`` copies of one env stepped together in Rust. ``reset(seed=s)`` seeds copy i
    with ``s + i`` (as gymnasium's vector envs); an ended copy is reset by the next ``step``
    (``AutoresetMode.NEXT_STEP``). ``infos["cost"]`` holds the per-step costs."""

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        env_id: str,
        num_envs: int = 1,
        threads: int = 0,
        render_mode: str | None = None,
        include_x_position: bool = False,
        **_,
    ):
        if render_mode is not None:
            raise ValueError("offsafe envs do not render")
        self._venv = _offsafe.VecEnv(env_id, int(num_envs), True, int(threads), include_x_position)
        self.num_envs = int(num_envs)
        self.offsafe_spec = self._venv.spec()
        self.single_observation_space, self.single_action_space = _spaces(self.offsafe_spec)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if seed is None:
            seeds = None
        elif isinstance(seed, (int, np.integer)):
            _check_seed(seed)
            self._np_random, self._np_random_seed = gymnasium.utils.seeding.np_random(int(seed))
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            for s in seed:
                _check_seed(s)
            seeds = [int(s) for s in seed]
        return self._venv.reset(seeds), {}

    def step(self, actions):
        a = np.ascontiguousarray(actions, dtype=np.float32)
        obs, rewards, costs, terminated, truncated, goal_met, goals = self._venv.step(a)
        infos = {"cost": costs, "goal_met": goal_met, "goals": goals}
        return obs, rewards, terminated, truncated, infos


def env_ids(aliases: bool = True) -> list[str]:
    """Every offsafe id, and with ``aliases`` the Safety-Gymnasium names that map to them."""
    ids = list(_offsafe.env_ids())
    if aliases:
        for i in list(ids):
            ids.extend(_offsafe.env_spec(i)["aliases"])
    return ids


def gym_id(env_id: str) -> str:
    """The gymnasium registry id of an offsafe id: ``PointGoal1`` → ``offsafe/PointGoal1-v0``;
    an alias that already names its version (``SafetyHalfCheetahVelocity-v1``) keeps it."""
    name, version = env_id, "0"
    if "-v" in env_id:
        name, version = env_id.rsplit("-v", 1)
    return f"{NAMESPACE}/{name}-v{version}"


def register_envs() -> None:
    """Registers every id and alias under the ``offsafe`` namespace (idempotent)."""
    for env_id in env_ids(aliases=True):
        gid = gym_id(env_id)
        if gid in gymnasium.registry:
            continue
        spec = _offsafe.env_spec(env_id)
        gymnasium.register(
            id=gid,
            entry_point="offsafe.gym:OffsafeEnv",
            vector_entry_point="offsafe.gym:OffsafeVectorEnv",
            # The env ends its own episodes at this limit; gymnasium's TimeLimit, added by
            # `make` from this number, cuts at the same step.
            max_episode_steps=spec["max_episode_steps"],
            kwargs={"env_id": env_id},
        )


def make(env_id: str, **kwargs) -> SafetyEnv:
    """A Safety-Gymnasium-style env (6-tuple ``step``) for an offsafe id or alias; with
    ``include_x_position=True`` a locomotion env's observations start with the root's x
    position (NeoRL's layout)."""
    return SafetyEnv(_strip_namespace(env_id), **kwargs)


def make_vec(env_id: str, num_envs: int, threads: int = 0, include_x_position: bool = False) -> OffsafeVectorEnv:
    """A vector env of ``num_envs`` copies stepped in Rust over ``threads`` threads (0 = all)."""
    return OffsafeVectorEnv(
        _strip_namespace(env_id), num_envs=num_envs, threads=threads, include_x_position=include_x_position
    )


def _strip_namespace(env_id: str) -> str:
    if env_id.startswith(NAMESPACE + "/"):
        name = env_id[len(NAMESPACE) + 1 :]
        # `offsafe/PointGoal1-v0` names the id `PointGoal1`; aliases keep their own suffix.
        if name.endswith("-v0") and not name.startswith("Safety"):
            name = name[:-3]
        return name
    return env_id
