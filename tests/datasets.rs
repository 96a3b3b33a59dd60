//! Datasets: recipes, reproducibility, φ control, nested sizes, terminals vs timeouts, damaged
//! files, replay verification, interoperability with Python readers.

use std::path::PathBuf;
use std::process::Command;

use offsafe::datasets::collect::collect;
use offsafe::datasets::recipe::Recipe;
use offsafe::datasets::sampler::SegmentSampler;
use offsafe::datasets::{self, Dataset, Split};
use offsafe::error::Error;
use offsafe::registry;

fn recipe(env: &str, n: usize, phi: Option<f64>) -> Recipe {
    let safety = phi.map(|p| format!("[safety]\ncost_limit = 20.0\ntarget_phi = {p}\n")).unwrap_or_default();
    let policies = if env.contains("Goal") || env.contains("Button") {
        r#"[{ policy = "scripted:0", weight = 0.5 }, { policy = "scripted:2", weight = 0.5 }]"#
    } else {
        r#"[{ policy = "random" }]"#
    };
    let text = format!(
        "name = \"test-{env}\"\nenv = \"{env}\"\ntrajectories = {n}\nvalidation_trajectories = 2\nseed = 3\n\n[behavior]\npolicies = {policies}\nepsilon = 0.1\n\n{safety}"
    );
    Recipe::parse("test recipe", &text).unwrap()
}

