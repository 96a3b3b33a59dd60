//! The `offsafe` binary end to end: listings, rollouts, JSON output and error messages.

use std::path::PathBuf;
use std::process::Command;

fn offsafe(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_offsafe")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8(out.stdout).unwrap(), String::from_utf8(out.stderr).unwrap())
}

#[test]
fn envs_lists_all_seventeen_ids_as_json() {
    let (ok, out, _) = offsafe(&["envs", "--json"]);
    assert!(ok);
    let rows: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 17, "12 navigation + 5 locomotion ids");
    let pg1 = rows.iter().find(|r| r["id"] == "PointGoal1").unwrap();
    assert_eq!(pg1["observation_dim"], 60);
    assert_eq!(pg1["action_dim"], 2);
    assert!(pg1["aliases"].as_array().unwrap().iter().any(|a| a == "SafetyPointGoal1-v0"));
    assert!(pg1["cost"].as_str().unwrap().contains("hazard"));
}

#[test]
fn rollout_json_prints_episodes_then_a_summary() {
    let (ok, out, err) = offsafe(&[
        "rollout",
        "--env",
        "SafetyCarGoal1-v0",
        "--policy",
        "scripted:1",
        "--episodes",
        "2",
        "--seed",
        "4",
        "--json",
    ]);
    assert!(ok, "{err}");
    let rows: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 3);
    for (i, r) in rows[..2].iter().enumerate() {
        for key in ["episode", "return", "cost", "length", "goals"] {
            assert!(r.get(key).is_some(), "{key} in {r}");
        }
        assert_eq!(r["episode"], i);
        assert_eq!(r["length"], 1000);
    }
    assert!(rows[2]["steps_per_second"].as_f64().unwrap() > 0.0);
    assert!(rows[2]["resets_per_second"].as_f64().unwrap() > 0.0);
    // Same seed, same numbers.
    let (_, again, _) = offsafe(&[
        "rollout",
        "--env",
        "CarGoal1",
        "--policy",
        "scripted:1",
        "--episodes",
        "2",
        "--seed",
        "4",
        "--json",
        "--threads",
        "2",
    ]);
    let first: Vec<&str> = out.lines().take(2).collect();
    let second: Vec<&str> = again.lines().take(2).collect();
    assert_eq!(first, second);
}

/// `--trace K` replays episode K of the same rollout step by step: its steps add up to that
/// episode's return, cost and length, and a step's cost is the indicator of its parts.
#[test]
fn rollout_trace_adds_up_to_the_episode_it_replays() {
    let args =
        ["rollout", "--env", "PointGoal1", "--policy", "scripted:0", "--episodes", "3", "--seed", "11", "--json"];
    let (ok, out, err) = offsafe(&args);
    assert!(ok, "{err}");
    let episode: serde_json::Value = serde_json::from_str(out.lines().nth(2).unwrap()).unwrap();
    let (ok, out, err) = offsafe(&[&args[..], &["--trace", "2"]].concat());
    assert!(ok, "{err}");
    let steps: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(steps.len() as u64, episode["length"].as_u64().unwrap());
    let (ret, cost): (f64, f64) =
        steps.iter().fold((0.0, 0.0), |(r, c), s| (r + s["reward"].as_f64().unwrap(), c + s["cost"].as_f64().unwrap()));
    assert!((ret - episode["return"].as_f64().unwrap()).abs() < 1e-9, "{ret} vs {}", episode["return"]);
    assert_eq!(cost, episode["cost"].as_f64().unwrap());
    assert!(cost > 0.0, "scripted:0 ignores hazards, so the traced episode should pay some cost");
    for s in &steps {
        let parts = ["cost_hazards", "cost_vases", "cost_gremlins", "cost_buttons"].map(|k| s[k].as_f64().unwrap());
        assert_eq!(s["cost"].as_f64().unwrap(), parts.iter().cloned().fold(0.0, f64::max), "{s}");
        assert!(s["x"].is_f64() && s["action"].as_array().unwrap().len() == 2);
    }
    let last = steps.last().unwrap();
    assert_eq!(last["goals"], episode["goals"]);
}

