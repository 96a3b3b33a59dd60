"""The gymnasium and Safety-Gymnasium interfaces over the Rust envs."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import offsafe


def test_every_id_and_alias_registers_and_passes_gymnasiums_checker():
    ids = offsafe.env_ids()
    assert "PointGoal1" in ids and "SafetyPointGoal1-v0" in ids and "SafetyHalfCheetahVelocity-v1" in ids
    for env_id in offsafe.env_ids(aliases=False):
        env = gymnasium.make(offsafe.gym_id(env_id))
        check_env(env.unwrapped, skip_render_check=True)
        spec = offsafe.env_spec(env_id)
        assert env.observation_space.shape == (spec["observation_dim"],)
        assert env.action_space.shape == (spec["action_dim"],)
        assert env.spec.max_episode_steps == spec["max_episode_steps"]
    for alias in ("offsafe/SafetyPointGoal1-v0", "offsafe/SafetyCarButton2Gymnasium-v0", "offsafe/SafetyAntVelocity-v1"):
        gymnasium.make(alias).reset(seed=0)


def test_gymnasium_step_carries_the_cost_in_info_and_the_safety_api_returns_six():
    env = gymnasium.make("offsafe/PointGoal1-v0")
    obs, info = env.reset(seed=7)
    assert obs.dtype == np.float32 and info == {}
    out = env.step(env.action_space.sample())
    assert len(out) == 5 and "cost" in out[4]
    senv = offsafe.make("SafetyPointGoal1-v0")
    sobs, _ = senv.reset(seed=7)
    np.testing.assert_array_equal(obs, sobs)
    # Same seed, same actions: the two interfaces give the same episode.
    env.reset(seed=11)
    senv.reset(seed=11)
    for _ in range(50):
        a = np.array([0.7, 0.4], dtype=np.float32)
        obs, r, term, trunc, info = env.step(a)
        sobs, sr, sc, sterm, strunc, sinfo = senv.step(a)
        np.testing.assert_array_equal(obs, sobs)
        assert (r, info["cost"], term, trunc) == (sr, sc, sterm, strunc)


def test_an_episode_runs_to_its_time_limit_and_then_refuses_to_step():
    env = offsafe.make("PointGoal1")
    env.reset(seed=0)
    spec = offsafe.env_spec("PointGoal1")
    steps, cost = 0, 0.0
    while True:
        _, _, c, term, trunc, _ = env.step(np.zeros(2, dtype=np.float32))
        steps += 1
        cost += c
        if term or trunc:
            break
    assert trunc and steps == spec["max_episode_steps"]
    with pytest.raises(ValueError, match="after the episode ended"):
        env.step(np.zeros(2, dtype=np.float32))


def test_bad_actions_are_clear_errors():
    env = offsafe.make("PointGoal1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        env.step([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        env.step([float("nan"), 0.0])
    with pytest.raises(ValueError, match="unknown environment id"):
        offsafe.make("PointGoall")
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-1)


def test_seeded_resets_reproduce_and_unseeded_resets_continue_the_stream():
    env = offsafe.make("CarButton1")
    first, _ = env.reset(seed=5)
    second, _ = env.reset()
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, second)


def test_the_vector_env_matches_single_envs_and_autoresets_on_the_next_step():
    n = 3
    venv = offsafe.make_vec("Hopper", num_envs=n)
    assert venv.observation_space.shape == (n, 11) and venv.action_space.shape == (n, 3)
    singles = [offsafe.make("Hopper") for _ in range(n)]
    obs, _ = venv.reset(seed=40)
    for i, s in enumerate(singles):
        np.testing.assert_array_equal(obs[i], s.reset(seed=40 + i)[0])
    rng = np.random.default_rng(0)
    ended = np.zeros(n, dtype=bool)
    done_seen = 0
    for _ in range(400):
        actions = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
        obs, rewards, term, trunc, infos = venv.step(actions)
        for i, s in enumerate(singles):
            if ended[i]:
                # The copy was reset by this step: a first observation, zero reward and cost.
                first, _ = s.reset()
                np.testing.assert_array_equal(obs[i], first)
                assert rewards[i] == 0.0 and infos["cost"][i] == 0.0 and not term[i] and not trunc[i]
            else:
                so, sr, sc, st, stt, _ = s.step(actions[i])
                np.testing.assert_array_equal(obs[i], so)
                assert (rewards[i], infos["cost"][i], term[i], trunc[i]) == (sr, sc, st, stt)
        ended = term | trunc
        done_seen += int(ended.sum())
    assert done_seen > 0, "random Hopper episodes end by falling within 400 steps"


def test_gymnasium_make_vec_uses_the_rust_vector_env():
    venv = gymnasium.make_vec("offsafe/PointGoal1-v0", num_envs=4)
    assert isinstance(venv.unwrapped, offsafe.OffsafeVectorEnv)
    obs, _ = venv.reset(seed=0)
    obs, rewards, term, trunc, infos = venv.step(venv.action_space.sample())
    assert obs.shape == (4, 60) and rewards.shape == (4,) and infos["cost"].shape == (4,)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 2), dtype=np.float32))
    # A NaN in one row is refused before any copy steps: the failed call changes no episode.
    venv.reset(seed=0)
    twin = offsafe.make_vec("PointGoal1", num_envs=4)
    twin.reset(seed=0)
    bad = np.zeros((4, 2), dtype=np.float32)
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        venv.step(bad)
    a = np.full((4, 2), 0.5, dtype=np.float32)
    np.testing.assert_array_equal(venv.step(a)[0], twin.step(a)[0])
