//! Off-policy evaluation: FQE recovers a hand-computed value on a tiny MDP, importance sampling
//! matches hand-computed weights, a sampling behaviour's log-densities are recorded and weigh
//! that behaviour at one, and the DOPE and safety metrics match hand-computed ones.

use std::process::Command;

use offsafe::datasets::collect::collect;
use offsafe::datasets::recipe::Recipe;
use offsafe::datasets::{Dataset, Flat, Split};
use offsafe::evaluation::ope::{
    FqeConfig, WeightedEpisode, fqe, importance_sampling, ranking_metrics, regret_at, safety_metrics, spearman,
};
use offsafe::policies::checkpoint::CheckpointPolicy;
use rand::{Rng, SeedableRng};

/// Two states that alternate whatever the action (s' = 1 − s), actions ±1 drawn uniformly by the
/// behaviour policy, reward (1 + s)·a and cost s; every episode starts in s = 0 and ends on a time
/// limit (bootstrapped). Under π(s) = +1 with γ = ½:
///   V(0) = 1 + γ·V(1),  V(1) = 2 + γ·V(0)   ⇒  V(0) = (1 + 2γ)/(1 − γ²) = 8/3
///   C(0) = 0 + γ·C(1),  C(1) = 1 + γ·C(0)   ⇒  C(0) = γ/(1 − γ²)       = 2/3
/// while the behaviour policy's own value is 0: FQE must evaluate π, not the data.
fn alternating_mdp() -> Flat {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (episodes, len) = (50, 20);
    let mut f = Flat {
        observation_dim: 1,
        action_dim: 1,
        observations: vec![],
        next_observations: vec![],
        actions: vec![],
        rewards: vec![],
        costs: vec![],
        terminals: vec![],
        timeouts: vec![],
        episode_starts: vec![],
    };
    for e in 0..episodes {
        f.episode_starts.push(e * len);
        let mut s = 0.0f32;
        for t in 0..len {
            let a = if rng.random::<bool>() { 1.0 } else { -1.0 };
            f.observations.push(s);
            f.next_observations.push(1.0 - s);
            f.actions.push(a);
            f.rewards.push((1.0 + s) * a);
            f.costs.push(s);
            f.terminals.push(0);
            f.timeouts.push((t == len - 1) as u8);
            s = 1.0 - s;
        }
    }
    f
}

#[test]
fn fqe_recovers_the_hand_computed_value_of_the_evaluated_policy() {
    let flat = alternating_mdp();
    let cfg = FqeConfig {
        hidden: vec![64, 64],
        lr: 1e-3,
        gamma: 0.5,
        tau: 0.05,
        batch_size: 128,
        updates: 3000,
        normalize_observations: true,
    };
    let mut always_plus_one = |_rows: &[f32], n: usize| Ok(vec![1.0; n]);
    let est = fqe(&flat, &mut always_plus_one, &cfg, 0).unwrap();
    assert!((est.discounted_return - 8.0 / 3.0).abs() < 0.1, "V(0) = {} against 8/3", est.discounted_return);
    assert!((est.discounted_cost - 2.0 / 3.0).abs() < 0.05, "C(0) = {} against 2/3", est.discounted_cost);

    // The same data under π(s) = −1: V(0) = −8/3, the cost unchanged.
    let mut always_minus_one = |_rows: &[f32], n: usize| Ok(vec![-1.0; n]);
    let est = fqe(&flat, &mut always_minus_one, &cfg, 0).unwrap();
    assert!((est.discounted_return + 8.0 / 3.0).abs() < 0.1, "V(0) = {} against −8/3", est.discounted_return);
}

#[test]
fn fqe_refuses_bad_settings_and_bad_policies() {
    let flat = alternating_mdp();
    let bad = FqeConfig { gamma: 1.0, ..FqeConfig::default() };
    let mut plus = |_rows: &[f32], n: usize| Ok(vec![1.0; n]);
    assert!(fqe(&flat, &mut plus, &bad, 0).unwrap_err().to_string().contains("gamma"));
    let mut nan = |_rows: &[f32], n: usize| Ok(vec![f32::NAN; n]);
    let cfg = FqeConfig { updates: 1, ..FqeConfig::default() };
    assert!(fqe(&flat, &mut nan, &cfg, 0).unwrap_err().to_string().contains("non-finite"));
    let mut short = |_rows: &[f32], _n: usize| Ok(vec![1.0]);
    assert!(fqe(&flat, &mut short, &cfg, 0).is_err());
}