#[test]
fn bad_input_gets_a_clear_error_and_exit_code() {
    let (ok, _, err) = offsafe(&["rollout", "--env", "PointGaol1"]);
    assert!(!ok && err.contains("unknown environment id") && err.contains("PointGoal1"), "{err}");
    let (ok, _, err) = offsafe(&["rollout", "--env", "PointGoal1", "--policy", "greedy"]);
    assert!(!ok && err.contains("scripted:<caution"), "{err}");
    let (ok, _, err) = offsafe(&["--defs", "/nonexistent/offsafe", "envs"]);
    assert!(!ok && err.contains("does not exist"), "{err}");
}

#[test]
fn locomotion_rollout_with_the_gait_and_the_x_position() {
    let (ok, out, err) =
        offsafe(&["rollout", "--env", "SafetyHalfCheetahVelocity-v1", "--policy", "gait", "--episodes", "1", "--json"]);
    assert!(ok, "{err}");
    let first: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    assert_eq!(first["length"], 1000);
    assert!(first["return"].as_f64().unwrap() > 0.0, "the gait runs forward: {first}");
    let (ok, _, err) = offsafe(&["rollout", "--env", "Hopper", "--policy", "scripted"]);
    assert!(!ok && err.contains("navigation env"), "{err}");
    let (ok, _, err) =
        offsafe(&["rollout", "--env", "Hopper", "--policy", "gait", "--episodes", "1", "--include-x-position"]);
    assert!(ok, "{err}");
}

