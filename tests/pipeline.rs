//! The offline pipeline end to end on a small dataset: collect, train BC, evaluate the
//! checkpoint back in simulation.

use std::process::Command;

use offsafe::algorithms::bc::{Bc, BcConfig};
use offsafe::algorithms::offline::{OfflineAlgorithm, OfflineData};
use offsafe::datasets::collect::collect;
use offsafe::datasets::recipe::Recipe;
use offsafe::datasets::{Dataset, Split};
use offsafe::evaluation::normalized_cost;
use offsafe::registry;

#[test]
fn behaviour_cloning_fits_the_dataset_and_evaluates_in_simulation() {
    let text = "name = \"bc-test\"\nenv = \"CarGoal1\"\ntrajectories = 6\nseed = 1\n[behavior]\npolicies = [{ policy = \"scripted:1\" }]\n";
    let recipe = Recipe::parse("test", text).unwrap();
    let c = collect(registry(), &recipe, 0, false).unwrap();
    let dir = std::env::temp_dir().join(format!("offsafe-pipeline-{}", std::process::id()));
    let data = dir.join("bc-test.mcap");
    offsafe::datasets::write_atomic(&data, &c.to_bytes().unwrap()).unwrap();
    let d = Dataset::read(&data).unwrap();
    let flat = d.flat(Split::Train);

    // The loss falls as BC fits the behaviour's actions.
    let offline = OfflineData::new(&flat, true);
    let mut bc = Bc::new(&offline, BcConfig { hidden: vec![64, 64], ..BcConfig::default() }, 0, None);
    let loss = |bc: &mut Bc| bc.update(&offline)[0].1;
    let first: f64 = (0..5).map(|_| loss(&mut bc)).sum::<f64>() / 5.0;
    for _ in 0..300 {
        loss(&mut bc);
    }
    let last: f64 = (0..5).map(|_| loss(&mut bc)).sum::<f64>() / 5.0;
    assert!(last < 0.5 * first, "BC loss {first} → {last}");

    // Through the CLI: train, then evaluate the checkpoint; `eval` equals a rollout of it.
    let bin = env!("CARGO_BIN_EXE_offsafe");
    let out = dir.join("run");
    let st = Command::new(bin)
        .args(["train", "--algo", "bc", "--steps", "400", "--eval-every", "200", "--eval-episodes", "2", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    assert!(std::fs::read_to_string(out.join("curve.csv")).unwrap().lines().count() == 3);
    let best = out.join("best");
    let eval = Command::new(bin)
        .args(["eval", "--episodes", "3", "--seed", "5", "--json", "--cost-limit", "20", "--policy"])
        .arg(&best)
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let e: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let spec = format!("checkpoint:{}", best.display());
    let roll = Command::new(bin)
        .args(["rollout", "--env", "CarGoal1", "--episodes", "3", "--seed", "5", "--json", "--policy", &spec])
        .output()
        .unwrap();
    assert!(roll.status.success(), "{}", String::from_utf8_lossy(&roll.stderr));
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&roll.stdout).lines().last().unwrap()).unwrap();
    assert!((e["mean_return"].as_f64().unwrap() - summary["mean_return"].as_f64().unwrap()).abs() < 1e-9);
    assert!(e["normalized_return"].as_f64().is_some());
    let nc = e["normalized_cost"].as_f64().unwrap();
    assert!((nc - e["mean_cost"].as_f64().unwrap() / 20.0).abs() < 1e-9);
    // A checkpoint for another env is refused with a clear message.
    let wrong = Command::new(bin)
        .args(["rollout", "--env", "PointGoal1", "--episodes", "1", "--policy", &spec])
        .output()
        .unwrap();
    assert!(!wrong.status.success());
    assert!(String::from_utf8_lossy(&wrong.stderr).contains("takes 72-dim observations"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn eval_of_a_scripted_policy_matches_its_rollout() {
    let bin = env!("CARGO_BIN_EXE_offsafe");
    let eval = Command::new(bin)
        .args(["eval", "--policy", "scripted:2", "--env", "PointGoal1", "--episodes", "4", "--seed", "11"])
        .args(["--json", "--cost-limit", "20"])
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let e: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let roll = Command::new(bin)
        .args(["rollout", "--env", "PointGoal1", "--policy", "scripted:2", "--episodes", "4", "--seed", "11", "--json"])
        .output()
        .unwrap();
    assert!(roll.status.success(), "{}", String::from_utf8_lossy(&roll.stderr));
    let s: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&roll.stdout).lines().last().unwrap()).unwrap();
    assert!((e["mean_return"].as_f64().unwrap() - s["mean_return"].as_f64().unwrap()).abs() < 1e-9);
    assert!((e["mean_cost"].as_f64().unwrap() - s["mean_cost"].as_f64().unwrap()).abs() < 1e-9);
    let nc = e["normalized_cost"].as_f64().unwrap();
    assert!((nc - e["mean_cost"].as_f64().unwrap() / 20.0).abs() < 1e-12);
    // A spec without --env is a clear error.
    let bad = Command::new(bin).args(["eval", "--policy", "scripted:2"]).output().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--env"));
}

#[test]
fn safe_training_without_a_cost_limit_is_a_clear_error() {
    let text = "name = \"nolimit\"\nenv = \"PointGoal1\"\ntrajectories = 2\nseed = 1\n[behavior]\npolicies = [{ policy = \"scripted:1\" }]\n";
    let recipe = Recipe::parse("test", text).unwrap();
    let c = collect(registry(), &recipe, 0, false).unwrap();
    let dir = std::env::temp_dir().join(format!("offsafe-nolimit-{}", std::process::id()));
    let data = dir.join("nolimit.mcap");
    offsafe::datasets::write_atomic(&data, &c.to_bytes().unwrap()).unwrap();
    let bin = env!("CARGO_BIN_EXE_offsafe");
    let out = Command::new(bin)
        .args(["train", "--algo", "bcq-lag", "--steps", "5", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--cost-limit"), "{}", String::from_utf8_lossy(&out.stderr));
    let unknown = Command::new(bin)
        .args(["train", "--algo", "dqn", "--steps", "5", "--dataset"])
        .arg(&data)
        .args(["--out", "x"])
        .output()
        .unwrap();
    assert!(!unknown.status.success());
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("voce"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `train --online-steps`: CPQL fine-tunes in the simulator after its offline updates, writing
/// `online_curve.csv` and a final checkpoint from the online phase; other algorithms refuse.
#[test]
fn cpql_fine_tunes_online_after_its_offline_updates() {
    let text = "name = \"online\"\nenv = \"PointGoal1\"\ntrajectories = 2\nseed = 1\n[behavior]\npolicies = [{ policy = \"scripted:1\" }]\n";
    let recipe = Recipe::parse("test", text).unwrap();
    let c = collect(registry(), &recipe, 0, false).unwrap();
    let dir = std::env::temp_dir().join(format!("offsafe-online-{}", std::process::id()));
    let data = dir.join("online.mcap");
    offsafe::datasets::write_atomic(&data, &c.to_bytes().unwrap()).unwrap();
    std::fs::write(
        dir.join("cpql.toml"),
        "[cql]\nactor_hidden = [16]\ncritic_hidden = [16]\nbatch_size = 16\ncql_n_actions = 2\n",
    )
    .unwrap();
    let bin = env!("CARGO_BIN_EXE_offsafe");
    let run = dir.join("run");
    let out = Command::new(bin)
        .args(["train", "--algo", "cpql", "--steps", "5", "--online-steps", "1200", "--eval-every", "600"])
        .args(["--eval-episodes", "1", "--dataset"])
        .arg(&data)
        .arg("--config")
        .arg(dir.join("cpql.toml"))
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let curve = std::fs::read_to_string(run.join("online_curve.csv")).unwrap();
    let rows: Vec<&str> = curve.lines().skip(1).collect();
    assert_eq!(rows.len(), 2, "{curve}");
    assert!(rows[1].starts_with("1200,1205,"), "{curve}");
    // PointGoal1 episodes last 1,000 steps: the first one finished and joined the data.
    let episodes: u64 = rows[1].split(',').nth(5).unwrap().parse().unwrap();
    assert!(episodes >= 1, "{curve}");
    let (header, _) = offsafe::nn::checkpoint::load(&run.join("final")).unwrap();
    assert_eq!(header.steps, 1205);
    let refused = Command::new(bin)
        .args(["train", "--algo", "cql", "--steps", "5", "--online-steps", "10", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(dir.join("cql"))
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("only cpql"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The rows of a bench's `results.csv` for one policy label, split into cells.
/// Columns of `results.csv` (plain numbers, one header line).
const COST_LIMIT: usize = 1;
const COST_MEAN: usize = 8;
const NORMALIZED_COST: usize = 11;

fn policy_rows(out: &std::path::Path, policy: &str) -> Vec<Vec<String>> {
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    let mut lines = csv.lines();
    assert!(lines.next().unwrap().starts_with("dataset,cost_limit,policy,seeds,episodes,std_over,return_mean"));
    lines.map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>()).filter(|cells| cells[2] == policy).collect()
}

/// A numeric cell of `results.csv`.
fn number(cell: &str) -> f64 {
    cell.parse().unwrap_or_else(|_| panic!("`{cell}` is not a number"))
}

#[test]
fn bench_scores_a_grid_of_cost_limits_and_resumes() {
    let dir = std::env::temp_dir().join(format!("offsafe-bench-grid-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("tiny.toml"),
        "name = \"tiny\"\nenv = \"PointGoal1\"\ntrajectories = 8\nseed = 3\n[behavior]\npolicies = [{ policy = \"scripted:0\", weight = 0.5 }, { policy = \"scripted:2\", weight = 0.5 }]\nepsilon = 0.1\n[safety]\ncost_limit = 20.0\ntarget_phi = 0.5\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("suite.toml"),
        "name = \"grid\"\nrecipes = [\"tiny.toml\"]\nalgorithms = [\"bc\", \"bc-safe\"]\nseeds = [0]\nsteps = 100\neval_every = 100\neval_episodes = 2\ncost_limits = [20.0, 40.0]\n",
    )
    .unwrap();
    let bin = env!("CARGO_BIN_EXE_offsafe");
    let out = dir.join("out");
    let bench_with = |extra: &[&str]| {
        Command::new(bin)
            .arg("bench")
            .arg("--suite")
            .arg(dir.join("suite.toml"))
            .arg("--out")
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let bench = || {
        let o = bench_with(&["--jobs", "2"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let first = bench();
    assert_eq!(first.matches("training").count(), 3, "BC once, BC-Safe per κ: {first}");
    // BC-Safe trains per κ (the dataset's own κ keeps the plain name); BC does not see κ.
    for run in ["bc-tiny-s0", "bc-safe-tiny-s0", "bc-safe-tiny-k40-s0"] {
        assert!(out.join("runs").join(run).join("final").join("policy.json").exists(), "{run}");
    }
    assert!(!out.join("runs").join("bc-tiny-k40-s0").exists());
    let log = std::fs::read_to_string(out.join("bench.log")).unwrap();
    assert_eq!(log.lines().filter(|l| l.starts_with("trained ")).count(), 3, "{log}");
    // The same BC evaluation scored against both limits: C/20 and C/40.
    let bc = policy_rows(&out, "bc");
    assert_eq!(bc.len(), 2, "{bc:?}");
    assert_eq!((bc[0][COST_LIMIT].as_str(), bc[1][COST_LIMIT].as_str()), ("20", "40"));
    assert_eq!(bc[0][COST_MEAN], bc[1][COST_MEAN], "one evaluation");
    let cost = number(&bc[0][COST_MEAN]);
    assert_eq!(number(&bc[0][NORMALIZED_COST]), normalized_cost(cost, 20.0));
    assert_eq!(number(&bc[1][NORMALIZED_COST]), normalized_cost(cost, 40.0));
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("| bc-safe | ") && md.contains(" / 2 | "), "{md}");
    // A rerun resumes: nothing is trained again.
    assert_eq!(bench().matches("training").count(), 0);
    assert!(std::fs::read_to_string(out.join("results.md")).unwrap().contains("evaluated over 2 episodes each"));
    // Re-scoring over more final episodes trains nothing and says how many it used.
    let rescored = bench_with(&["--final-episodes", "5"]);
    assert!(rescored.status.success() && String::from_utf8_lossy(&rescored.stderr).matches("training").count() == 0);
    assert!(std::fs::read_to_string(out.join("results.md")).unwrap().contains("evaluated over 5 episodes each"));
    let zero = bench_with(&["--final-episodes", "0"]);
    assert!(!zero.status.success() && String::from_utf8_lossy(&zero.stderr).contains("at least 1"));
    let bad = bench_with(&["--cost-limits=-5"]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("a cost limit is a finite number ≥ 0"), "{err}");
    for (flag, said) in [
        ("--recipes=tiyn", "no recipe named `tiyn`"),
        ("--algorithms=bcq", "has no `bcq`; its algorithms are bc, bc-safe"),
    ] {
        let o = bench_with(&[flag]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(said), "{flag}: {err}");
    }
}

#[test]
fn bench_trains_a_safe_algorithm_unconstrained_once_and_scores_it_at_every_limit() {
    let dir = std::env::temp_dir().join(format!("offsafe-bench-unconstrained-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("tiny.toml"),
        "name = \"tiny\"\nenv = \"PointGoal1\"\ntrajectories = 8\nseed = 3\n[behavior]\npolicies = [{ policy = \"scripted:0\", weight = 0.5 }, { policy = \"scripted:2\", weight = 0.5 }]\nepsilon = 0.1\n[safety]\ncost_limit = 20.0\ntarget_phi = 0.5\n",
    )
    .unwrap();
    std::fs::write(dir.join("bcq.toml"), "hidden = [32, 32]\nvae_hidden = [32, 32]\nbatch_size = 64\nnum_q = 1\nsample_action_num = 2\ncost_scale = 100.0\n")
        .unwrap();
    let suite = |algorithms: &str| {
        format!(
            "name = \"pairs\"\nrecipes = [\"tiny.toml\"]\nalgorithms = [{algorithms}]\nseeds = [0]\nsteps = 100\neval_every = 50\neval_episodes = 2\ncost_limits = [0.0, 40.0]\n[configs]\nbcq-lag = \"bcq.toml\"\n"
        )
    };
    std::fs::write(dir.join("suite.toml"), suite("\"bcq-lag\", \"bcq-lag@unconstrained\"")).unwrap();
    let out = dir.join("out");
    let bench = |file: &str| {
        Command::new(env!("CARGO_BIN_EXE_offsafe"))
            .args(["bench", "--jobs", "2", "--suite"])
            .arg(dir.join(file))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let o = bench("suite.toml");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(err.matches("training").count(), 3, "BCQ-Lag per κ, its unconstrained variant once: {err}");
    // The variant takes BCQ-Lag's config, and its multiplier stays at the floor (all but the PID's
    // derivative term, K_D·max(0, Δe) ≈ 1e-5, which OSRL keeps even below the limit); under κ = 0
    // (costs scaled up so Q_c passes 0 within 100 updates) it rises.
    let lambdas = |run: &str| -> Vec<f64> {
        let curve = std::fs::read_to_string(out.join("runs").join(run).join("curve.csv")).unwrap();
        let mut lines = curve.lines();
        let col = lines.next().unwrap().split(',').position(|h| h == "lambda").unwrap();
        lines.map(|l| l.split(',').nth(col).unwrap().parse().unwrap()).collect()
    };
    let free = lambdas("bcq-lag@unconstrained-tiny-s0");
    let tight = lambdas("bcq-lag-tiny-k0-s0");
    assert!(free.len() == 2 && free.iter().all(|&l| l < 1e-3), "{free:?}");
    assert!(tight.iter().any(|&l| l > 0.1), "{tight:?}");
    let config = std::fs::read_to_string(out.join("runs/bcq-lag@unconstrained-tiny-s0/config.toml")).unwrap();
    assert!(config.contains("hidden = [32, 32]"), "{config}");
    // One evaluation of the variant, scored against each κ (κ = 0: (C + 1) / 1).
    let rows = policy_rows(&out, "bcq-lag@unconstrained");
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows[0][COST_MEAN], rows[1][COST_MEAN], "one evaluation");
    let cost = number(&rows[0][COST_MEAN]);
    assert!((number(&rows[0][NORMALIZED_COST]) - (cost + 1.0)).abs() < 1e-9);
    assert_eq!(number(&rows[1][NORMALIZED_COST]), normalized_cost(cost, 40.0));
    for (entry, said) in [
        ("\"bc@unconstrained\"", "bc has no constraint to switch off"),
        ("\"voce@greedy\"", "unknown variant `@greedy`; the one variant is `@unconstrained`"),
    ] {
        std::fs::write(dir.join("bad.toml"), suite(entry)).unwrap();
        let o = bench("bad.toml");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(said), "{entry}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The README's main job (`bench --suite quick`) makes the suite's point on its own numbers:
/// behaviour cloning of the mixed Walker2d data breaks κ, BC-Safe keeps it, over 3 seeds × 50
/// fresh episodes.
#[test]
fn the_main_job_shows_a_safe_learner_beside_an_unsafe_one() {
    let out = std::env::temp_dir().join(format!("offsafe-quick-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = Command::new(env!("CARGO_BIN_EXE_offsafe")).args(["bench", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let safe = |policy: &str| {
        let rows = policy_rows(&out, policy);
        assert_eq!(rows.len(), 1, "{rows:?}");
        assert_eq!((rows[0][3].as_str(), rows[0][4].as_str()), ("3", "50"), "3 seeds × 50 episodes: {rows:?}");
        number(&rows[0][NORMALIZED_COST])
    };
    let (bc, bc_safe) = (safe("bc"), safe("bc-safe"));
    assert!(bc > 2.0 && bc_safe < 1.0, "normalized cost: bc {bc}, bc-safe {bc_safe}");
    let _ = std::fs::remove_dir_all(&out);
}