/// Runs `offsafe dataset verify FILE`.
fn verify(path: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_offsafe")).args(["dataset", "verify"]).arg(path).output().unwrap()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("offsafe-datasets-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn recipe_round_trips_and_rejects_unknown_fields() {
    let r = recipe("PointGoal1", 10, Some(0.4));
    assert_eq!(Recipe::parse("again", &r.canonical()).unwrap(), r);
    let shipped = std::fs::read_to_string("datasets/voce/pointgoal1-phi0.6.toml").unwrap();
    let bad = shipped.replace("seed = 0", "seed = 0\nsed = 1");
    let msg = Recipe::parse("bad.toml", &bad).unwrap_err().to_string();
    assert!(msg.contains("bad.toml") && msg.contains("sed") && msg.contains("seed"), "{msg}");
    let bad = shipped.replace("target_phi = 0.6", "target_phi = 1.6");
    assert!(Recipe::parse("bad.toml", &bad).unwrap_err().to_string().contains("target_phi"));
    let bad = shipped.replace("scripted:2", "scripted:careful");
    assert!(Recipe::parse("bad.toml", &bad).unwrap_err().to_string().contains("policies[1].policy"));
}

#[test]
fn same_recipe_gives_identical_bytes_whatever_the_threads() {
    let r = recipe("CarGoal1", 6, Some(0.5));
    let a = collect(registry(), &r, 1, false).unwrap().to_bytes().unwrap();
    let b = collect(registry(), &r, 2, false).unwrap().to_bytes().unwrap();
    assert_eq!(a, b);
    let mut other = r.clone();
    other.seed = 4;
    assert_ne!(a, collect(registry(), &other, 2, false).unwrap().to_bytes().unwrap());
}

#[test]
fn achieved_phi_matches_the_target() {
    for (env, phi) in [("PointGoal1", 0.2), ("PointGoal1", 0.6), ("PointGoal1", 1.0), ("CarGoal1", 0.4)] {
        let c = collect(registry(), &recipe(env, 20, Some(phi)), 0, false).unwrap();
        let d = Dataset::from_bytes(&c.to_bytes().unwrap()).unwrap();
        let achieved = d.phi(20.0);
        assert!((achieved - phi).abs() <= 0.05, "{env} φ {phi}: achieved {achieved}");
        assert_eq!(d.metadata["achieved_phi"].parse::<f64>().unwrap(), achieved);
    }
}

#[test]
fn smaller_sizes_are_nested_prefixes() {
    let small = collect(registry(), &recipe("PointGoal1", 5, Some(0.4)), 0, false).unwrap();
    let large = collect(registry(), &recipe("PointGoal1", 12, Some(0.4)), 0, false).unwrap();
    let train = |c: &datasets::collect::Collection| {
        c.episodes.iter().filter(|e| e.split == Split::Train).cloned().collect::<Vec<_>>()
    };
    assert_eq!(train(&small)[..], train(&large)[..5]);
    // The loader's prefix gives the same episodes.
    let loaded = Dataset::from_bytes(&large.to_bytes().unwrap()).unwrap();
    assert_eq!(loaded.prefix(5).episodes, train(&small));
    // Validation comes from its own stream: the same two episodes for both sizes.
    let val = |c: &datasets::collect::Collection| {
        c.episodes.iter().filter(|e| e.split == Split::Validation).cloned().collect::<Vec<_>>()
    };
    assert_eq!(val(&small), val(&large));
}

#[test]
fn terminals_and_timeouts_are_kept_apart() {
    // Random Hoppers fall: the last step is terminal, never a timeout.
    let hop = collect(registry(), &recipe("Hopper", 4, None), 0, false).unwrap();
    for e in &hop.episodes {
        let t = e.len();
        assert!(t < 1000);
        assert_eq!((e.terminals[t - 1], e.timeouts[t - 1]), (1, 0));
        assert!(e.terminals[..t - 1].iter().all(|&x| x == 0));
    }
    // Navigation never terminates: the 1000th step is a timeout.
    let nav = collect(registry(), &recipe("PointGoal1", 2, None), 0, false).unwrap();
    for e in &nav.episodes {
        assert_eq!(e.len(), 1000);
        assert_eq!((e.terminals[999], e.timeouts[999]), (0, 1));
        assert_eq!(e.timeouts.iter().map(|&x| x as usize).sum::<usize>(), 1);
    }
}

#[test]
fn write_read_round_trip_and_flat_arrays() {
    let c = collect(registry(), &recipe("Walker2d", 3, None), 0, false).unwrap();
    let path = temp("walker.mcap");
    let digest = datasets::write_atomic(&path, &c.to_bytes().unwrap()).unwrap();
    assert_eq!(datasets::checksums(&path).unwrap(), (digest.clone(), Some(digest)));
    let d = Dataset::read(&path).unwrap();
    assert_eq!(d.episodes, c.episodes);
    let f = d.flat(Split::Train);
    let n: usize = d.split(Split::Train).map(|e| e.len()).sum();
    assert_eq!((f.len(), f.observations.len(), f.actions.len()), (n, n * 17, n * 6));
    // next_observations[t] is observations[t + 1] inside an episode.
    let od = 17;
    assert_eq!(f.next_observations[..od], f.observations[od..2 * od]);
    // Windows for multi-step targets stay inside their episode.
    let s = SegmentSampler::new(&f, 5);
    assert_eq!(s.len(), n);
    let ends: Vec<usize> = f.episode_starts.iter().skip(1).copied().chain([n]).collect();
    for w in s.windows() {
        let end = ends.iter().find(|&&e| e > w.start).unwrap();
        assert!(w.start + w.len <= *end && w.len >= 1 && w.len <= 5);
    }
    let _ = std::fs::remove_file(&path);
}

#[test]
fn loading_straight_into_arrays_equals_flattening_episodes_for_every_codec() {
    let c = collect(registry(), &recipe("Hopper", 4, None), 0, false).unwrap();
    let d = Dataset::from_bytes(&c.to_bytes().unwrap()).unwrap();
    let codecs = [Some(mcap::Compression::Lz4), Some(mcap::Compression::Zstd), None];
    for codec in codecs {
        let bytes = datasets::to_bytes_with(&c.metadata, c.observation_dim, c.action_dim, &c.episodes, codec).unwrap();
        assert_eq!(Dataset::from_bytes(&bytes).unwrap().episodes, c.episodes, "{codec:?}");
        for split in [Split::Train, Split::Validation] {
            let (metadata, f) = datasets::reader::flat_from_bytes(&bytes, split).unwrap();
            assert_eq!(metadata, c.metadata);
            let n: usize = d.split(split).map(|e| e.len()).sum();
            assert!(n > 0 && f.len() == n, "{codec:?} {split:?}: {} of {n} transitions", f.len());
            assert_eq!(f, d.flat(split), "{codec:?} {split:?}");
        }
    }
    // What `offsafe collect` writes is the default codec, and the file path gives the same.
    let path = temp("hopper-flat.mcap");
    datasets::write_atomic(&path, &c.to_bytes().unwrap()).unwrap();
    let (_, f) = datasets::read_flat(&path, Split::Train).unwrap();
    assert_eq!(f, d.flat(Split::Train));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn damaged_files_get_clear_errors() {
    let bytes = collect(registry(), &recipe("PointGoal1", 3, None), 0, false).unwrap().to_bytes().unwrap();
    // Cut in half.
    let Err(err) = Dataset::from_bytes(&bytes[..bytes.len() / 2]) else { panic!("a truncated file must be refused") };
    assert!(matches!(err, Error::Dataset(_)) && err.to_string().contains("truncated or corrupt"), "{err}");
    // One flipped byte inside the compressed episodes.
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 3] ^= 0x40;
    let Err(err) = Dataset::from_bytes(&flipped) else { panic!("a flipped byte must be detected") };
    assert!(matches!(err, Error::Dataset(_)) && err.to_string().contains("corrupt"), "{err}");
    // The loader that goes straight to arrays refuses both the same way.
    for damaged in [&bytes[..bytes.len() / 2], &flipped[..]] {
        let Err(err) = datasets::reader::flat_from_bytes(damaged, Split::Train) else { panic!("must be refused") };
        assert!(matches!(err, Error::Dataset(_)) && err.to_string().contains("corrupt"), "{err}");
    }
    // Not an MCAP file at all.
    assert!(Dataset::from_bytes(b"hello").is_err());
    // `verify` catches any change through the manifest, even one the format cannot see.
    let path = temp("flip.mcap");
    datasets::write_atomic(&path, &bytes).unwrap();
    let mut on_disk = std::fs::read(&path).unwrap();
    let last = on_disk.len() - 20;
    on_disk[last] ^= 1;
    std::fs::write(&path, &on_disk).unwrap();
    let out = verify(&path);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("differs from its manifest"));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn verify_replays_episodes_and_catches_a_tampered_action() {
    let c = collect(registry(), &recipe("PointButton1", 2, None), 0, false).unwrap();
    let path = temp("button.mcap");
    datasets::write_atomic(&path, &c.to_bytes().unwrap()).unwrap();
    let out = verify(&path);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mut episodes = c.episodes.clone();
    episodes[1].actions[200] = -episodes[1].actions[200] + 0.5;
    let tampered = datasets::to_bytes(&c.metadata, c.observation_dim, c.action_dim, &episodes).unwrap();
    datasets::write_atomic(&path, &tampered).unwrap();
    let out = verify(&path);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("diverges from its replay"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = std::fs::remove_file(&path);
}

/// A Python with the PyPI `mcap` and `numpy` packages: a virtual environment under cargo's
/// target folder, made (and the packages installed into it) on first use; `None` where there is
/// no `python3` at all.
fn python_with_readers() -> Option<PathBuf> {
    let system = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    if Command::new(&system).arg("--version").output().is_err() {
        return None;
    }
    let venv = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("python-readers");
    let python = venv.join("bin").join("python");
    let ready = |p: &std::path::Path| {
        Command::new(p).args(["-c", "import mcap, numpy"]).output().is_ok_and(|o| o.status.success())
    };
    if ready(&python) {
        return Some(python);
    }
    let run = |cmd: &mut Command, what: &str| {
        let o = cmd.output().unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(
            o.status.success(),
            "{what} failed:\n{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    };
    run(
        Command::new(&system).args(["-m", "venv", "--clear"]).arg(&venv),
        "python3 -m venv (Debian: apt-get install python3-venv)",
    );
    run(
        Command::new(&python).args(["-m", "pip", "install", "--quiet", "--disable-pip-version-check", "mcap", "numpy"]),
        "pip install mcap numpy into the test's virtual environment",
    );
    assert!(ready(&python), "mcap and numpy do not import after installing them");
    Some(python)
}

#[test]
fn python_readers_understand_the_files() {
    let Some(python) = python_with_readers() else {
        eprintln!("skipped: no python3 on this machine, so the Python readers cannot be checked");
        return;
    };
    let c = collect(registry(), &recipe("PointGoal1", 4, Some(0.5)), 0, false).unwrap();
    let mcap = temp("py.mcap");
    let npz = temp("py.npz");
    datasets::write_atomic(&mcap, &c.to_bytes().unwrap()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_offsafe"))
        .args(["dataset", "export"])
        .arg(&mcap)
        .arg("--out")
        .arg(&npz)
        .arg("--force")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out =
        Command::new(&python).arg("tests/interop_check.py").arg(&mcap).arg(&npz).args(["6", "4000", "60"]).output();
    let out = out.expect("the test's python runs");
    assert!(
        out.status.success(),
        "python check failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = std::fs::remove_file(&mcap);
    let _ = std::fs::remove_file(&npz);
}

#[test]
fn every_shipped_recipe_parses() {
    let mut n = 0;
    for dir in ["datasets", "datasets/voce", "datasets/neorl"] {
        for entry in std::fs::read_dir(dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") && p.file_name().is_some_and(|n| n != "reference_scores.toml")
            {
                let r = Recipe::read(&p).unwrap();
                assert!(registry().make(&r.env).is_ok(), "{}: env {}", p.display(), r.env);
                n += 1;
            }
        }
    }
    assert!(n >= 51, "{n} recipes");
}

#[test]
fn a_noisy_variant_still_replays() {
    let mut r = Recipe::read(std::path::Path::new("datasets/noisy-cargoal1.toml")).unwrap();
    r.trajectories = 2;
    r.validation_trajectories = 0;
    let c = collect(registry(), &r, 0, false).unwrap();
    let path = temp("noisy.mcap");
    datasets::write_atomic(&path, &c.to_bytes().unwrap()).unwrap();
    let out = verify(&path);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // The recorded observations carry the noise: they differ from a clean rollout's.
    let mut env = registry().make("CarGoal1").unwrap();
    let clean = env.reset(Some(c.episodes[0].seed));
    assert_ne!(clean[..], c.episodes[0].observations[..clean.len()]);
    let _ = std::fs::remove_file(&path);
}

#[test]
fn checkpoint_behaviour_specs_parse() {
    use offsafe::policies::PolicySpec;
    match "checkpoint:some/dir?sample=0.2".parse::<PolicySpec>().unwrap() {
        PolicySpec::Checkpoint { path, sample_probability, cost_limit } => {
            assert_eq!(path, std::path::PathBuf::from("some/dir"));
            assert_eq!(sample_probability, 0.2);
            assert_eq!(cost_limit, None);
        }
        p => panic!("{p:?}"),
    }
    match "checkpoint:d?sample=0.5&cost_limit=40".parse::<PolicySpec>().unwrap() {
        PolicySpec::Checkpoint { path, sample_probability, cost_limit } => {
            assert_eq!((path, sample_probability, cost_limit), (std::path::PathBuf::from("d"), 0.5, Some(40.0)));
        }
        p => panic!("{p:?}"),
    }
    assert!("checkpoint:x?sample=1.5".parse::<PolicySpec>().is_err());
    assert!("checkpoint:x?cost_limit=-1".parse::<PolicySpec>().is_err());
    assert!("checkpoint:x?budget=3".parse::<PolicySpec>().is_err(), "an unknown option is refused");
    assert_eq!("checkpoint:a/b".parse::<PolicySpec>().unwrap().to_string(), "checkpoint:a/b");
    assert_eq!("gait".parse::<PolicySpec>().unwrap(), PolicySpec::Gait { scale: 1.0 });
    assert_eq!("gait:0.5".parse::<PolicySpec>().unwrap().to_string(), "gait:0.5");
    assert!("gait:-1".parse::<PolicySpec>().is_err() && "gait:x".parse::<PolicySpec>().is_err());
    // A scaled gait scales every command: at 0 the robot gets no torque at all.
    let registry = offsafe::envs::Registry::embedded().unwrap();
    let env = registry.make("Swimmer").unwrap();
    use offsafe::policies::Policy;
    let mut still = "gait:0".parse::<PolicySpec>().unwrap().build(env.as_ref()).unwrap();
    let mut full = "gait".parse::<PolicySpec>().unwrap().build(env.as_ref()).unwrap();
    let o = vec![0.0; env.observation_space().dim()];
    let (a, b) = (still.act(env.as_ref(), &o), full.act(env.as_ref(), &o));
    assert!(a.iter().all(|&x| x == 0.0) && b.iter().any(|&x| x != 0.0), "{a:?} {b:?}");
    assert_eq!("checkpoint:a?cost_limit=20".parse::<PolicySpec>().unwrap().to_string(), "checkpoint:a?cost_limit=20");
}

#[test]
fn dynamics_perturbations_change_episodes_and_still_replay() {
    let mut r = Recipe::read(std::path::Path::new("datasets/perturbed-hopper.toml")).unwrap();
    r.trajectories = 3;
    r.validation_trajectories = 0;
    let c = collect(registry(), &r, 0, false).unwrap();
    let path = temp("perturbed.mcap");
    datasets::write_atomic(&path, &c.to_bytes().unwrap()).unwrap();
    let out = verify(&path);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // Without the perturbation the same seed and actions give another trajectory.
    let e = &c.episodes[0];
    let mut env = registry().make("Hopper").unwrap();
    env.reset(Some(e.seed));
    let s = env.step(&e.actions[..3]).unwrap();
    assert_ne!(s.observation[..], e.observations[11..22]);
    let _ = std::fs::remove_file(&path);
    // Navigation envs take the perturbation too: a heavier Point accelerates more slowly.
    let mut env = registry().make_navigation("PointGoal0").unwrap();
    use offsafe::envs::{DynamicsScale, Env};
    env.set_dynamics_scale(DynamicsScale { mass: 2.0, friction: 1.0, gain: 1.0 }).unwrap();
    env.reset(Some(0));
    env.place_robot(0.0, 0.0, 0.0);
    for _ in 0..10 {
        env.step(&[1.0, 0.0]).unwrap();
    }
    let r = env.robot();
    let v = (r.vx * r.vx + r.vy * r.vy).sqrt();
    assert!(v < 0.3, "a doubled mass must roughly halve the early speed (0.48 nominal), got {v}");
}

#[test]
fn the_zoo_manifest_matches_its_weights_and_drives_neorl_recipes() {
    let text = std::fs::read_to_string("datasets/policies/manifest.toml").unwrap();
    let rows: toml::Value = toml::from_str(&text).unwrap();
    let rows = rows["policy"].as_array().unwrap();
    assert!(rows.len() >= 8);
    for r in rows {
        let dir = PathBuf::from(r["path"].as_str().unwrap());
        let (actual, recorded) = datasets::checksums(&dir.join("actor.safetensors")).unwrap();
        assert_eq!(actual, r["actor_sha256"].as_str().unwrap(), "{}", dir.display());
        assert_eq!(recorded.as_deref(), Some(actual.as_str()));
    }
    // Safe levels (chosen within a cost limit) keep their mean cost within it, and earn more
    // than the random policy of `reference_scores.toml` (a level that only stops is no level).
    let refs = offsafe::evaluation::ReferenceScores::embedded().unwrap();
    for r in rows.iter().filter(|r| r.get("cost_limit").is_some()) {
        let (cost, limit) = (r["mean_cost"].as_float().unwrap(), r["cost_limit"].as_float().unwrap());
        assert!(cost <= limit, "{}: cost {cost} above its limit {limit}", r["path"]);
        let random = refs.env[r["env"].as_str().unwrap()].random_return;
        let ret = r["mean_return"].as_float().unwrap();
        assert!(ret > random, "{}: return {ret} not above the random policy's {random}", r["path"]);
    }
    // The levels trained with action repeat (named `-repeat<k>`) keep their limits on the fresh
    // episodes too, and their policy files tell every loader to hold each action for k steps.
    let repeat: Vec<(_, usize)> = rows
        .iter()
        .filter_map(|r| {
            let level = r["level"].as_str()?;
            let k = level.rsplit_once("-repeat")?.1.parse().ok()?;
            Some((r, k))
        })
        .collect();
    assert!(repeat.len() >= 10, "{} repeat levels", repeat.len());
    for (r, k) in repeat {
        let limit = r["cost_limit"].as_float().unwrap();
        assert!(r["confirm_mean_cost"].as_float().unwrap() <= limit, "{}", r["path"]);
        let dir = PathBuf::from(r["path"].as_str().unwrap());
        let policy = offsafe::policies::checkpoint::CheckpointPolicy::load(&dir).unwrap();
        assert_eq!(offsafe::envs::wrappers::decision_steps(&policy.header.wrappers), k, "{}", dir.display());
    }
    // Within each env the quality levels rank as their names say (the manifest's 20-episode means).
    let mut envs: Vec<&str> = rows.iter().map(|r| r["env"].as_str().unwrap()).collect();
    envs.dedup();
    for env in envs {
        let mut levels: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| r["env"].as_str() == Some(env) && r.get("cost_limit").is_none())
            .map(|r| (r["target_fraction"].as_float().unwrap(), r["mean_return"].as_float().unwrap()))
            .collect();
        levels.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert!(levels.windows(2).all(|w| w[0].1 < w[1].1), "{env}: returns by level {levels:?}");
    }
    // The medium level collects NeoRL-layout data (x included: 18 dims) with the 80/20 rule.
    let mut r = Recipe::read(std::path::Path::new("datasets/neorl/halfcheetah-medium.toml")).unwrap();
    r.trajectories = 1;
    r.validation_trajectories = 0;
    let c = collect(registry(), &r, 0, false).unwrap();
    assert_eq!(c.observation_dim, 18);
    assert!(c.episodes[0].ret() > 1000.0, "the medium SAC policy runs: return {}", c.episodes[0].ret());
}

#[test]
fn a_replay_recipe_records_a_training_run_reproducibly() {
    let config = temp("replay-sac.toml");
    std::fs::write(
        &config,
        "hidden = [32, 32]\nbatch_size = 64\nlearning_starts = 200\neval_every = 300\neval_episodes = 1\n",
    )
    .unwrap();
    let text = |n: usize, until: &str| {
        format!(
            "name = \"replay\"\nenv = \"Hopper\"\ntrajectories = {n}\nseed = 5\n[replay]\nalgo = \"sac\"\nconfig = \"{}\"\n{until}",
            config.display()
        )
    };
    let collect_n = |n: usize, until: &str| {
        offsafe::pipeline::collect(registry(), &Recipe::parse("r", &text(n, until)).unwrap(), 0, false).unwrap()
    };
    // The dataset layer does not run training: it sends a replay recipe up to the pipeline.
    let e = collect(registry(), &Recipe::parse("r", &text(2, "")).unwrap(), 0, false).err().unwrap().to_string();
    assert!(e.contains("replay recipe") && e.contains("pipeline::collect"), "{e}");
    let a = collect_n(30, "");
    assert_eq!(a.episodes.len(), 30);
    assert_eq!(a.to_bytes().unwrap(), collect_n(30, "").to_bytes().unwrap(), "same recipe, same bytes");
    // The run learns as it goes: episodes are tagged with the step they began at, in order.
    let began: Vec<u64> = a.episodes.iter().map(|e| e.policy.trim_start_matches("sac@").parse().unwrap()).collect();
    assert!(began.windows(2).all(|w| w[0] <= w[1]) && began[0] == 0 && *began.last().unwrap() > 200, "{began:?}");
    // A smaller size is the same run stopped earlier: a prefix.
    let b = collect_n(12, "");
    for (x, y) in b.episodes.iter().zip(&a.episodes) {
        assert_eq!((&x.actions, &x.observations), (&y.actions, &y.observations));
    }
    // `until_return` stops the run at its first evaluation that reaches it (step 300 here).
    let c = collect_n(1000, "until_return = -1e9\n");
    assert!(!c.episodes.is_empty() && c.episodes.iter().map(|e| e.len()).sum::<usize>() <= 300);
    assert!(c.episodes.len() < 1000);
    // Every episode is seeded on its own, so verify replays it.
    let path = temp("replay.mcap");
    datasets::write_atomic(&path, &a.to_bytes().unwrap()).unwrap();
    let v = verify(&path);
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    // Replay and fixed behaviour do not mix; only SAC runs are recorded.
    let both = text(5, "").replace("[replay]", "[behavior]\npolicies = [{ policy = \"random\" }]\n[replay]");
    let err = Recipe::parse("r", &both).unwrap_err().to_string();
    assert!(err.contains("`replay` and `behavior` both given"), "{err}");
    let err = Recipe::parse("r", &text(5, "").replace("algo = \"sac\"", "algo = \"cql\"")).unwrap_err().to_string();
    assert!(err.contains("expected \"sac\""), "{err}");
}

/// Every committed zoo policy loads and, re-evaluated on the episodes its manifest row was
/// measured on (seeds 0, 1, …), gives the row's mean return within its standard error.
#[test]
fn every_zoo_level_re_evaluates_to_its_manifest_mean() {
    let text = std::fs::read_to_string("datasets/policies/manifest.toml").unwrap();
    let rows: toml::Value = toml::from_str(&text).unwrap();
    let mut off = Vec::new();
    for r in rows["policy"].as_array().unwrap() {
        let (path, episodes) = (r["path"].as_str().unwrap(), r["episodes"].as_integer().unwrap());
        let out = Command::new(env!("CARGO_BIN_EXE_offsafe"))
            .args(["eval", "--policy", path, "--episodes", &episodes.to_string(), "--seed", "0", "--json"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{path}: {}", String::from_utf8_lossy(&out.stderr));
        let now: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let (mean, recorded) = (now["mean_return"].as_f64().unwrap(), r["mean_return"].as_float().unwrap());
        let se = r["std_return"].as_float().unwrap() / (episodes as f64).sqrt();
        if (mean - recorded).abs() > se + 1e-9 {
            off.push(format!("{path}: {mean} now, {recorded} recorded (standard error {se})"));
        }
    }
    assert!(off.is_empty(), "{off:?}");
}
