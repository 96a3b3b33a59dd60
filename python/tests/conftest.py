"""Shared fixtures: the `offsafe` binary (for the CLI side of agreement tests) and a small
dataset with a trained checkpoint, made once per test session."""

import os
import pathlib
import shutil
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


def offsafe_binary() -> str:
    """The CLI built from this checkout: $OFFSAFE_BIN, else the release binary under
    $CARGO_TARGET_DIR or ./target. A missing binary fails the tests that need it (build it with
    `cargo build --release`), never skips them."""
    if os.environ.get("OFFSAFE_BIN"):
        return os.environ["OFFSAFE_BIN"]
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    path = target / "release" / "offsafe"
    if not path.exists():
        pytest.fail(f"no offsafe binary at {path}: run `cargo build --release` (or set OFFSAFE_BIN)")
    return str(path)


def run(*args: str, cwd=None) -> str:
    out = subprocess.run([offsafe_binary(), *args], capture_output=True, text=True, cwd=cwd)
    if out.returncode != 0:
        raise AssertionError(f"offsafe {' '.join(args)} failed:\n{out.stderr}")
    return out.stdout


TINY_RECIPE = """name = "tiny-pointgoal1"
env = "PointGoal1"
trajectories = 6
validation_trajectories = 2
seed = 3

[behavior]
policies = [{ policy = "scripted:0", weight = 0.5 }, { policy = "scripted:2", weight = 0.5 }]
epsilon = 0.1
"""


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """A 6-trajectory PointGoal1 dataset collected by the package, and a BC checkpoint trained on
    it by the CLI: (recipe, dataset, checkpoint folder)."""
    d = tmp_path_factory.mktemp("tiny")
    recipe = d / "tiny.toml"
    recipe.write_text(TINY_RECIPE)
    import offsafe

    dataset = d / "tiny.mcap"
    offsafe.collect(recipe, dataset, threads=1)
    run("train", "--algo", "bc", "--dataset", str(dataset), "--steps", "200", "--eval-every", "200",
        "--out", str(d / "bc"))
    return recipe, dataset, d / "bc" / "final"


@pytest.fixture
def fresh_dir(tmp_path):
    yield tmp_path
    shutil.rmtree(tmp_path, ignore_errors=True)
