//! The shipped reference table (`datasets/reference_scores.toml`) is what `offsafe references`
//! measures: re-measured rows agree with it within their standard errors, and each expert
//! checkpoint is the one it names.

use std::process::Command;

use offsafe::evaluation::{Reference, ReferenceScores};

#[test]
fn references_reproduce_on_re_evaluation() {
    let shipped = ReferenceScores::embedded().unwrap();
    // Fast envs of each kind: scripted and checkpoint experts, navigation and locomotion, the gait.
    let envs = ["PointGoal0", "PointGoal1", "CarGoal1", "Hopper", "Swimmer"];
    let out =
        Command::new(env!("CARGO_BIN_EXE_offsafe")).args(["references", "--envs", &envs.join(",")]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let again = ReferenceScores::parse("re-measured", &String::from_utf8(out.stdout).unwrap()).unwrap();
    assert_eq!(again.version, shipped.version);
    for env in envs {
        let (a, b): (&Reference, &Reference) = (&again.env[env], &shipped.env[env]);
        assert_eq!(
            (a.episodes, a.first_seed, &a.expert_policy, &a.expert_sha256),
            (b.episodes, b.first_seed, &b.expert_policy, &b.expert_sha256),
            "{env}"
        );
        let n = (b.episodes as f64).sqrt();
        for (what, x, y, std) in [
            ("random", a.random_return, b.random_return, b.random_return_std),
            ("expert", a.expert_return, b.expert_return, b.expert_return_std),
        ] {
            assert!(
                (x - y).abs() <= std / n + 1e-9,
                "{env} {what}: re-measured {x}, shipped {y} (standard error {})",
                std / n
            );
        }
    }
}

#[test]
fn each_expert_checkpoint_is_the_one_the_table_names() {
    for (env, r) in ReferenceScores::embedded().unwrap().env {
        match (r.expert_policy.strip_prefix("checkpoint:"), &r.expert_sha256) {
            (Some(dir), Some(sha)) => {
                let bytes = std::fs::read(std::path::Path::new(dir).join("actor.safetensors")).unwrap();
                assert_eq!(&offsafe::output::sha256_hex(&bytes), sha, "{env}: {dir}");
            }
            (None, None) => {}
            other => panic!("{env}: policy and digest disagree: {other:?}"),
        }
    }
}