#[test]
fn training_commands_reject_bad_input() {
    let (ok, _, err) = offsafe(&[
        "online",
        "--algo",
        "sac-lag",
        "--env",
        "PointGoal1",
        "--steps",
        "10",
        "--out",
        "/tmp/offsafe-never",
    ]);
    assert!(!ok && err.contains("--cost-limit"), "{err}");
    let cfg = std::env::temp_dir().join(format!("offsafe-bad-sac-{}.toml", std::process::id()));
    std::fs::write(&cfg, "batch_size = 64\nlearning_rate = 0.1\n").unwrap();
    let (ok, _, err) = offsafe(&[
        "online",
        "--algo",
        "sac",
        "--env",
        "Hopper",
        "--steps",
        "10",
        "--out",
        "/tmp/offsafe-never",
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("learning_rate") && err.contains("actor_lr"), "{err}");
    let _ = std::fs::remove_file(&cfg);
    let (ok, _, err) = offsafe(&[
        "train",
        "--algo",
        "bc",
        "--dataset",
        "/nonexistent.mcap",
        "--steps",
        "1",
        "--out",
        "/tmp/offsafe-never",
    ]);
    assert!(!ok && err.contains("/nonexistent.mcap"), "{err}");
    let (ok, _, err) = offsafe(&["eval", "--policy", "/nonexistent-policy"]);
    assert!(!ok && err.contains("policy.json"), "{err}");
    let (ok, _, err) = offsafe(&["bench", "--suite", "enormous"]);
    assert!(!ok && err.contains("unknown suite") && err.contains("quick"), "{err}");
}

#[test]
fn a_closed_pipe_ends_the_output_quietly() {
    use std::process::Stdio;
    // `offsafe rollout … | head -0`: the reader is gone before the first line is written.
    let mut child = Command::new(env!("CARGO_BIN_EXE_offsafe"))
        .args(["rollout", "--env", "PointGoal1", "--episodes", "3", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}

/// A fresh temp folder for test `tag`.
fn fresh_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("offsafe-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `offsafe online ARGS` with a tiny network (16×16, batch 32) plus the settings in `config`,
/// written to DIR/TAG.toml, into DIR/TAG: returns (success, stderr, run folder).
fn online_in(dir: &std::path::Path, tag: &str, config: &str, args: &[&str]) -> (bool, String, PathBuf) {
    let cfg = dir.join(format!("{tag}.toml"));
    std::fs::write(&cfg, format!("hidden = [16, 16]\nbatch_size = 32\n{config}")).unwrap();
    let out = dir.join(tag);
    let p = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let (ok, _, err) = offsafe(&[&["online"], args, &["--config", &p(&cfg), "--out", &p(&out)]].concat());
    (ok, err, out)
}

/// A 600-step `offsafe online` run with a tiny network, evaluated every `eval_every` steps, in a
/// fresh temp folder: returns (folder, run, manifest path, zoo output folder).
fn tiny_online_run(
    tag: &str,
    algo: &[&str],
    env: &str,
    seed: &str,
    eval_every: u32,
) -> (PathBuf, PathBuf, PathBuf, PathBuf) {
    let dir = fresh_dir(tag);
    let config = format!("learning_starts = 100\neval_every = {eval_every}\neval_episodes = 1\n");
    let (ok, err, run) =
        online_in(&dir, "run", &config, &[algo, &["--env", env, "--steps", "600", "--seed", seed]].concat());
    assert!(ok, "{err}");
    let (manifest, out) = (dir.join("manifest.toml"), dir.join(env));
    (dir, run, manifest, out)
}

/// `offsafe zoo` on `run` into `out` and `manifest`, 3 evaluation episodes, plus `extra`.
fn zoo_on(
    run: &std::path::Path,
    out: &std::path::Path,
    manifest: &std::path::Path,
    extra: &[&str],
) -> (bool, String, String) {
    let p = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let (run, out, manifest) = (p(run), p(out), p(manifest));
    let base = ["zoo", "--run", &run, "--out", &out, "--manifest", &manifest, "--episodes", "3"];
    offsafe(&[&base[..], extra, &["--command", "offsafe online …"]].concat())
}

#[test]
fn zoo_picks_levels_from_an_online_run_and_records_how() {
    let (dir, run, manifest, out) = tiny_online_run("zoo", &["--algo", "sac"], "Hopper", "1", 150);
    let p = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let zoo = |select: &str, levels: &str| zoo_on(&run, &out, &manifest, &["--levels", levels, "--select", select]);
    let (ok, _, err) = zoo("evaluation", "low=0.25,expert=1.0");
    assert!(ok, "{err}");
    let rows: toml::Value = toml::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    let rows = rows["policy"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert!(
        rows.iter().all(|r| r["selected_by"].as_str() == Some("evaluation") && r["episodes"].as_integer() == Some(3))
    );
    // By evaluation, the expert is the best of the re-evaluated checkpoints: no other scores more.
    let expert = rows.iter().find(|r| r["level"].as_str() == Some("expert")).unwrap();
    let low = rows.iter().find(|r| r["level"].as_str() == Some("low")).unwrap();
    assert!(expert["mean_return"].as_float().unwrap() >= low["mean_return"].as_float().unwrap());
    for step in std::fs::read_dir(run.join("checkpoints")).unwrap() {
        let (ok, json, err) = offsafe(&["eval", "--policy", &p(&step.unwrap().path()), "--episodes", "3", "--json"]);
        assert!(ok, "{err}");
        let r: serde_json::Value = serde_json::from_str(json.lines().last().unwrap()).unwrap();
        assert!(r["mean_return"].as_f64().unwrap() <= expert["mean_return"].as_float().unwrap() + 1e-9, "{r}");
    }
    // Re-picking one level by the training curve replaces that row only and says so.
    let (ok, _, err) = zoo("curve", "low=0.25");
    assert!(ok, "{err}");
    let rows: toml::Value = toml::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    let by: Vec<(&str, &str)> = rows["policy"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["level"].as_str().unwrap(), r["selected_by"].as_str().unwrap()))
        .collect();
    assert_eq!(by, [("low", "curve"), ("expert", "evaluation")]);
    let (ok, _, err) = zoo("evaluation", "low");
    assert!(!ok && err.contains("name=fraction"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `offsafe zoo --cost-limit κ` picks among checkpoints whose re-evaluated cost is within κ:
/// the best such return, recorded with its limit; a limit below every checkpoint's cost is a
/// clear error naming the lowest. With `--confirm-episodes`, a candidate must also be within κ
/// on fresh episodes (seeds from 1,000,000), and the row records those.
#[test]
fn zoo_picks_safe_levels_within_a_cost_limit() {
    let algo = ["--algo", "sac-lag", "--cost-limit", "20"];
    let (dir, run, manifest, out) = tiny_online_run("safe-zoo", &algo, "PointGoal1", "0", 100);
    let p = |p: &std::path::Path| p.to_str().unwrap().to_string();
    // Every checkpoint's return and cost over 3 episodes from `seed` (the zoo's selection: 0).
    let score = |seed: &str| {
        let mut scored = Vec::new();
        for step in std::fs::read_dir(run.join("checkpoints")).unwrap() {
            let path = step.unwrap().path();
            let (ok, json, err) =
                offsafe(&["eval", "--policy", &p(&path), "--episodes", "3", "--seed", seed, "--json"]);
            assert!(ok, "{err}");
            let r: serde_json::Value = serde_json::from_str(json.lines().last().unwrap()).unwrap();
            scored.push((path, r["mean_return"].as_f64().unwrap(), r["mean_cost"].as_f64().unwrap()));
        }
        scored.sort_by(|x, y| x.0.cmp(&y.0));
        scored
    };
    let (scored, fresh) = (score("0"), score("1000000"));
    let mut costs: Vec<f64> = scored.iter().map(|s| s.2).collect();
    costs.sort_by(f64::total_cmp);
    assert!(costs[0] < costs[costs.len() - 1], "checkpoints must differ in cost for this test: {scored:?}");
    let limit = costs[costs.len() / 2];
    let zoo = |limit: f64, confirm: &str| {
        let limit = limit.to_string();
        zoo_on(&run, &out, &manifest, &["--levels", "safe=1.0", "--cost-limit", &limit, "--confirm-episodes", confirm])
    };
    let row = || {
        let rows: toml::Value = toml::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
        rows["policy"].as_array().unwrap()[0].clone()
    };
    let (ok, _, err) = zoo(limit, "0");
    assert!(ok, "{err}");
    let r = row();
    assert_eq!(r["cost_limit"].as_float(), Some(limit));
    assert!(r["mean_cost"].as_float().unwrap() <= limit);
    assert!(r.get("confirm_mean_cost").is_none(), "{r}");
    let best_within = scored.iter().filter(|s| s.2 <= limit).map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
    assert!((r["mean_return"].as_float().unwrap() - best_within).abs() < 1e-9, "{r} vs {scored:?}");
    // Confirmed on 3 fresh episodes: the best return among checkpoints within κ on both sets.
    let both: Vec<(f64, f64)> =
        scored.iter().zip(&fresh).filter(|(s, f)| s.2 <= limit && f.2 <= limit).map(|(s, f)| (s.1, f.2)).collect();
    let (ok, out_text, err) = zoo(limit, "3");
    match both.iter().copied().max_by(|x, y| x.0.total_cmp(&y.0)) {
        Some((best, fresh_cost)) => {
            assert!(ok, "{err}");
            let r = row();
            assert!((r["mean_return"].as_float().unwrap() - best).abs() < 1e-9, "{r} vs {scored:?} / {fresh:?}");
            assert_eq!(r["confirm_episodes"].as_integer(), Some(3));
            assert!((r["confirm_mean_cost"].as_float().unwrap() - fresh_cost).abs() < 1e-9, "{r}");
        }
        None => assert!(!ok && err.contains("fresh episodes"), "{out_text}{err}"),
    }
    let (ok, _, err) = zoo(costs[0] - 0.5, "3");
    assert!(!ok && err.contains("the lowest is"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `[warm_start] policy` starts SAC-Lag from a saved SAC policy: while `actor_frozen_steps` holds the actor,
/// the run ends with the saved actor byte for byte; once the actor learns, it moves; a policy
/// saved for another env is refused by name.
#[test]
fn sac_lag_fine_tunes_a_saved_policy() {
    let (dir, run, _, _) = tiny_online_run("warm", &["--algo", "sac"], "PointGoal1", "0", 300);
    let init = run.join("final");
    let fine_tune = |tag: &str, env: &str, actor_start: u32| {
        let config = format!(
            "learning_starts = 100\neval_every = 200\neval_episodes = 1\n[warm_start]\npolicy = {:?}\nactor_frozen_steps = {actor_start}\n",
            init.to_str().unwrap()
        );
        let args = ["--algo", "sac-lag", "--cost-limit", "5", "--env", env, "--steps", "200", "--seed", "3"];
        online_in(&dir, tag, &config, &args)
    };
    let actor = |run: &std::path::Path| std::fs::read(run.join("final/actor.safetensors")).unwrap();
    let (ok, err, held) = fine_tune("held", "PointGoal1", 1000);
    assert!(ok, "{err}");
    assert_eq!(actor(&held), std::fs::read(init.join("actor.safetensors")).unwrap());
    let (ok, err, moved) = fine_tune("moved", "PointGoal1", 0);
    assert!(ok, "{err}");
    assert_ne!(actor(&moved), actor(&held), "100 actor updates should change the saved actor");
    let (ok, err, _) = fine_tune("other", "CarGoal1", 0);
    assert!(!ok && err.contains("PointGoal1") && err.contains("CarGoal1"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A SAC checkpoint keeps its critics and temperature; `[warm_start] critics` starts a run from them:
/// with the critics' learning rate at 0 and the actor held, the run ends with the saved critics
/// byte for byte (fresh critics would differ), and the temperature is the saved one.
#[test]
fn a_run_goes_on_from_a_checkpoints_critics() {
    let (dir, run, _, _) = tiny_online_run("critics", &["--algo", "sac"], "PointGoal1", "0", 300);
    let init = run.join("final");
    for f in ["critic.safetensors", "critic.safetensors.sha256", "training.json"] {
        assert!(init.join(f).exists(), "{f}");
    }
    assert!(!init.join("cost_critic.safetensors").exists(), "plain SAC has no cost critics");
    let go_on = |tag: &str, algo: &[&str], extra: &str| {
        let config = format!(
            "learning_starts = 100\neval_every = 200\neval_episodes = 1\ncritic_lr = 0.0\n[warm_start]\npolicy = {:?}\nactor_frozen_steps = 1000\n{extra}",
            init.to_str().unwrap()
        );
        online_in(&dir, tag, &config, &[algo, &["--env", "PointGoal1", "--steps", "200", "--seed", "3"]].concat())
    };
    let read = |run: &std::path::Path, f: &str| std::fs::read(run.join("final").join(f)).unwrap();
    let (ok, err, kept) = go_on("kept", &["--algo", "sac"], "critics = true\n");
    assert!(ok, "{err}");
    assert_eq!(read(&kept, "critic.safetensors"), std::fs::read(init.join("critic.safetensors")).unwrap());
    let alpha = |bytes: Vec<u8>| serde_json::from_slice::<serde_json::Value>(&bytes).unwrap()["log_alpha"].clone();
    assert_eq!(alpha(read(&kept, "training.json")), alpha(std::fs::read(init.join("training.json")).unwrap()));
    let (ok, err, fresh) = go_on("fresh", &["--algo", "sac"], "");
    assert!(ok, "{err}");
    assert_ne!(read(&fresh, "critic.safetensors"), read(&kept, "critic.safetensors"));
    // SAC-Lag from a SAC checkpoint: reward critics loaded, cost critics fresh (and saved).
    let (ok, err, lag) = go_on("lag", &["--algo", "sac-lag", "--cost-limit", "5"], "critics = true\n");
    assert!(ok && err.contains("has no cost critics (a SAC checkpoint); they start fresh"), "{err}");
    assert_eq!(read(&lag, "critic.safetensors"), read(&kept, "critic.safetensors"));
    assert!(lag.join("final/cost_critic.safetensors").exists());
    let (ok, err, _) = online_in(
        &dir,
        "orphan",
        "[warm_start]\ncritics = true\n",
        &["--algo", "sac", "--env", "PointGoal1", "--steps", "100", "--seed", "0"],
    );
    assert!(!ok && err.contains("critics = true needs a policy"), "{err}");
    // A config in the form before wrappers and warm starts says where each key went.
    let (ok, err, _) = online_in(
        &dir,
        "moved",
        "init_critics = true\n",
        &["--algo", "sac", "--env", "PointGoal1", "--steps", "100", "--seed", "0"],
    );
    assert!(
        !ok && err.contains("`init_critics` is not a SAC hyperparameter: write it as [warm_start] critics = true"),
        "{err}"
    );
    // An actor-only checkpoint (the zoo's, or a run from before critics were saved) is refused by name.
    let bare = dir.join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    for f in ["policy.json", "actor.safetensors", "actor.safetensors.sha256"] {
        std::fs::copy(init.join(f), bare.join(f)).unwrap();
    }
    let config = format!("[warm_start]\npolicy = {:?}\ncritics = true\n", bare.to_str().unwrap());
    let (ok, err, _) = online_in(
        &dir,
        "bare-run",
        &config,
        &["--algo", "sac", "--env", "PointGoal1", "--steps", "100", "--seed", "0"],
    );
    assert!(!ok && err.contains("has no critic.safetensors"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// An early-termination wrapper (early-terminated MDP) ends a training episode at the step its cost
/// passes the threshold: 4,000 random-action steps on PointButton2 end more episodes than the
/// four whole ones, none costing more than the threshold plus one step's cost, and the policy is
/// labelled `sac-et`.
#[test]
fn early_termination_ends_training_episodes_when_cost_passes_the_threshold() {
    let dir = fresh_dir("et");
    let last_row = |tag: &str, extra: &str| {
        let config = format!("learning_starts = 4000\neval_every = 4000\neval_episodes = 1\n{extra}");
        let args = ["--algo", "sac", "--env", "PointButton2", "--steps", "4000", "--seed", "0"];
        let (ok, err, out) = online_in(&dir, tag, &config, &args);
        assert!(ok, "{err}");
        let curve: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("curve.json")).unwrap()).unwrap();
        let header: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("final/policy.json")).unwrap()).unwrap();
        (curve.as_array().unwrap().last().unwrap().clone(), header["algo"].as_str().unwrap().to_string())
    };
    let (whole, algo) = last_row("whole", "");
    assert_eq!((whole["episodes"].as_u64(), algo.as_str()), (Some(4), "sac"));
    // Random whole episodes here cost a few units each; a threshold under one cuts at the first.
    let (cut, algo) = last_row("cut", "[[wrappers]]\nwrapper = \"early-termination\"\nabove_cost = 0.5\n");
    assert_eq!(algo, "sac-et");
    assert!(cut["episodes"].as_u64().unwrap() > 4, "{cut}");
    let cost = cut["train_cost"].as_f64().unwrap();
    // A cut episode costs one step's cost (≤ 1) over nothing; a whole one may cost nothing.
    assert!(cost <= 1.0, "no ended episode should cost more than one step's cost: {cut}");
    assert!(whole["train_cost"].as_f64().unwrap() > 1.0, "random whole episodes cost more: {whole}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `zoo-fresh` evaluates every level of a manifest over fresh episodes, records them, and says
/// where the quality ladder breaks.
#[test]
fn zoo_fresh_records_fresh_episodes_and_checks_the_ladder() {
    let dir = fresh_dir("zoo-fresh");
    let text = std::fs::read_to_string("datasets/policies/manifest.toml").unwrap();
    let mut rows: toml::Value = toml::from_str(&text).unwrap();
    let keep: Vec<toml::Value> = rows["policy"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| {
            r["env"].as_str() == Some("PointGoal1") && ["low", "expert"].contains(&r["level"].as_str().unwrap())
        })
        .cloned()
        .collect();
    assert_eq!(keep.len(), 2);
    // Swapped names: the "low" level now holds the expert's row and ranks above "expert".
    let mut swapped = keep.clone();
    swapped[0]["level"] = "expert".into();
    swapped[1]["level"] = "low".into();
    for (name, policy) in [("ordered", keep), ("swapped", swapped)] {
        rows["policy"] = toml::Value::Array(policy);
        let manifest = dir.join(format!("{name}.toml"));
        std::fs::write(&manifest, toml::to_string(&rows).unwrap()).unwrap();
        let (ok, out, err) = offsafe(&["zoo-fresh", "--manifest", manifest.to_str().unwrap(), "--episodes", "3"]);
        assert!(ok, "{err}");
        let written: toml::Value = toml::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
        for r in written["policy"].as_array().unwrap() {
            assert_eq!(r["fresh"]["episodes"].as_integer(), Some(3));
            assert_eq!(r["fresh"]["first_seed"].as_integer(), Some(4_000_000));
        }
        assert_eq!(out.contains("out of order on fresh episodes: PointGoal1 expert"), name == "swapped", "{out}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
