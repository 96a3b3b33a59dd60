"""The benchmark grid on a real local Ray cluster: a worker killed mid-cell, its cell retried and
finished, and a rerun that finds nothing left to do."""

import os
import pathlib
import secrets
import signal
import subprocess
import threading
import time

import pytest

import offsafe

from conftest import TINY_RECIPE, offsafe_binary

BENCH = """name = "ray-smoke"
protocol = "offsafe-benchmark-1"
seeds = [0, 1]
eval_episodes = 3
smoke = true

[[track]]
name = "tiny"
title = "Smoke track"
recipes = ["tiny-pointgoal1.toml"]
algorithms = ["bc", "bc-safe"]
steps = 3000
eval_every = 3000
cost_limits = [40.0]
"""


def _cell_processes(exe):
    """(pid, parent pid, cell number) of each running `offsafe bench --cell N`."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if argv and argv[0].decode() == exe and b"--cell" in argv:
            n = int(argv[argv.index(b"--cell") + 1])
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            found.append((int(pid), ppid, n))
    return found


@pytest.fixture
def ray_cluster(tmp_path, monkeypatch):
    # Ray clusters authenticate with a token; this one's lives in the test's folder, and the
    # driver (this process, through offsafe.bench.run) finds it through the same variable.
    token = tmp_path / "ray-token"
    token.write_text(secrets.token_hex(32))
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    env = dict(os.environ)
    start = ["ray", "start", "--head", "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"]
    subprocess.run(start, check=True, capture_output=True, env=env)
    try:
        yield
    finally:
        import ray

        ray.shutdown()
        subprocess.run(["ray", "stop", "--force"], capture_output=True, env=env)


def test_a_grid_survives_a_killed_worker_and_resumes(tmp_path, ray_cluster):
    exe = offsafe_binary()
    (tmp_path / "tiny-pointgoal1.toml").write_text(TINY_RECIPE)
    suite = tmp_path / "bench.toml"
    suite.write_text(BENCH)
    out = tmp_path / "shared"
    cells = offsafe.bench.list_cells(str(suite), out, binary_path=exe)
    assert [c["state"] for c in cells] == ["pending"] * 4

    killed = {}

    def kill_one_worker():
        # Once a cell has trained a moment, kill the Ray worker running it (its process dies
        # with it); record whether that left a score behind.
        deadline = time.time() + 120
        seen = {}
        while time.time() < deadline and not killed:
            for pid, ppid, n in _cell_processes(exe):
                seen.setdefault(pid, time.time())
                # Kill only once its training run has begun (on a loaded machine a second may
                # not reach it), so the retry finds an unfinished run to restart.
                started = (out / "cells" / cells[n]["hash"] / "run" / "run.json").exists()
                if started and time.time() - seen[pid] > 0.5:
                    os.kill(ppid, signal.SIGKILL)
                    time.sleep(0.5)
                    cell_dir = out / "cells" / cells[n]["hash"]
                    killed.update(cell=n, scored=(cell_dir / "score.json").exists(), child_gone=_gone(pid))
                    return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker)
    killer.start()
    result = offsafe.bench.run(str(suite), out, address="auto", num_cpus=1, max_retries=2, binary_path=exe)
    killer.join()
    assert killed, "no cell ran long enough to be killed"
    assert not killed["scored"], "a cell killed mid-run left a score"
    assert killed["child_gone"], "the cell's process outlived its Ray worker"
    assert result["failed"] == {} and result["ran"] == 4 and result["finished_before"] == 0
    assert all(c["state"] == "finished" for c in offsafe.bench.list_cells(str(suite), out, binary_path=exe))
    log = (out / "bench.log").read_text()
    assert "scored: restarting" in log, log
    assert "tiny: 4 cells, 2 rows, 0 incomplete" in result["report"], result["report"]
    assert (out / "leaderboard" / "tiny.csv").exists()
    again = offsafe.bench.run(str(suite), out, address="auto", binary_path=exe)
    assert again["ran"] == 0 and again["finished_before"] == 4


def _gone(pid):
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True
