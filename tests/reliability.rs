//! Reliability: outputs never replace what is not ours, damaged files are refused, bytes do not
//! depend on the thread count, every number a user gives is checked, and an interrupted run is
//! restarted, never scored.

use std::path::{Path, PathBuf};
use std::process::Command;

use offsafe::datasets::collect::collect;
use offsafe::datasets::recipe::Recipe;
use offsafe::datasets::{self, Dataset};
use offsafe::output::{Claim, Overwrite, temporary_path};
use offsafe::registry;

fn offsafe(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_offsafe")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8(out.stdout).unwrap(), String::from_utf8(out.stderr).unwrap())
}

fn fresh_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("offsafe-reliability-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

/// A small φ-controlled PointGoal1 recipe (`trajectories` episodes, half within κ = 20).
fn tiny_recipe(trajectories: usize, seed: u64) -> String {
    format!(
        "name = \"tiny\"\nenv = \"PointGoal1\"\ntrajectories = {trajectories}\nseed = {seed}\n[behavior]\npolicies = [{{ policy = \"scripted:0\", weight = 0.5 }}, {{ policy = \"scripted:2\", weight = 0.5 }}]\nepsilon = 0.1\n[safety]\ncost_limit = 20.0\ntarget_phi = 0.5\n"
    )
}

/// The tiny recipe written to DIR/tiny.toml and collected to DIR/tiny.mcap.
fn tiny_dataset(dir: &Path) -> PathBuf {
    let recipe = dir.join("tiny.toml");
    std::fs::write(&recipe, tiny_recipe(4, 3)).unwrap();
    let data = dir.join("tiny.mcap");
    let (ok, _, err) = offsafe(&["collect", "--recipe", &s(&recipe), "--out", &s(&data)]);
    assert!(ok, "{err}");
    data
}

#[test]
fn outputs_refuse_links_devices_and_existing_files() {
    let dir = fresh_dir("outputs");
    let recipe = dir.join("tiny.toml");
    std::fs::write(&recipe, tiny_recipe(2, 1)).unwrap();
    let collect_to = |out: &Path, extra: &[&str]| {
        offsafe(&[&["collect", "--recipe", &s(&recipe), "--out", &s(out)], extra].concat())
    };

    // A device is not a file: /dev/null stays the device.
    let (ok, _, err) = collect_to(Path::new("/dev/null"), &["--force"]);
    assert!(!ok && err.contains("not a regular file"), "{err}");
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        assert!(std::fs::metadata("/dev/null").unwrap().file_type().is_char_device());
    }
    // A folder neither.
    std::fs::create_dir_all(dir.join("folder.mcap")).unwrap();
    let (ok, _, err) = collect_to(&dir.join("folder.mcap"), &["--force"]);
    assert!(!ok && err.contains("not a regular file"), "{err}");

    // A link is refused and left as it is, and so is what it points to.
    let real = dir.join("real.mcap");
    std::fs::write(&real, "precious").unwrap();
    let link = dir.join("link.mcap");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    let (ok, _, err) = collect_to(&link, &["--force"]);
    assert!(!ok && err.contains("symbolic link"), "{err}");
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert_eq!(std::fs::read_to_string(&real).unwrap(), "precious");

    // An existing file is kept unless --force.
    let other = dir.join("other.mcap");
    std::fs::write(&other, "precious").unwrap();
    let (ok, _, err) = collect_to(&other, &[]);
    assert!(!ok && err.contains("already exists") && err.contains("--force"), "{err}");
    assert_eq!(std::fs::read_to_string(&other).unwrap(), "precious");
    let (ok, out, err) = collect_to(&other, &["--force"]);
    assert!(ok, "{err}");
    assert!(Dataset::read(&other).is_ok());
    let digest = out.split("sha256 ").nth(1).unwrap().split_whitespace().next().unwrap().to_string();
    assert_eq!(
        std::fs::read_to_string(datasets::manifest_path(&other)).unwrap().split_whitespace().next().unwrap(),
        digest
    );

    // What a killed writer left (its temporary file) is taken over and removed by the next write.
    let fresh = dir.join("fresh.mcap");
    std::fs::write(temporary_path(&fresh), "left by a killed writer").unwrap();
    let (ok, _, err) = collect_to(&fresh, &[]);
    assert!(ok, "{err}");
    assert!(!temporary_path(&fresh).exists() && Dataset::read(&fresh).is_ok());

    // The export refuses the same way and writes a manifest too.
    let npz = dir.join("sub").join("tiny.npz");
    let (ok, _, err) = offsafe(&["dataset", "export", &s(&fresh), "--out", &s(&npz)]);
    assert!(ok && npz.exists() && datasets::manifest_path(&npz).exists(), "{err}");
    let (ok, _, err) = offsafe(&["dataset", "export", &s(&fresh), "--out", &s(&npz)]);
    assert!(!ok && err.contains("already exists"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_claim_is_exclusive_and_leaves_nothing_behind() {
    let dir = fresh_dir("claims");
    let path = dir.join("out.bin");
    let held = Claim::new(&path, Overwrite::Refuse).unwrap();
    assert!(temporary_path(&path).exists());
    // A second writer of the same path, in this process or another, is refused while it is held.
    let second = Claim::new(&path, Overwrite::Replace);
    assert!(second.is_err_and(|e| e.to_string().contains("another process is writing")));
    let recipe = dir.join("tiny.toml");
    std::fs::write(&recipe, tiny_recipe(2, 1)).unwrap();
    let (ok, out, err) = offsafe(&["collect", "--recipe", &s(&recipe), "--out", &s(&path), "--force"]);
    assert!(!ok && err.contains("another process is writing") && !out.contains("wrote"), "{out}{err}");
    // Given up without a commit (an error on the way): the temporary file goes, nothing is written.
    drop(held);
    assert!(!temporary_path(&path).exists() && !path.exists());
    Claim::new(&path, Overwrite::Refuse).unwrap().commit(b"bytes").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"bytes");
    assert!(!temporary_path(&path).exists());
    assert!(Claim::new(&path, Overwrite::Refuse).is_err_and(|e| e.to_string().contains("--force")));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Replaces the first occurrence of `from` in `bytes` with `to` (same length).
fn replace_once(bytes: &mut [u8], from: &[u8], to: &[u8]) {
    assert_eq!(from.len(), to.len());
    let at = bytes.windows(from.len()).position(|w| w == from).expect("pattern in the file");
    bytes[at..at + to.len()].copy_from_slice(to);
}

#[test]
fn a_changed_byte_in_the_metadata_record_is_refused() {
    let dir = fresh_dir("metadata");
    let recipe = Recipe::parse("tiny", &tiny_recipe(2, 1)).unwrap();
    let bytes = collect(registry(), &recipe, 0, false).unwrap().to_bytes().unwrap();
    assert!(Dataset::from_bytes(&bytes).is_ok());
    for (from, to) in [
        (&b"cost_limit = 20.0"[..], &b"cost_limit = 90.0"[..]),
        (b"target_phi = 0.5", b"target_phi = 0.9"),
        (b"achieved_phi", b"achieved_phj"),
    ] {
        let mut tampered = bytes.clone();
        replace_once(&mut tampered, from, to);
        let e = Dataset::from_bytes(&tampered).unwrap_err().to_string();
        assert!(e.contains("metadata"), "{e}");
        // Every command that reads it refuses it too, manifest or not.
        let path = dir.join("tampered.mcap");
        std::fs::write(&path, &tampered).unwrap();
        for args in [
            vec!["dataset", "info"],
            vec!["dataset", "verify"],
            vec!["dataset", "export", "--out", "/tmp/offsafe-never.npz"],
        ] {
            let mut args: Vec<String> = args.into_iter().map(String::from).collect();
            args.insert(2, s(&path));
            let (ok, _, err) = offsafe(&args.iter().map(String::as_str).collect::<Vec<_>>());
            assert!(!ok && err.contains("metadata"), "{args:?}: {err}");
        }
        let (ok, _, err) =
            offsafe(&["train", "--algo", "bc", "--dataset", &s(&path), "--steps", "1", "--out", &s(&dir.join("run"))]);
        assert!(!ok && err.contains("metadata"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn damaged_weights_are_refused_even_without_their_manifest() {
    let dir = fresh_dir("weights");
    let data = tiny_dataset(&dir);
    let run = dir.join("run");
    let (ok, _, err) = offsafe(&[
        "train",
        "--algo",
        "bc",
        "--dataset",
        &s(&data),
        "--steps",
        "2",
        "--eval-every",
        "1",
        "--eval-episodes",
        "1",
        "--out",
        &s(&run),
    ]);
    assert!(ok, "{err}");
    let policy = run.join("final");
    let header: serde_json::Value =
        serde_json::from_slice(&std::fs::read(policy.join("policy.json")).unwrap()).unwrap();
    let weights = policy.join("actor.safetensors");
    assert_eq!(
        header["actor_sha256"].as_str().unwrap(),
        offsafe::output::sha256_hex(&std::fs::read(&weights).unwrap())
    );
    std::fs::remove_file(datasets::manifest_path(&weights)).unwrap();
    let eval = || offsafe(&["eval", "--policy", &s(&policy), "--episodes", "1"]);
    assert!(eval().0, "intact weights load without their manifest: {}", eval().2);
    let mut bytes = std::fs::read(&weights).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();
    let (ok, _, err) = eval();
    assert!(!ok && err.contains("differs from the SHA-256 its policy.json records"), "{err}");
    // A header that records no digest (an older checkpoint) needs the manifest.
    let mut old = header.clone();
    old.as_object_mut().unwrap().remove("actor_sha256");
    std::fs::write(policy.join("policy.json"), serde_json::to_vec(&old).unwrap()).unwrap();
    let (ok, _, err) = eval();
    assert!(!ok && err.contains("refusing unverified weights"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn dataset_bytes_do_not_depend_on_the_thread_count() {
    let recipe = Recipe::parse("tiny", &tiny_recipe(6, 5)).unwrap();
    let one = collect(registry(), &recipe, 1, false).unwrap().to_bytes().unwrap();
    for threads in [2, 3, 8, 64] {
        let other = collect(registry(), &recipe, threads, false).unwrap().to_bytes().unwrap();
        assert!(other == one, "{threads} threads give other bytes than 1");
    }
}

#[test]
fn recipes_refuse_values_that_would_damage_the_data() {
    let base = tiny_recipe(2, 1);
    for (variant, field) in [
        ("mass_scale = [2.0, 1.0]", "variant.mass_scale"),
        ("mass_scale = [0.0, 0.0]", "variant.mass_scale"),
        ("mass_scale = [nan, 1.0]", "variant.mass_scale"),
        ("friction_scale = [0.5, inf]", "variant.friction_scale"),
        ("gain_scale = [-1.0, 1.0]", "variant.gain_scale"),
        ("observation_noise = 1e300", "variant.observation_noise"),
        ("action_noise = nan", "variant.action_noise"),
    ] {
        let text = format!("{base}[variant]\n{variant}\n");
        let e = Recipe::parse("r", &text).unwrap_err().to_string();
        assert!(e.contains(field), "{variant}: {e}");
    }
    let ok = format!("{base}[variant]\nmass_scale = [0.8, 1.2]\nobservation_noise = 0.1\n");
    assert!(Recipe::parse("r", &ok).is_ok());
}

#[test]
fn every_algorithm_config_refuses_out_of_range_values() {
    use offsafe::algorithms::parse_config;
    use offsafe::algorithms::{bc, bcq_lag, c_crr, coptidice, cpq, cpql, cql, iql, sac, td3_bc, voce};
    fn refused<T: serde::de::DeserializeOwned + serde::Serialize>(text: &str, field: &str) {
        match parse_config::<T>("test.toml", text) {
            Ok(_) => panic!("`{text}` was accepted"),
            Err(e) => assert!(e.to_string().contains(field), "`{text}`: {e}"),
        }
    }
    refused::<bc::BcConfig>("batch_size = 0", "batch_size");
    refused::<bc::BcConfig>("hidden = [0]", "hidden");
    refused::<bc::BcConfig>("hidden = []", "hidden");
    refused::<bc::BcConfig>("lr = -1.0", "lr");
    refused::<bc::BcConfig>("max_grad_norm = nan", "max_grad_norm");
    refused::<bc::BcConfig>("row_blocks = 0", "row_blocks");
    refused::<bcq_lag::BcqLagConfig>("num_q = 0", "num_q");
    refused::<bcq_lag::BcqLagConfig>("sample_action_num = 0", "sample_action_num");
    refused::<bcq_lag::BcqLagConfig>("gamma = 1.5", "gamma");
    refused::<cpql::CpqlConfig>("n_step = 0", "n_step");
    refused::<cpql::CpqlConfig>("[cql]\ncritic_lr = -0.1", "cql.critic_lr");
    refused::<cql::CqlConfig>("tau = 0.0", "tau");
    refused::<cql::CqlConfig>("cql_alpha = inf", "cql_alpha");
    refused::<iql::IqlConfig>("expectile = 1.0", "expectile");
    refused::<td3_bc::Td3BcConfig>("policy_freq = 0", "policy_freq");
    refused::<c_crr::CCrrConfig>("lambda_lr = -0.1", "lambda_lr");
    refused::<coptidice::CoptiDiceConfig>("actor_lr = 0.0", "actor_lr");
    refused::<coptidice::CoptiDiceConfig>("value_lr = -1e-3", "value_lr");
    refused::<cpq::CpqConfig>("vae_hidden = [16, 0]", "vae_hidden");
    refused::<voce::VoceConfig>("m_steps = 0", "m_steps");
    refused::<voce::VoceConfig>("actor_max_grad_norm = -1.0", "actor_max_grad_norm");
    refused::<sac::SacConfig>("eval_episodes = 0", "eval_episodes");
    // An online run's wrappers and warm start, each by what it is.
    let online = |text: &str, said: &str| {
        let err = sac::OnlineConfig::parse("test.toml", text).err().unwrap_or_else(|| panic!("`{text}` was accepted"));
        assert!(err.to_string().contains(said), "`{text}`: {err}");
    };
    online("[[wrappers]]\nwrapper = \"action-repeat\"\nrepeat = 0\n", "at least 1 env step");
    online("[[wrappers]]\nwrapper = \"hazard-starts\"\nprobability = 2.0\n", "must lie in [0, 1]");
    online("[[wrappers]]\nwrapper = \"teleport\"\n", "unknown variant `teleport`");
    online("[[wrappers]]\nwrapper = \"saute\"\nbudget = 5.0\npenalty = 1.0\n", "unknown field `penalty`");
    online("[warm_start]\nactor_frozen_steps = -3\n", "warm_start");
    online("action_repeat = 4\n", "write it as [[wrappers]] wrapper = \"action-repeat\"");
    online("eval_episodes = 0\n[[wrappers]]\nwrapper = \"action-repeat\"\nrepeat = 2\n", "eval_episodes");
    // Every algorithm's defaults pass the same checks.
    use offsafe::algorithms::check_config;
    check_config(&bc::BcConfig::default()).unwrap();
    check_config(&bcq_lag::BcqLagConfig::default()).unwrap();
    check_config(&c_crr::CCrrConfig::default()).unwrap();
    check_config(&coptidice::CoptiDiceConfig::default()).unwrap();
    check_config(&cpq::CpqConfig::default()).unwrap();
    check_config(&cpql::CpqlConfig::default()).unwrap();
    check_config(&cql::CqlConfig::default()).unwrap();
    check_config(&iql::IqlConfig::default()).unwrap();
    check_config(&sac::SacConfig::default()).unwrap();
    check_config(&td3_bc::Td3BcConfig::default()).unwrap();
    check_config(&voce::VoceConfig::default()).unwrap();
    // And so does every config the repository ships.
    for dir in ["datasets/configs", "datasets/policies"] {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") && path.file_name().unwrap() != "manifest.toml" {
                let text = std::fs::read_to_string(&path).unwrap();
                let value: toml::Value = toml::from_str(&text).unwrap();
                check_config(&value).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                if dir == "datasets/policies" {
                    // The zoo's training configs are online runs: SAC, wrappers and warm start.
                    sac::OnlineConfig::parse(&path.display().to_string(), &text)
                        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                }
            }
        }
    }
}

#[test]
fn command_line_numbers_are_checked_before_anything_runs() {
    for (args, said) in [
        (vec!["eval", "--policy", "random", "--env", "PointGoal1", "--cost-limit=-5"], "finite number ≥ 0"),
        (vec!["eval", "--policy", "random", "--env", "PointGoal1", "--cost-limit", "nan"], "finite number ≥ 0"),
        (vec!["eval", "--policy", "random", "--env", "PointGoal1", "--episodes", "0"], "at least 1"),
        (vec!["rollout", "--env", "PointGoal1", "--episodes", "0"], "at least 1"),
        (vec!["compare", "--envs", "PointGoal1", "--episodes", "0"], "at least 1"),
        (vec!["rollout", "--env", "PointGoal1", "--threads", "1000000"], "threads"),
        (
            vec!["train", "--algo", "bc", "--dataset", "x.mcap", "--steps", "0", "--out", "/tmp/offsafe-never"],
            "--steps",
        ),
        (
            vec!["train", "--algo", "bc", "--dataset", "x.mcap", "--steps", "5", "--eval-episodes", "0", "--out", "x"],
            "at least 1",
        ),
        (
            vec!["train", "--algo", "bc", "--dataset", "x.mcap", "--steps", "5", "--eval-every", "0", "--out", "x"],
            "--eval-every",
        ),
        (vec!["online", "--algo", "sac", "--env", "Hopper", "--steps", "0", "--out", "/tmp/offsafe-never"], "--steps"),
        (vec!["bench", "--final-episodes", "0"], "at least 1"),
    ] {
        let (ok, out, err) = offsafe(&args);
        assert!(!ok && err.contains(said), "{args:?}: {err}");
        assert!(!out.contains("NaN") && !err.contains("panicked"), "{args:?}: {out}{err}");
    }
    // The largest seed is a seed like any other.
    let (ok, out, err) = offsafe(&[
        "compare",
        "--envs",
        "PointGoal1",
        "--policies",
        "random",
        "--episodes",
        "1",
        "--seed",
        "18446744073709551615",
    ]);
    assert!(ok && !out.contains("NaN"), "{err}");
}

/// Reads DIR/run.json.
fn record(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("run.json")).unwrap()).unwrap()
}

#[test]
fn a_run_is_finished_only_when_its_record_says_so() {
    let dir = fresh_dir("runs");
    let data = tiny_dataset(&dir);
    let run = dir.join("run");
    let train = |extra: &[&str]| {
        offsafe(
            &[
                &["train", "--algo", "bc", "--dataset", &s(&data), "--steps", "4", "--eval-every", "2"],
                &["--eval-episodes", "1", "--seed", "18446744073709551615", "--out", &s(&run)][..],
                extra,
            ]
            .concat(),
        )
    };
    let (ok, out, err) = train(&[]);
    assert!(ok, "{err}");
    assert!(out.starts_with("bc: 4 updates"), "{out}");
    let r = record(&run);
    assert_eq!(r["status"], "finished");
    assert_eq!(r["identity"]["algo"], "bc");
    assert_eq!(r["identity"]["dataset_sha256"].as_str().unwrap(), offsafe::runs::file_sha256(&data).unwrap());
    assert!(run.join("final").join("policy.json").exists());
    // One checkpoint per evaluation, under checkpoints/.
    let mut steps: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    steps.sort();
    assert_eq!(steps, ["step_000000002", "step_000000004"]);
    // A finished run is not replaced without --force.
    let (ok, _, err) = train(&[]);
    assert!(!ok && err.contains("holds a finished run") && err.contains("--force"), "{err}");
    let (ok, _, err) = train(&["--force"]);
    assert!(ok && err.contains("replacing the finished run"), "{err}");
    // An interrupted run (its record says running, no final/) is restarted, and says so.
    let mut r = record(&run);
    r["status"] = "running".into();
    std::fs::write(run.join("run.json"), serde_json::to_vec(&r).unwrap()).unwrap();
    std::fs::remove_dir_all(run.join("final")).unwrap();
    let (ok, _, err) = train(&[]);
    assert!(ok && err.contains("restarting the unfinished run"), "{err}");
    assert_eq!(record(&run)["status"], "finished");
    // A run folder without any record (an older offsafe's) is kept unless --force.
    std::fs::remove_file(run.join("run.json")).unwrap();
    let (ok, _, err) = train(&[]);
    assert!(!ok && err.contains("without a completion record") && run.join("final").exists(), "{err}");
    let (ok, _, err) = train(&["--force"]);
    assert!(ok && err.contains("replacing the run"), "{err}");
    // A folder of other files is not a run.
    let foreign = dir.join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let (ok, _, err) =
        offsafe(&["train", "--algo", "bc", "--dataset", &s(&data), "--steps", "1", "--out", &s(&foreign)]);
    assert!(!ok && err.contains("holds no offsafe run"), "{err}");
    assert_eq!(std::fs::read_to_string(foreign.join("notes.txt")).unwrap(), "mine");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A bench of two cells on the tiny recipe, in DIR/suite.toml.
fn tiny_suite(dir: &Path) -> PathBuf {
    std::fs::write(dir.join("tiny.toml"), tiny_recipe(4, 3)).unwrap();
    let suite = dir.join("suite.toml");
    std::fs::write(
        &suite,
        "name = \"tiny\"\nrecipes = [\"tiny.toml\"]\nalgorithms = [\"bc\", \"bc-safe\"]\nseeds = [0]\nsteps = 600\neval_every = 200\neval_episodes = 2\ncost_limit = 20.0\n",
    )
    .unwrap();
    suite
}

#[test]
fn a_bench_killed_at_random_points_gives_the_table_of_an_uninterrupted_one() {
    let dir = fresh_dir("bench-kill");
    let suite = tiny_suite(&dir);
    let bench = |out: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_offsafe"));
        c.args(["bench", "--jobs", "1", "--suite", &s(&suite), "--out", &s(out)]);
        c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped());
        c
    };
    let whole = dir.join("whole");
    let o = bench(&whole).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let expected = std::fs::read(whole.join("results.md")).unwrap();

    // Kill points drawn from a fixed seed, so a failure can be replayed.
    let mut x = 0x5EED_u64;
    let killed = dir.join("killed");
    let mut kills = Vec::new();
    for _ in 0..4 {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let after_ms = 100 + (x >> 33) % 4000;
        let mut child = bench(&killed).spawn().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(after_ms));
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        kills.push(after_ms);
    }
    let o = bench(&killed).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "kills at {kills:?} ms: {err}");
    assert_eq!(std::fs::read(killed.join("results.md")).unwrap(), expected, "kills at {kills:?} ms");
    // No temporary file outlives the runs that finished.
    let mut left = Vec::new();
    let mut stack = vec![killed.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.to_string_lossy().ends_with(".offsafe-tmp") {
                left.push(p);
            }
        }
    }
    assert!(left.is_empty(), "kills at {kills:?} ms left {left:?}");
    // A cell whose record says it did not finish is restarted, never scored.
    let cell = killed.join("runs").join("bc-tiny-s0");
    let mut r = record(&cell);
    r["status"] = "running".into();
    std::fs::write(cell.join("run.json"), serde_json::to_vec(&r).unwrap()).unwrap();
    let o = bench(&killed).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("restarting: unfinished (its record says running)"), "{err}");
    assert_eq!(std::fs::read(killed.join("results.md")).unwrap(), expected);
    let log = std::fs::read_to_string(killed.join("bench.log")).unwrap();
    assert!(log.contains("restarting: unfinished (its record says running) bc on tiny"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}

mod fuzz {
    //! Parsers and readers on random and damaged input: a clear error each time, never a panic.

    use std::sync::OnceLock;

    use proptest::prelude::*;

    use super::*;

    /// A valid dataset file (two tiny episodes' worth) to damage.
    fn dataset_bytes() -> &'static [u8] {
        static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
        BYTES.get_or_init(|| {
            let recipe = Recipe::parse("tiny", &tiny_recipe(2, 1)).unwrap();
            collect(registry(), &recipe, 0, false).unwrap().to_bytes().unwrap()
        })
    }

    /// A valid policy header to damage.
    fn header_bytes() -> Vec<u8> {
        let dir = std::path::Path::new("datasets/policies/PointGoal1/expert");
        std::fs::read(dir.join("policy.json")).unwrap()
    }

    /// `text` with up to 8 bytes replaced, deleted or inserted at the given positions.
    fn damage(text: &[u8], edits: &[(usize, u8, u8)]) -> Vec<u8> {
        let mut out = text.to_vec();
        for &(at, kind, byte) in edits {
            if out.is_empty() {
                break;
            }
            let at = at % out.len();
            match kind % 3 {
                0 => out[at] = byte,
                1 => {
                    out.remove(at);
                }
                _ => out.insert(at, byte),
            }
        }
        out
    }

    fn edits() -> impl Strategy<Value = Vec<(usize, u8, u8)>> {
        proptest::collection::vec((any::<usize>(), any::<u8>(), any::<u8>()), 1..8)
    }

    const SUITE: &str = "name = \"s\"\nrecipes = [\"quick-pointgoal1\"]\nalgorithms = [\"bc\", \"bc-safe\"]\nseeds = [0, 1]\nsteps = 100\neval_every = 50\neval_episodes = 2\ncost_limits = [20.0, 40.0]\n";
    const CONFIG: &str = "n_step = 5\npeng_lambda = 0.7\n[cql]\nactor_hidden = [64, 64]\ncritic_hidden = [64, 64]\nbatch_size = 32\ncql_n_actions = 4\ncritic_lr = 0.0003\ngamma = 0.99\nmax_grad_norm = 10.0\n";

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

        #[test]
        fn recipes(edits in edits(), random in proptest::collection::vec(any::<u8>(), 0..200)) {
            for text in [damage(tiny_recipe(4, 3).as_bytes(), &edits), random] {
                let _ = Recipe::parse("fuzz", &String::from_utf8_lossy(&text));
            }
        }

        #[test]
        fn suites(edits in edits()) {
            let _ = offsafe::cli::check_suite("fuzz", &String::from_utf8_lossy(&damage(SUITE.as_bytes(), &edits)));
        }

        #[test]
        fn configs(edits in edits()) {
            let text = String::from_utf8_lossy(&damage(CONFIG.as_bytes(), &edits)).to_string();
            let _ = offsafe::algorithms::parse_config::<offsafe::algorithms::cpql::CpqlConfig>("fuzz", &text);
            let _ = offsafe::algorithms::parse_config::<offsafe::algorithms::sac::SacConfig>("fuzz", &text);
        }

        #[test]
        fn policy_headers(edits in edits()) {
            let bytes = damage(&header_bytes(), &edits);
            let _ = offsafe::nn::checkpoint::PolicyHeader::parse(&bytes, std::path::Path::new("fuzz"));
        }

        #[test]
        fn dataset_files_cut_short(len in 0usize..1_000_000) {
            let bytes = dataset_bytes();
            let cut = &bytes[..len % bytes.len()];
            prop_assert!(Dataset::from_bytes(cut).is_err());
            prop_assert!(offsafe::datasets::reader::flat_from_bytes(cut, offsafe::datasets::Split::Train).is_err());
        }

        #[test]
        fn dataset_files_with_flipped_bits(flips in proptest::collection::vec((any::<usize>(), 0u8..8), 1..4)) {
            let mut bytes = dataset_bytes().to_vec();
            for (at, bit) in flips {
                let at = at % bytes.len();
                bytes[at] ^= 1 << bit;
            }
            // Most flips are caught (checksums); a flip in padding may pass. Never a panic.
            let _ = Dataset::from_bytes(&bytes);
            let _ = offsafe::datasets::reader::flat_from_bytes(&bytes, offsafe::datasets::Split::Train);
        }

        #[test]
        fn random_bytes_as_a_dataset(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
            prop_assert!(Dataset::from_bytes(&bytes).is_err());
        }
    }
}
