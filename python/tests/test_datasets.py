"""Datasets from Python: collection, the D4RL/DSRL dict, and agreement with the CLI's export."""

import numpy as np
import pytest

import offsafe

from conftest import run

KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals", "timeouts")


def test_collect_is_byte_identical_to_the_cli(tiny, tmp_path):
    recipe, dataset, _ = tiny
    cli = tmp_path / "cli.mcap"
    run("collect", "--recipe", str(recipe), "--out", str(cli), "--threads", "2")
    assert cli.read_bytes() == dataset.read_bytes()
    with pytest.raises(ValueError, match="exists"):
        offsafe.collect(recipe, dataset)


def test_load_dataset_gives_the_dsrl_dict_the_cli_exports(tiny, tmp_path):
    _, dataset, _ = tiny
    data, metadata = offsafe.load_dataset(dataset, with_metadata=True)
    npz = tmp_path / "tiny.npz"
    run("dataset", "export", str(dataset), "--format", "npz", "--out", str(npz))
    exported = np.load(npz)
    for k in KEYS:
        assert data[k].dtype == (np.bool_ if k in ("terminals", "timeouts") else np.float32), k
        np.testing.assert_array_equal(data[k], exported[k].astype(data[k].dtype), err_msg=k)
    n = len(data["rewards"])
    assert data["observations"].shape == (n, 60) and data["actions"].shape == (n, 2)
    # Every episode ends in exactly one terminal or timeout, on its last row.
    starts = list(data["episode_starts"]) + [n]
    assert len(starts) - 1 == int(metadata["episodes"]) - 2  # train split: validation left out
    ends = data["terminals"] | data["timeouts"]
    for a, b in zip(starts[:-1], starts[1:]):
        assert ends[b - 1] and not ends[a : b - 1].any()
        # next_observations[t] is observations[t + 1] within an episode.
        np.testing.assert_array_equal(data["next_observations"][a : b - 1], data["observations"][a + 1 : b])
    validation = offsafe.load_dataset(dataset, split="validation")
    assert len(validation["episode_starts"]) == 2


def test_a_sampling_behaviour_s_log_densities_come_with_the_dict(tiny, tmp_path):
    from conftest import REPO
    recipe = tmp_path / "sampled.toml"
    zoo = REPO / "datasets" / "policies" / "Hopper" / "medium"
    recipe.write_text(
        f'name = "sampled"\nenv = "Hopper"\ntrajectories = 3\nvalidation_trajectories = 1\nseed = 5\n\n'
        f'[behavior]\npolicies = [{{ policy = "checkpoint:{zoo}?sample=1" }}]\n'
    )
    sampled = tmp_path / "sampled.mcap"
    offsafe.collect(recipe, sampled, threads=1)
    data = offsafe.load_dataset(sampled)
    logp = data["behaviour_log_probs"]
    assert logp.dtype == np.float32 and logp.shape == data["rewards"].shape and np.isfinite(logp).all()
    # A behaviour that mixes its mean with samples (the tiny scripted data) has no densities.
    assert "behaviour_log_probs" not in offsafe.load_dataset(tiny[1])


def test_bad_dataset_input_is_a_clear_error(tmp_path):
    with pytest.raises(OSError, match="could not read"):
        offsafe.load_dataset(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError):
        offsafe.load_dataset(junk)
    with pytest.raises(ValueError, match="split"):
        offsafe.load_dataset(junk, split="test")


def test_a_minari_export_opens_with_minari_and_keeps_every_transition(tiny, tmp_path):
    import minari
    _, dataset, _ = tiny
    data, metadata = offsafe.load_dataset(dataset, with_metadata=True)
    offsafe.export_minari(dataset, "offsafe/tiny-pointgoal1-v0", root=tmp_path)
    import os

    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        m = minari.load_dataset("offsafe/tiny-pointgoal1-v0")
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    assert m.total_episodes == len(data["episode_starts"]) and m.total_steps == len(data["rewards"])
    refs = offsafe.reference_scores()["env"]["PointGoal1"]
    assert m.storage.metadata["ref_min_score"] == refs["random_return"]
    assert "cost limit" in m.storage.metadata["description"]
    starts = list(data["episode_starts"]) + [len(data["rewards"])]
    for k, ep in enumerate(m.iterate_episodes()):
        a, b = starts[k], starts[k + 1]
        np.testing.assert_array_equal(ep.observations[:-1], data["observations"][a:b])
        np.testing.assert_array_equal(ep.observations[-1], data["next_observations"][b - 1])
        np.testing.assert_array_equal(ep.actions, data["actions"][a:b])
        np.testing.assert_array_equal(ep.rewards, data["rewards"][a:b])
        np.testing.assert_array_equal(ep.infos["cost"][1:], data["costs"][a:b])
        np.testing.assert_array_equal(ep.terminations, data["terminals"][a:b])
        np.testing.assert_array_equal(ep.truncations, data["timeouts"][a:b])
    env = m.recover_environment()
    obs, _ = env.reset(seed=0)
    assert obs.shape == (60,)
