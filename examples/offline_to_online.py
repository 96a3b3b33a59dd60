#!/usr/bin/env python3
"""CPQL's offline-to-online phase against offline-only CPQL and SAC from scratch at equal env steps.

    python3 examples/offline_to_online.py --offsafe target/release/offsafe --out runs/o2o \
        --page results/offline-to-online.md

Runs what is missing under --out (each run is an `offsafe train` / `offsafe online` folder; a
finished one is kept), scores every final policy on 100 fresh episodes (the benchmark's cell
seeds, 5,000,000 + 10,000·seed + k, disjoint from training, online and monitoring episodes) and
writes the page from those scores. Dataset: benchmark v1's hopper-medium-replay (collected into
runs/v1/datasets by `offsafe bench --suite v1 --tracks d4rl --recipes hopper-medium-replay
--collect-only --out runs/v1` if missing).
"""

import argparse
import csv
import json
import os
import statistics
import subprocess

SEEDS = [0, 1, 2]
OFFLINE_STEPS = 6000
ONLINE_STEPS = 6000
DATASET = "runs/v1/datasets/hopper-medium-replay.mcap"
CPQL_CONFIG = "datasets/configs/cpql-budget.toml"
SAC_CONFIG = "datasets/configs/sac-from-scratch.toml"
EPISODES = 100


def finished(folder):
    try:
        with open(os.path.join(folder, "run.json")) as f:
            return json.load(f).get("status") == "finished"
    except (OSError, ValueError):
        return False


def run(cmd):
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def runs(offsafe, out, seed):
    """(name, folder, command, policy folder, env steps, updates) of each method for a seed."""
    common = ["--dataset", DATASET, "--config", CPQL_CONFIG, "--seed", str(seed)]
    online = os.path.join(out, f"cpql-online-s{seed}")
    return [
        (
            "CPQL offline only",
            online,
            None,
            os.path.join(online, "checkpoints", f"step_{OFFLINE_STEPS:09d}"),
            0,
            OFFLINE_STEPS,
        ),
        (
            "CPQL offline → online (PQL)",
            online,
            [offsafe, "train", "--algo", "cpql", *common, "--steps", str(OFFLINE_STEPS),
             "--online-steps", str(ONLINE_STEPS), "--eval-every", "1000", "--eval-episodes", "10", "--out", online],
            os.path.join(online, "final"),
            ONLINE_STEPS,
            OFFLINE_STEPS + ONLINE_STEPS,
        ),
        (
            "CPQL offline only, as many updates",
            os.path.join(out, f"cpql-offline-long-s{seed}"),
            [offsafe, "train", "--algo", "cpql", *common, "--steps", str(OFFLINE_STEPS + ONLINE_STEPS),
             "--eval-every", "6000", "--eval-episodes", "10", "--out", os.path.join(out, f"cpql-offline-long-s{seed}")],
            os.path.join(out, f"cpql-offline-long-s{seed}", "final"),
            0,
            OFFLINE_STEPS + ONLINE_STEPS,
        ),
        (
            "SAC from scratch (learning from step 5,000)",
            os.path.join(out, f"sac-s{seed}"),
            [offsafe, "online", "--algo", "sac", "--env", "Hopper", "--steps", str(ONLINE_STEPS), "--seed", str(seed),
             "--out", os.path.join(out, f"sac-s{seed}")],
            os.path.join(out, f"sac-s{seed}", "final"),
            ONLINE_STEPS,
            ONLINE_STEPS - 5000,
        ),
        (
            "SAC from scratch (learning from step 1,000)",
            os.path.join(out, f"sac1k-s{seed}"),
            [offsafe, "online", "--algo", "sac", "--env", "Hopper", "--steps", str(ONLINE_STEPS), "--seed", str(seed),
             "--config", SAC_CONFIG, "--out", os.path.join(out, f"sac1k-s{seed}")],
            os.path.join(out, f"sac1k-s{seed}", "final"),
            ONLINE_STEPS,
            ONLINE_STEPS - 1000,
        ),
    ]


