//! Off-policy evaluation: FQE recovers a hand-computed value on a tiny MDP, and the DOPE and
//! safety metrics match hand-computed ones.

use offsafe::datasets::Flat;
use offsafe::evaluation::ope::{FqeConfig, fqe, ranking_metrics, regret_at, safety_metrics, spearman};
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