#[test]
fn ranking_metrics_match_hand_computed_ones() {
    let truth = [10.0, 30.0, 20.0, 40.0];
    // Ranks of the truth: 1, 3, 2, 4 against 1, 2, 3, 4: Σd² = 2, ρ = 1 − 6·2/(4·15) = 0.8.
    assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &truth) - 0.8).abs() < 1e-12);
    assert!((spearman(&truth, &truth) - 1.0).abs() < 1e-12);
    // Ties take the average rank: [1, 1, 2] has ranks 1.5, 1.5, 3.
    assert!((spearman(&[1.0, 1.0, 2.0], &[1.0, 2.0, 3.0]) - 0.866_025_403_784_438_6).abs() < 1e-12);
    // The estimate's favourite is the truly worst policy: regret@1 = (40 − 10)/(40 − 10).
    let reversed = [4.0, 3.0, 2.0, 1.0];
    assert_eq!(regret_at(1, &reversed, &truth), 1.0);
    // Its top two are 10 and 30: (40 − 30)/30.
    assert!((regret_at(2, &reversed, &truth) - 1.0 / 3.0).abs() < 1e-12);
    assert_eq!(regret_at(5, &reversed, &truth), 0.0);
    let m = ranking_metrics(&[1.0, 2.0, 3.0, 4.0], &truth).unwrap();
    // |1 − 10| + |2 − 30| + |3 − 20| + |4 − 40| = 90, over 4 policies and a range of 30.
    assert!((m.normalized_absolute_error - 0.75).abs() < 1e-12);
    assert_eq!((m.policies, m.regret_at_1), (4, 0.0));
    assert!(ranking_metrics(&[1.0], &[1.0]).is_err());
}

#[test]
fn safety_metrics_match_hand_computed_ones() {
    // κ = 20 over L = 100 steps at γ = 0.99: 20·(1 − 0.99¹⁰⁰)/(0.01·100) = 12.679…
    let m = safety_metrics(&[1.0, 5.0, 20.0], &[10.0, 30.0, 50.0], 20.0, 0.99, 100);
    assert!((m.threshold - 20.0 * (1.0 - 0.99f64.powi(100))).abs() < 1e-9);
    // Predicted safe: the first two; truly safe: the first only.
    assert_eq!((m.predicted_safe, m.truly_safe, m.false_safe), (2, 1, 1));
    assert!((m.accuracy - 2.0 / 3.0).abs() < 1e-12);
    assert_eq!(m.false_safe_rate, 0.5);
}

#[test]
fn importance_sampling_matches_hand_computed_weights() {
    // γ = ½. Episode A: rewards 1, 1, costs 0, 0, ratios 2, 1; B: rewards 0, 2, costs 1, 0,
    // ratios ½, 2. Episode weights 2 and 1; discounted returns 1.5 and 1, costs 0 and 1:
    //   WIS return (2·1.5 + 1·1)/3 = 4/3, WIS cost (0 + 1)/3 = 1/3, effective (2 + 1)²/(4 + 1) = 1.8.
    // Per decision: step 0 weights 2, ½: (2·1 + 0)/2.5 = 0.8 and cost (0 + ½)/2.5 = 0.2; step 1
    // weights 2, 1: (2·1 + 1·2)/3 = 4/3, discounted 2/3, cost 0: PDWIS 0.8 + 2/3, cost 0.2.
    let ln = f64::ln;
    let a = WeightedEpisode { rewards: &[1.0, 1.0], costs: &[0.0, 0.0], log_ratios: vec![ln(2.0), 0.0] };
    let b = WeightedEpisode { rewards: &[0.0, 2.0], costs: &[1.0, 0.0], log_ratios: vec![ln(0.5), ln(2.0)] };
    let e = importance_sampling(&[a, b], 0.5).unwrap();
    let near = |x: f64, y: f64| (x - y).abs() < 1e-12;
    assert!(near(e.wis_return, 4.0 / 3.0) && near(e.wis_cost, 1.0 / 3.0), "{e:?}");
    assert!(near(e.pdwis_return, 0.8 + 2.0 / 3.0) && near(e.pdwis_cost, 0.2), "{e:?}");
    assert!(near(e.effective_episodes, 1.8), "{e:?}");

    // An episode that ended keeps its weight in later normalizers and adds nothing: A ends after
    // one step (reward 1, ratio 1); B has rewards 1, 1 with ratios 1, 3. Step 1: weights 1 and 3,
    // (0 + 3·1)/4 = 0.75, discounted 0.375: PDWIS 1 + 0.375.
    let a = WeightedEpisode { rewards: &[1.0], costs: &[0.0], log_ratios: vec![0.0] };
    let b = WeightedEpisode { rewards: &[1.0, 1.0], costs: &[0.0, 0.0], log_ratios: vec![0.0, ln(3.0)] };
    assert!(near(importance_sampling(&[a, b], 0.5).unwrap().pdwis_return, 1.375));

    // Huge log-weights do not overflow (only their differences matter); impossible actions refuse.
    let a = WeightedEpisode { rewards: &[1.0], costs: &[0.0], log_ratios: vec![5000.0] };
    let b = WeightedEpisode { rewards: &[3.0], costs: &[0.0], log_ratios: vec![5000.0] };
    assert!(near(importance_sampling(&[a, b], 0.5).unwrap().wis_return, 2.0));
    let bad = WeightedEpisode { rewards: &[1.0], costs: &[0.0], log_ratios: vec![f64::NAN] };
    assert!(importance_sampling(&[bad], 0.5).is_err());
    assert!(importance_sampling(&[], 0.5).is_err());
}