def score(offsafe, policy, seed):
    first = 5_000_000 + 10_000 * seed
    cmd = [offsafe, "eval", "--policy", policy, "--episodes", str(EPISODES), "--seed", str(first), "--json",
           "--threads", "1"]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)["normalized_return"]


def mean_std(xs):
    return statistics.mean(xs), (statistics.stdev(xs) if len(xs) > 1 else 0.0)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--offsafe", default="target/release/offsafe")
    p.add_argument("--out", default="runs/o2o")
    p.add_argument("--page", default="results/offline-to-online.md")
    a = p.parse_args()
    if not os.path.exists(DATASET):
        run([a.offsafe, "bench", "--suite", "v1", "--tracks", "d4rl", "--recipes", "hopper-medium-replay",
             "--collect-only", "--out", "runs/v1"])
    rows = {}
    for seed in SEEDS:
        for name, folder, cmd, policy, env_steps, updates in runs(a.offsafe, a.out, seed):
            if cmd is not None and not finished(folder):
                run(cmd)
            entry = rows.setdefault(name, {"env_steps": env_steps, "updates": updates, "scores": []})
            entry["scores"].append(score(a.offsafe, policy, seed))

    # Monitoring curve of the online phase (training-time evaluations: 10 episodes on seeds
    # 1,000,000 + k; never used to pick a policy).
    curve = {}
    for seed in SEEDS:
        with open(os.path.join(a.out, f"cpql-online-s{seed}", "online_curve.csv")) as f:
            for r in csv.DictReader(f):
                curve.setdefault(int(r["env_steps"]), []).append(float(r["normalized_return"]))

    lines = [
        "# Offline-to-online: CPQL then PQL, against offline-only and SAC from scratch",
        "",
        "Dataset: benchmark v1's `hopper-medium-replay` (100 trajectories: random, low and medium zoo levels;",
        f"behaviour 44.7). CPQL is pretrained for {OFFLINE_STEPS:,} updates with `{CPQL_CONFIG}` (the",
        "benchmark's d4rl budget), then fine-tuned for "
        f"{ONLINE_STEPS:,} env steps in the simulator, one update per step on",
        "the dataset and the online episodes together, α_cql = 0 (the CPQL paper's PQL phase; `offsafe train",
        f"--algo cpql --online-steps {ONLINE_STEPS}`). \"As many updates\" trains offline for the same number of",
        "updates without interaction; SAC from scratch gets the same env steps, with SAC's default start of",
        f"learning (5,000 random steps) and with `{SAC_CONFIG}` (1,000).",
        "",
        f"Each entry: normalized return of the final policy, mean ± std over seeds {', '.join(map(str, SEEDS))}, each",
        f"seed's mean over {EPISODES} deterministic episodes on fresh seeds (5,000,000 + 10,000·seed + k).",
        "Regenerate: `python3 examples/offline_to_online.py --offsafe target/release/offsafe`.",
        "",
        "| method | env steps | updates | normalized return | per seed |",
        "|---|---:|---:|---:|---|",
    ]
    for name, e in rows.items():
        m, s = mean_std(e["scores"])
        per = ", ".join(f"{x:.1f}" for x in e["scores"])
        lines.append(f"| {name} | {e['env_steps']:,} | {e['updates']:,} | {m:.1f} ± {s:.1f} | {per} |")
    lines += [
        "",
        "The online phase as it went (training-time evaluations, 10 episodes each on seeds 1,000,000 + k,",
        "mean ± std over seeds; monitoring only, no policy is picked from them):",
        "",
        "| env steps | " + " | ".join(f"{k:,}" for k in sorted(curve)) + " |",
        "|---|" + "---:|" * len(curve),
        "| normalized return | " + " | ".join("{:.1f} ± {:.1f}".format(*mean_std(curve[k])) for k in sorted(curve)) + " |",
        "",
    ]
    with open(a.page + ".tmp", "w") as f:
        f.write("\n".join(lines))
    os.replace(a.page + ".tmp", a.page)
    print(f"wrote {a.page}")


if __name__ == "__main__":
    main()
