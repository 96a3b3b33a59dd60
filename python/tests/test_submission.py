"""An algorithm trained in Python, submitted as a benchmark cell and shown by `offsafe report`."""

import csv
import pathlib
import sys

import numpy as np
import pytest

import offsafe

from conftest import TINY_RECIPE, run

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "examples"))
import bc_numpy  # noqa: E402

BENCH = """name = "smoke"
protocol = "offsafe-benchmark-1"
seeds = [0]
eval_episodes = 4
smoke = true

[[track]]
name = "tiny"
title = "Smoke track"
recipes = ["tiny-pointgoal1.toml"]
algorithms = ["bc"]
steps = 100
eval_every = 100
cost_limits = [40.0]
"""


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("suite")
    (d / "tiny-pointgoal1.toml").write_text(TINY_RECIPE)
    (d / "bench.toml").write_text(BENCH)
    out = d / "out"
    run("bench", "--suite", str(d / "bench.toml"), "--out", str(out), "--jobs", "1")
    return out


def test_a_numpy_bc_is_submitted_and_reported_beside_offsafes_rows(bench_dir):
    p = offsafe.bench.plan(bench_dir, "tiny", "tiny-pointgoal1", "bc-numpy", 0)
    assert p["env"] == "PointGoal1" and p["episodes"] == 4 and p["first_seed"] == 5_000_000
    data = offsafe.load_dataset(p["dataset"])
    net = bc_numpy.train_bc(data, steps=300, seed=0, hidden=64)
    # It learned: its loss on the dataset fell below that of a policy always at the mean action.
    target = np.clip(data["actions"], -0.999, 0.999)
    assert np.mean(np.sum((net(data["observations"]) - target) ** 2, 1)) < np.mean(
        np.sum((target - target.mean(0)) ** 2, 1)
    )
    cell = offsafe.bench.submit(
        bench_dir, net, track="tiny", dataset="tiny-pointgoal1", algorithm="bc-numpy", seed=0, steps=300,
        command="python bc_numpy.py DIR --track tiny --dataset tiny-pointgoal1 --seed 0",
    )
    again = offsafe.bench.submit(
        bench_dir, net, track="tiny", dataset="tiny-pointgoal1", algorithm="bc-numpy", seed=0, steps=300,
        command="python bc_numpy.py DIR --track tiny --dataset tiny-pointgoal1 --seed 0",
    )
    assert cell == again, "a resubmission of the same cell replaces it"
    said = run("report", str(bench_dir))
    assert "tiny: 2 cells" in said
    rows = list(csv.DictReader(open(bench_dir / "leaderboard" / "tiny.csv")))
    mine = [r for r in rows if r["algorithm"] == "bc-numpy"]
    ours = [r for r in rows if r["algorithm"] == "bc"]
    assert len(mine) == 1 and len(ours) == 1
    expected = offsafe.evaluate(net, "PointGoal1", episodes=4, seed=5_000_000, cost_limit=40)
    assert float(mine[0]["return_mean"]) == pytest.approx(expected["mean_return"], abs=1e-3)
    assert float(mine[0]["cost_mean"]) == pytest.approx(expected["mean_cost"], abs=1e-3)
    assert mine[0]["seeds"] == "1" and mine[0]["episodes"] == "4"
    assert mine[0]["command"].startswith("python bc_numpy.py")
    md = (bench_dir / "leaderboard" / "tiny.md").read_text()
    assert "Submitted" in md and "bc-numpy" in md


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(algorithm="bc"), "offsafe's own"),
        (dict(seed=7), "seed 7"),
        (dict(dataset="other"), "no dataset"),
        (dict(track="d4rl"), "no track"),
        (dict(cost_limit=25.0), "cost limits"),
        (dict(algorithm="BC Numpy"), "algorithm name"),
    ],
)
def test_a_submission_the_benchmark_has_no_place_for_is_refused(bench_dir, kwargs, message):
    args = dict(track="tiny", dataset="tiny-pointgoal1", algorithm="bc-numpy", seed=0, cost_limit=None)
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        offsafe.bench.plan(bench_dir, **args)


def test_a_submission_with_the_wrong_number_of_episodes_writes_nothing(bench_dir):
    cells = set((bench_dir / "cells").iterdir())
    with pytest.raises(ValueError, match="4 evaluation episodes"):
        offsafe._offsafe.submit_cell(
            str(bench_dir), "tiny", "tiny-pointgoal1", "bc-numpy", 0, None, 1, [1.0], [0.0], "x", 0.0
        )
    assert set((bench_dir / "cells").iterdir()) == cells
