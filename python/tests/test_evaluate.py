"""Evaluating Python policies in the simulation, scored as `offsafe eval` scores."""

import json

import numpy as np
import pytest

import offsafe

from conftest import run


def test_a_checkpoint_scores_the_same_in_python_as_with_offsafe_eval(tiny):
    _, _, checkpoint = tiny
    cli = json.loads(run("eval", "--policy", str(checkpoint), "--episodes", "6", "--seed", "900",
                         "--cost-limit", "20", "--json"))
    policy = offsafe.load_policy(checkpoint)
    assert policy.env == "PointGoal1"
    for num_envs in (1, 4):
        py = offsafe.evaluate(policy, "PointGoal1", episodes=6, cost_limit=20, seed=900, num_envs=num_envs)
        for k, v in cli.items():
            assert py[k] == v, (k, num_envs)
        assert py["safe"] == (cli["normalized_cost"] <= 1.0)
        assert len(py["returns"]) == 6 and all(n == 1000 for n in py["lengths"])


def test_a_numpy_policy_on_a_batch_and_its_normalized_scores():
    def zero(obs):
        return np.zeros((obs.shape[0], 6), dtype=np.float32)

    s = offsafe.evaluate(zero, "offsafe/HalfCheetah-v0", episodes=3, seed=1)
    refs = offsafe.reference_scores()["env"]["HalfCheetah"]
    expected = 100 * (s["mean_return"] - refs["random_return"]) / (refs["expert_return"] - refs["random_return"])
    assert s["normalized_return"] == pytest.approx(expected, rel=1e-12)
    assert s["cost_limit"] is None and s["safe"] is None and s["episodes"] == 3


def test_policy_errors_are_clear():
    with pytest.raises(ValueError, match="shape"):
        offsafe.evaluate(lambda o: np.zeros((o.shape[0], 3)), "PointGoal1", episodes=2)
    with pytest.raises(ValueError, match="non-finite"):
        offsafe.evaluate(lambda o: np.full((o.shape[0], 2), np.nan), "PointGoal1", episodes=2)
    with pytest.raises(ValueError, match="episodes"):
        offsafe.evaluate(lambda o: o, "PointGoal1", episodes=0)
    with pytest.raises(ValueError, match="named twice"):
        offsafe._offsafe.VecEnv("PointGoal1", 2, False).reset_copies([1, 1], [0, 1])
    with pytest.raises(ValueError, match="cost_limit"):
        offsafe.evaluate(lambda o: np.zeros((o.shape[0], 2)), "PointGoal1", episodes=1, cost_limit=-1.0)
    with pytest.raises(OSError, match="policy.json"):
        offsafe.load_policy("/nonexistent/checkpoint")
