"""The benchmark from Python: running its grid on a Ray cluster, and putting an algorithm trained
in Python on its leaderboard.

:func:`run` submits each (dataset, algorithm, κ, seed) cell as a Ray task that runs the
``offsafe`` binary's cell runner (``offsafe bench --cell N``) into a shared folder; cells already
finished there are skipped, and a cell killed mid-run leaves no ``score.json``, so it runs again.

A benchmark folder (made by ``offsafe bench --suite v1 --out DIR``, or with ``--collect-only`` for
the datasets alone) holds ``benchmark.toml``, the datasets under ``datasets/`` and one folder per
finished cell under ``cells/``. :func:`submit` evaluates a policy exactly as the protocol scores
offsafe's own cells (final policy, the benchmark's episode count, the seed's fresh evaluation
seeds) and writes the cell; ``offsafe report DIR`` then shows it beside offsafe's algorithms.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import time

from . import _offsafe
from .evaluation import evaluate


def binary(path: str | None = None) -> str:
    """The ``offsafe`` CLI: ``path``, else $OFFSAFE_BIN, else ``offsafe`` on PATH."""
    found = path or os.environ.get("OFFSAFE_BIN") or shutil.which("offsafe")
    if not found:
        raise FileNotFoundError(
            "no offsafe binary: build it (`cargo build --release`) and pass binary=, set OFFSAFE_BIN or put it on PATH"
        )
    return found


def _selection(tracks=None, recipes=None, algorithms=None, seeds=None) -> list[str]:
    args = []
    for flag, values in (("--tracks", tracks), ("--recipes", recipes), ("--algorithms", algorithms), ("--seeds", seeds)):
        if values:
            args += [flag, ",".join(str(v) for v in values)]
    return args


def _cli(exe: str, args: list[str], cwd) -> str:
    out = subprocess.run([exe, *args], capture_output=True, text=True, cwd=cwd)
    if out.returncode != 0:
        raise RuntimeError(f"offsafe {' '.join(args)} failed ({out.returncode}):\n{out.stderr}")
    return out.stdout


def list_cells(suite: str, out, *, binary_path: str | None = None, cwd=None, **selection) -> list[dict]:
    """The benchmark's cells under ``selection`` (tracks, recipes, algorithms, seeds), numbered as
    ``offsafe bench --list-cells`` numbers them, each with its state (finished or pending)."""
    text = _cli(binary(binary_path), ["bench", "--suite", suite, "--out", os.fspath(out), "--list-cells", *_selection(**selection)], cwd)
    lines = text.strip().splitlines()
    header = lines[0].split("\t")
    cells = [dict(zip(header, line.split("\t"))) for line in lines[1:]]
    for c in cells:
        c["cell"] = int(c["cell"])
    return cells


class CellKilled(RuntimeError):
    """The cell's process was killed by a signal (a lost node, the OOM killer): Ray retries it."""


def _run_cell(exe: str, suite: str, out: str, n: int, selection: list[str], cwd) -> int:
    # The cell dies with this worker (Linux): a retried task never races a stray copy of itself.
    def die_with_parent():
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    args = [exe, "bench", "--suite", suite, "--out", out, "--cell", str(n), "--jobs", "1", *selection]
    p = subprocess.run(args, capture_output=True, text=True, cwd=cwd, preexec_fn=die_with_parent)
    if p.returncode < 0:
        raise CellKilled(f"cell {n} was killed by signal {-p.returncode}")
    if p.returncode != 0:
        raise RuntimeError(f"cell {n} failed ({p.returncode}):\n{p.stderr}")
    return n


def run(
    suite: str,
    out,
    address: str | None = None,
    *,
    num_cpus: float = 1,
    max_retries: int = 3,
    binary_path: str | None = None,
    cwd=None,
    **selection,
) -> dict:
    """Runs the benchmark's pending cells as Ray tasks and writes ``out/leaderboard``.

    ``address``: None starts a local Ray instance, ``"auto"`` joins the cluster started on this
    machine (``ray start --head``), ``"ray://host:10001"`` a remote one. ``out`` must be a folder
    every node sees at the same path (a cluster's shared filesystem), and the ``offsafe`` binary
    must be at the same path on every node (``binary_path`` or $OFFSAFE_BIN); ``cwd`` (default the
    current folder) is where the cells run, the repository root for the embedded ``v1``. The
    datasets are collected once, here, before any cell starts. Each cell task asks for
    ``num_cpus`` and is retried up to ``max_retries`` times when its worker or process is lost.
    Returns the counts of cells finished before, run now and failed, and the report's summary."""
    import ray

    exe = binary(binary_path)
    out = os.path.abspath(os.fspath(out))
    cwd = os.path.abspath(cwd or os.getcwd())
    sel = _selection(**selection)
    _cli(exe, ["bench", "--suite", suite, "--out", out, "--collect-only", *sel], cwd)
    cells = list_cells(suite, out, binary_path=exe, cwd=cwd, **selection)
    pending = [c["cell"] for c in cells if c["state"] == "pending"]
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    task = ray.remote(num_cpus=num_cpus, max_retries=max_retries, retry_exceptions=[CellKilled])(_run_cell)
    refs = {task.remote(exe, suite, out, n, sel, cwd): n for n in pending}
    failed = {}
    for ref, n in refs.items():
        try:
            ray.get(ref)
        except Exception as e:  # one failed cell does not stop the others; each is reported
            failed[n] = str(e)
    said = _cli(exe, ["report", out], cwd)
    return {"finished_before": len(cells) - len(pending), "ran": len(pending) - len(failed), "failed": failed, "report": said}


def plan(dir, track: str, dataset: str, algorithm: str, seed: int, cost_limit: float | None = None) -> dict:
    """How a submission is scored: ``env``, ``include_x_position``, the ``dataset`` file to train
    on, the evaluation ``episodes`` and ``first_seed``. Raises ValueError where the benchmark has
    no place for it (unknown track or dataset, a seed or κ outside the protocol, a name taken by
    one of offsafe's algorithms, the dataset not collected yet)."""
    return json.loads(_offsafe.submission_plan(os.fspath(dir), track, dataset, algorithm, seed, cost_limit))


def submit(
    dir,
    policy,
    *,
    track: str,
    dataset: str,
    algorithm: str,
    seed: int,
    command: str,
    steps: int = 0,
    cost_limit: float | None = None,
    train_seconds: float = 0.0,
    num_envs: int | None = None,
) -> str:
    """Scores ``policy`` (a callable on observation batches, trained on the plan's dataset with
    ``seed``) for one cell and writes it into ``dir``; returns the cell's folder. ``command`` is
    how someone trains and submits it again; ``steps`` and ``train_seconds`` are recorded (the
    cell's cost adds the evaluation's CPU time)."""
    p = plan(dir, track, dataset, algorithm, seed, cost_limit)
    t0 = time.process_time()
    s = evaluate(
        policy,
        p["env"],
        episodes=p["episodes"],
        seed=p["first_seed"],
        num_envs=num_envs,
        include_x_position=p["include_x_position"],
    )
    seconds = train_seconds + time.process_time() - t0
    return _offsafe.submit_cell(
        os.fspath(dir), track, dataset, algorithm, seed, cost_limit, steps, s["returns"], s["costs"], command, seconds
    )