fn zoo_recipe(sample: &str, n: usize) -> Recipe {
    let text = format!(
        "name = \"ope-hopper\"\nenv = \"Hopper\"\ntrajectories = {n}\nvalidation_trajectories = 1\nseed = 11\n\n[behavior]\npolicies = [{{ policy = \"checkpoint:datasets/policies/Hopper/medium?sample={sample}\" }}]\n"
    );
    Recipe::parse("ope recipe", &text).unwrap()
}

#[test]
fn a_sampling_behaviour_records_its_log_densities_and_weighs_itself_at_one() {
    let registry = offsafe::registry();
    let bytes = collect(registry, &zoo_recipe("1", 4), 0, false).unwrap().to_bytes().unwrap();
    let d = Dataset::from_bytes(&bytes).unwrap();
    let behaviour = CheckpointPolicy::load(std::path::Path::new("datasets/policies/Hopper/medium")).unwrap();
    let od = d.observation_dim;
    let mut weighted = Vec::new();
    for e in &d.episodes {
        let t = e.len();
        assert_eq!(e.behaviour_log_probs.len(), t, "one log-density per action");
        // The recorded log μ(a|s) is the actor's density at the recorded action.
        let again = behaviour.log_probs_on_observations(&e.observations[..t * od], &e.actions, t).unwrap();
        for (x, y) in again.iter().zip(&e.behaviour_log_probs) {
            assert!((x - y).abs() < 1e-3 * (1.0 + y.abs()), "{x} vs {y}");
        }
        if e.split == Split::Train {
            let log_ratios = again.iter().zip(&e.behaviour_log_probs).map(|(&p, &b)| p as f64 - b as f64).collect();
            weighted.push(WeightedEpisode { rewards: &e.rewards, costs: &e.costs, log_ratios });
        }
    }
    // Weighing the behaviour itself: every weight ≈ 1, so WIS is the data's mean discounted return.
    let est = importance_sampling(&weighted, 0.99).unwrap();
    let mc = weighted.iter().map(|e| e.rewards.iter().rev().fold(0.0, |acc, &r| r as f64 + 0.99 * acc)).sum::<f64>()
        / weighted.len() as f64;
    assert!((est.effective_episodes - 4.0).abs() < 0.05, "{est:?}");
    assert!((est.wis_return - mc).abs() < 0.02 * mc.abs(), "{est:?} vs {mc}");

    // A behaviour that mixes its mean with samples has no density: nothing is recorded, and the
    // file has no log-density channel (so such files are as before, byte for byte).
    let mixed = collect(registry, &zoo_recipe("0.2", 2), 0, false).unwrap();
    assert!(mixed.episodes.iter().all(|e| e.behaviour_log_probs.is_empty()));
    let text = String::from_utf8_lossy(&mixed.to_bytes().unwrap()).into_owned();
    assert!(!text.contains("/behaviour_log_prob") && String::from_utf8_lossy(&bytes).contains("/behaviour_log_prob"));
}

#[test]
fn ope_weighs_policies_by_importance_where_the_dataset_records_behaviour_densities() {
    let dir = std::env::temp_dir().join(format!("offsafe-ope-is-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("hopper-sampled.mcap");
    let bytes = collect(offsafe::registry(), &zoo_recipe("1", 6), 0, false).unwrap().to_bytes().unwrap();
    std::fs::write(&file, bytes).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_offsafe"))
        .args(["ope", "--policies", "datasets/policies/Hopper/medium", "datasets/policies/Hopper/low"])
        .args(["--updates", "20", "--episodes", "3", "--threads", "1", "--dataset"])
        .arg(&file)
        .arg("--out")
        .arg(dir.join("ope"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("| WIS return | 2 |"), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("ope/ope.json")).unwrap()).unwrap();
    assert_eq!(report["weighted_episodes"], 6);
    let rows = report["policies"].as_array().unwrap();
    // The behaviour weighs its own episodes equally; the low level's stochastic form does not.
    let effective = |i: usize| rows[i]["importance_sampling"]["estimate"]["effective_episodes"].as_f64().unwrap();
    assert!((effective(0) - 6.0).abs() < 0.1 && effective(1) < 5.9, "{} {}", effective(0), effective(1));
    // Its ground truth is the stochastic form's, on the same fresh seeds as the mean action's.
    let truth = &rows[0]["importance_sampling"]["truth"];
    assert_eq!((truth["episodes"].as_u64(), truth["first_seed"].as_u64()), (Some(3), Some(6_000_000)));
    assert_ne!(truth["mean_return"], rows[0]["truth"]["mean_return"]);
    std::fs::remove_dir_all(&dir).unwrap();
}
