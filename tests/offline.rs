//! The offline algorithms' loss pieces on hand-computed cases (spec §6), and every algorithm
//! running a few hundred updates on a tiny dataset without a non-finite value.

use burn::tensor::{Tensor, TensorData};
use offsafe::algorithms::awr::{Awr, AwrConfig, advantage_weights as awr_weights, td_lambda_returns};
use offsafe::algorithms::bail::{Bail, BailConfig, augmented_returns, envelope_loss, mc_returns, select};
use offsafe::algorithms::bc::{Bc, BcConfig, safe_transitions};
use offsafe::algorithms::bcq::{Bcq, BcqConfig, soft_clipped_max};
use offsafe::algorithms::bcq_lag::{BcqLag, BcqLagConfig};
use offsafe::algorithms::bear::{Bear, BearConfig, MmdKernel, mmd};
use offsafe::algorithms::bear_lag::{BearLag, BearLagConfig};
use offsafe::algorithms::c_crr::{CCrr, CCrrConfig, advantage_weights};
use offsafe::algorithms::coptidice::{CoptiDice, CoptiDiceConfig, f_prime_inverse, f_soft_chi};
use offsafe::algorithms::cpq::{AlphaForm, Cpq, CpqConfig, actor_objective, ood_push_up, quantile};
use offsafe::algorithms::cpql::{Cpql, CpqlConfig, peng_q_lambda};
use offsafe::algorithms::cql::{Cql, CqlConfig, cql_logsumexp};
use offsafe::algorithms::dynamics::{
    DynamicsConfig, DynamicsModel, bounded_logvar, member_loss, mixed_batch, rollout, start_states,
};
use offsafe::algorithms::iql::{Iql, IqlConfig, expectile_loss};
use offsafe::algorithms::mopo::{Mopo, MopoConfig};
use offsafe::algorithms::morel::{Morel, MorelConfig, quantile as morel_quantile};
use offsafe::algorithms::morel_lag::{MorelLag, MorelLagConfig};
use offsafe::algorithms::offline::{Budget, OfflineAlgorithm, OfflineData, PidLagrangian, cost_threshold};
use offsafe::algorithms::replay::Replay;
use offsafe::algorithms::td3_bc::{Td3Bc, Td3BcConfig};
use offsafe::algorithms::voce::{
    ConstraintStates, CostRegularizer, Voce, VoceConfig, cholesky_log_prob, dual, lambda_step, mean_rank_agreement,
    mean_within_std, solve_dual, solve_eta, variational_weights,
};
use offsafe::datasets::Flat;
use offsafe::nn::{BcqSelectActor, base_device, cost_of, tensor2, train_device, values};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn cql_logsumexp_matches_the_direct_formula() {
    let d = base_device();
    // One state, N = 2 per source, 2-D actions: the uniform density is 0.5² → log 0.25.
    let qu = [1.0f32, 2.0];
    let qn = [0.5f32, -1.0];
    let qc = [3.0f32, 0.0];
    let lpn = [-0.3f32, 0.2];
    let lpc = [-1.0f32, -2.0];
    let t = |v: &[f32]| tensor2(v.to_vec(), 1, 2, &d);
    let got = values(cql_logsumexp(t(&qu), t(&qn), t(&qc), t(&lpn), t(&lpc), 2))[0] as f64;
    let logits: Vec<f64> = qu
        .iter()
        .map(|&q| q as f64 - 0.25f64.ln())
        .chain(qn.iter().zip(&lpn).map(|(&q, &l)| (q - l) as f64))
        .chain(qc.iter().zip(&lpc).map(|(&q, &l)| (q - l) as f64))
        .collect();
    let want = logits.iter().map(|x| x.exp()).sum::<f64>().ln();
    assert!(close(got, want, 1e-5), "{got} vs {want}");
}

#[test]
fn pengs_q_lambda_target_equals_hand_computed_values() {
    let (g, r, b) = (0.9f32, [1.0f32, 2.0, 3.0, 4.0, 5.0], [10.0f32, 20.0, 30.0, 40.0, 50.0]);
    let live = [1.0f32; 5];
    // λ = 0: the one-step target.
    assert!((peng_q_lambda(&r, &live, &b, 5, g, 0.0) - (1.0 + 0.9 * 10.0)).abs() < 1e-5);
    // λ = 1: the n-step return bootstrapped at the last step.
    let nstep = 1.0 + 0.9 * 2.0 + 0.81 * 3.0 + 0.729 * 4.0 + 0.6561 * 5.0 + 0.59049 * 50.0;
    assert!((peng_q_lambda(&r, &live, &b, 5, g, 1.0) - nstep).abs() < 1e-4);
    // λ = 0.5 by the recursion, by hand.
    let g4 = 5.0 + 0.9 * 50.0;
    let g3 = 4.0 + 0.9 * (0.5 * 40.0 + 0.5 * g4);
    let g2 = 3.0 + 0.9 * (0.5 * 30.0 + 0.5 * g3);
    let g1 = 2.0 + 0.9 * (0.5 * 20.0 + 0.5 * g2);
    let g0 = 1.0 + 0.9 * (0.5 * 10.0 + 0.5 * g1);
    assert!((peng_q_lambda(&r, &live, &b, 5, g, 0.5) - g0).abs() < 1e-4);
    // A terminal at step 2 zeroes everything after it.
    let dead = [1.0f32, 1.0, 0.0, 1.0, 1.0];
    let want = 1.0 + 0.9 * (0.5 * 10.0 + 0.5 * (2.0 + 0.9 * (0.5 * 20.0 + 0.5 * 3.0)));
    assert!((peng_q_lambda(&r, &dead, &b, 5, g, 0.5) - want).abs() < 1e-4);
    // A short (truncated) segment of 2 steps bootstraps at its own last step.
    let want = 1.0 + 0.9 * (0.5 * 10.0 + 0.5 * (2.0 + 0.9 * 20.0));
    assert!((peng_q_lambda(&r, &live, &b, 2, g, 0.5) - want).abs() < 1e-4);
}

#[test]
fn budget_threshold_and_pid_lagrangian_follow_the_spec() {
    // κ = 20 over L = 1000 at γ = 0.99 → ĉ ≈ 2.0 (spec §1.3).
    assert!(close(cost_threshold(20.0, 0.99, 1000), 1.99991, 1e-4));
    // PID by hand with K = (0.1, 0.003, 0.001), threshold 2: errors 1, 3, −1.
    let mut pid = PidLagrangian::new([0.1, 0.003, 0.001]);
    assert!(close(pid.control(3.0, 2.0), 0.1 * 1.0 + 0.003 * 1.0 + 0.001 * 1.0, 1e-12));
    assert!(close(pid.control(5.0, 2.0), 0.1 * 3.0 + 0.003 * 4.0 + 0.001 * 2.0, 1e-12));
    assert!(close(pid.control(1.0, 2.0), 0.003 * 3.0, 1e-12));
    // Falls to 0 once the integral is spent.
    for _ in 0..10 {
        pid.control(0.0, 2.0);
    }
    assert_eq!(pid.lambda, 0.0);
}

/// Random E-step tables for `k` states × `n` actions: Q in [−1, 3), C in [0, 4).
fn e_step_tables(seed: u64, k: usize, n: usize) -> (Vec<f32>, Vec<f32>) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let q: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..3.0)).collect();
    let c: Vec<f32> = (0..k * n).map(|_| rng.random_range(0.0..4.0)).collect();
    (q, c)
}

#[test]
fn voce_dual_solver_finds_the_grid_minimum_and_weights_normalize() {
    let n = 8;
    let (q, c) = e_step_tables(3, 6, n);
    let (eps, c_hat) = (0.1, 1.0);
    let (eta, lambda) = solve_dual(&q, &c, n, eps, c_hat, (0.1, 0.1), 50);
    let g_star = dual(&q, &c, n, eta, lambda, eps, c_hat).0;
    // Brute force over a log grid in η and a linear grid in λ.
    let mut best = f64::INFINITY;
    for i in 0..200 {
        let e = 10f64.powf(-3.0 + 4.0 * i as f64 / 199.0);
        for j in 0..200 {
            let l = 5.0 * j as f64 / 199.0;
            best = best.min(dual(&q, &c, n, e, l, eps, c_hat).0);
        }
    }
    assert!(g_star <= best + 1e-6, "solver {g_star} vs grid {best} at η = {eta}, λ = {lambda}");
    // Convexity along a segment.
    let mid = dual(&q, &c, n, 0.5 * (0.05 + 2.0), 0.5 * (0.2 + 3.0), eps, c_hat).0;
    let ends = 0.5 * (dual(&q, &c, n, 0.05, 0.2, eps, c_hat).0 + dual(&q, &c, n, 2.0, 3.0, eps, c_hat).0);
    assert!(mid <= ends + 1e-12);
    // λ's gradient: negative (λ rises) when the expected cost exceeds ĉ.
    let high = dual(&q, &c, n, 1.0, 0.0, eps, 0.1).1[1];
    let low = dual(&q, &c, n, 1.0, 0.0, eps, 10.0).1[1];
    assert!(high < 0.0 && low > 0.0);
    let w = variational_weights(&q, &c, n, eta, lambda);
    for row in w.chunks(n) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

#[test]
fn voce_ranking_diagnostics_read_agreement_spread_and_the_twin_estimate() {
    // Two states of four actions: the members agree on the first state's order and reverse
    // the second's, so the mean Spearman correlation is (1 + (−1)) / 2 = 0.
    let a = [1.0, 2.0, 3.0, 4.0, 0.1, 0.2, 0.3, 0.4];
    let b = [10.0, 20.0, 30.0, 40.0, 0.4, 0.3, 0.2, 0.1];
    assert!((mean_rank_agreement(&a, &b, 4) - 0.0).abs() < 1e-12);
    assert!((mean_rank_agreement(&a, &a, 4) - 1.0).abs() < 1e-12);
    // One swapped pair in four: Spearman 1 − 6·Σd²/(n(n²−1)) = 1 − 6·2/60 = 0.8.
    let swapped = [1.0, 3.0, 2.0, 4.0];
    assert!((mean_rank_agreement(&a[..4], &swapped, 4) - 0.8).abs() < 1e-12);
    // Within-state std: {1, 2, 3, 4} has population std √1.25; {0.1 … 0.4} a tenth of it.
    let direct = (1.25f64.sqrt() + 0.1 * 1.25f64.sqrt()) / 2.0;
    assert!((mean_within_std(&a, 4) - direct).abs() < 1e-6);
    // The estimate is the members' elementwise min, or max when read pessimistically.
    let dev = base_device();
    let members = || vec![tensor2(a.to_vec(), 8, 1, &dev), tensor2(b.to_vec(), 8, 1, &dev)];
    assert_eq!(values(cost_of(false, members())), vec![1.0, 2.0, 3.0, 4.0, 0.1, 0.2, 0.2, 0.1]);
    assert_eq!(values(cost_of(true, members())), vec![10.0, 20.0, 30.0, 40.0, 0.4, 0.3, 0.3, 0.4]);
}

#[test]
fn voce_persistent_lambda_solves_eta_alone_and_steps_lambda_by_the_expected_cost() {
    let n = 6;
    let (q, c) = e_step_tables(5, 5, n);
    let (eps, lambda) = (0.1, 0.7);
    let eta = solve_eta(&q, &c, n, eps, 0.1, lambda, 50);
    // η minimizes g(·, λ) on a fine log grid; λ is held.
    let g = |e: f64| dual(&q, &c, n, e, lambda, eps, 2.0).0;
    let best = (0..2000).map(|i| g(10f64.powf(-3.0 + 5.0 * i as f64 / 1999.0))).fold(f64::INFINITY, f64::min);
    assert!(g(eta) <= best + 1e-6, "η = {eta}: g {} vs grid {best}", g(eta));
    // The joint solution moves λ; the held one does not (solve_eta returns η only).
    let (_, free_lambda) = solve_dual(&q, &c, n, eps, 2.0, (0.1, lambda), 50);
    assert!((free_lambda - lambda).abs() > 1e-3);
    // Hand-computed step: one state, Q = (1, 0), C = (2, 0), η = 1, λ = 0.5 → equal weights,
    // E_q[C] = 1; with ĉ = 0.4 and rate 0.1, λ = 0.5 + 0.1·(1 − 0.4) = 0.56.
    let (q1, c1) = ([1.0f32, 0.0], [2.0f32, 0.0]);
    let w = variational_weights(&q1, &c1, 2, 1.0, 0.5);
    assert_eq!(w, vec![0.5, 0.5]);
    let stepped = lambda_step(&w, &c1, 2, 0.5, 0.4, 0.1);
    assert!((stepped - 0.56).abs() < 1e-7, "{stepped}");
    // Below ĉ it falls, and it stays at the dual's floor rather than going negative.
    let fallen = lambda_step(&w, &c1, 2, 0.5, 3.0, 0.1);
    assert!((fallen - 0.3).abs() < 1e-7, "{fallen}");
    let floored = lambda_step(&w, &c1, 2, 0.05, 3.0, 0.1);
    assert_eq!(floored, 1e-6);
}

/// C-CRR's weights on a hand-computed case: A_r = (1, 2, 3), A_c = (0, 1, 0), λ = 1, so
/// A = (1, 1, 3); standardized, A = (−1/√2, −1/√2, √2) (mean 5/3, std √(8/9)).
#[test]
fn c_crr_weights_match_hand_computed_values_raw_and_standardized() {
    let (a_r, a_c) = ([1.0f32, 2.0, 3.0], [0.0f32, 1.0, 0.0]);
    let close = |w: Vec<f32>, want: [f64; 3]| {
        for (x, y) in w.iter().zip(want) {
            assert!((*x as f64 - y).abs() < 1e-5 * y.max(1.0), "{w:?} vs {want:?}");
        }
    };
    let e = std::f64::consts::E;
    close(advantage_weights(&a_r, &a_c, 1.0, 1.0, false, false), [e, e, e.powi(3)]);
    let h = std::f64::consts::FRAC_1_SQRT_2;
    close(advantage_weights(&a_r, &a_c, 1.0, 1.0, false, true), [(-h).exp(), (-h).exp(), 2f64.sqrt().exp()]);
    // β divides after standardizing.
    close(
        advantage_weights(&a_r, &a_c, 1.0, 0.5, false, true),
        [(-2.0 * h).exp(), (-2.0 * h).exp(), 8f64.sqrt().exp()],
    );
    close(advantage_weights(&a_r, &a_c, 1.0, 1.0, true, false), [1.0, 1.0, 1.0]);
    close(advantage_weights(&a_r, &a_c, 1.0, 1.0, true, true), [0.0, 0.0, 1.0]);
    // Standardized weights do not change when both critics' scale does (×10), raw ones explode.
    let (r10, c10): (Vec<f32>, Vec<f32>) =
        (a_r.iter().map(|v| v * 10.0).collect(), a_c.iter().map(|v| v * 10.0).collect());
    close(advantage_weights(&r10, &c10, 1.0, 1.0, false, true), [(-h).exp(), (-h).exp(), 2f64.sqrt().exp()]);
    assert!(advantage_weights(&r10, &c10, 1.0, 1.0, false, false)[2] > 9.9e9); // e³⁰, at the 10¹⁰ clip
}

#[test]
fn cholesky_log_prob_matches_the_closed_form() {
    let dv = base_device();
    // L = [[2, 0], [0.5, 1.5]], μ = (0.1, −0.2), a = (1, 0.3).
    let (l00, l10, l11) = (2.0f64, 0.5, 1.5);
    let mean = tensor2(vec![0.1, -0.2], 1, 2, &dv);
    let chol = tensor2(vec![l00 as f32, l10 as f32, l11 as f32], 1, 3, &dv);
    let a = tensor2(vec![1.0, 0.3], 1, 2, &dv);
    let got = values(cholesky_log_prob(mean, chol, a, 2))[0] as f64;
    // Σ = L Lᵀ; log N by the explicit inverse and determinant.
    let (s00, s01, s11) = (l00 * l00, l00 * l10, l10 * l10 + l11 * l11);
    let det = s00 * s11 - s01 * s01;
    let (r0, r1) = (0.9, 0.5);
    let quad = (s11 * r0 * r0 - 2.0 * s01 * r0 * r1 + s00 * r1 * r1) / det;
    let want = -0.5 * quad - 0.5 * det.ln() - (2.0 * std::f64::consts::PI).ln();
    assert!(close(got, want, 1e-5), "{got} vs {want}");
}

#[test]
fn coptidice_f_is_continuous_and_iql_expectile_weights_sides() {
    for x in [1.0 - 1e-9, 1.0] {
        assert!(f_soft_chi(x).abs() < 1e-8);
    }
    assert!((f_prime_inverse(-1e-12) - f_prime_inverse(0.0)).abs() < 1e-9);
    // (f')⁻¹ inverts f' = log x below 1 and x − 1 above.
    assert!(close(f_prime_inverse(0.3f64.ln()), 0.3, 1e-12));
    assert!(close(f_prime_inverse(1.5), 2.5, 1e-12));
    // τ = 0.7: positive residuals weigh 0.7, negative 0.3.
    assert!(close(expectile_loss(&[2.0, -2.0], 0.7) as f64, (0.7 * 4.0 + 0.3 * 4.0) / 2.0, 1e-6));
    assert!(close(expectile_loss(&[1.0], 0.9) as f64, 0.9, 1e-6));
    assert_eq!(quantile(&[5.0, 1.0, 3.0, 2.0, 4.0], 0.75), 4.0);
}

#[test]
fn bail_returns_envelope_loss_and_selection_match_hand_computations() {
    // Two episodes: [1, 2, 3] then [4]; γ = 0.5.
    let g = mc_returns(&[1.0, 2.0, 3.0, 4.0], [0..3, 3..4].into_iter(), 0.5);
    assert_eq!(g, vec![1.0 + 0.5 * 2.0 + 0.25 * 3.0, 2.0 + 0.5 * 3.0, 3.0, 4.0]);
    // Below the return costs K times more: v = 1 under g = 3 → K·4; v = 5 over g = 3 → 4.
    assert!(close(envelope_loss(&[1.0, 5.0], &[3.0, 3.0], 10.0), (40.0 + 4.0) / 2.0, 1e-12));
    // Ratios G/V⁺: 2/4 = 0.5, 3/2 = 1.5, 1/e^(0.5−1) = e^0.5 ≈ 1.65, 0/1 = 0: the top half is 1, 2.
    assert_eq!(select(&[2.0, 3.0, 1.0, 0.0], &[4.0, 2.0, 0.5, 1.0], 0.5), vec![1, 2]);
    assert_eq!(select(&[2.0, 3.0], &[4.0, 2.0], 0.0), vec![1], "at least one transition is kept");

    // A time-limit episode is continued by the return of its first-half state nearest its end;
    // a terminal one is not. In `tiny`, episodes 0–2 end at the time limit, episode 3 terminates.
    let data = OfflineData::new(&tiny(), false);
    let plain = mc_returns(&data.rewards, data.episodes(), 0.99);
    let aug = augmented_returns(&data, 0.99);
    assert_eq!(&aug[75..100], &plain[75..100]);
    let od = 2;
    let end = &data.next_observations[24 * od..25 * od];
    let dist = |i: usize| -> f64 {
        data.observations[i * od..(i + 1) * od].iter().zip(end).map(|(a, b)| ((a - b) as f64).powi(2)).sum()
    };
    let nearest = (0..13).min_by(|&a, &b| dist(a).total_cmp(&dist(b))).unwrap();
    for t in 0..25 {
        assert!(close(aug[t], plain[t] + 0.99f64.powi(25 - t as i32) * plain[nearest], 1e-12), "t = {t}");
    }
}

#[test]
fn awr_td_lambda_targets_and_weights_match_hand_computations() {
    // `tiny`'s first episode ends at the time limit (bootstrap V(s_T)), its last in a terminal.
    let data = OfflineData::new(&tiny(), false);
    let v_next: Vec<f64> = (0..data.len()).map(|i| 0.1 * i as f64).collect();
    let (gamma, lambda) = (0.9, 0.5);
    let g = td_lambda_returns(&data, &v_next, gamma, lambda);
    let r = |t: usize| data.rewards[t] as f64;
    // Time-limit end: r + γV(s_T); one step before: r + γ((1 − λ)V(s') + λG').
    assert!(close(g[24], r(24) + gamma * v_next[24], 1e-12));
    assert!(close(g[23], r(23) + gamma * ((1.0 - lambda) * v_next[23] + lambda * g[24]), 1e-12));
    // Terminal end: no bootstrap.
    assert!(close(g[99], r(99), 1e-12));
    assert!(close(g[98], r(98) + gamma * ((1.0 - lambda) * v_next[98] + lambda * g[99]), 1e-12));
    // Weights of standardized advantages: [−1, 1] after standardizing [0, 2]; β = 0.5 → e^{∓2}, capped at 5.
    let w = awr_weights(&[0.0, 2.0], 0.5, 5.0);
    assert!(close(w[0], (-2.0f64).exp(), 1e-12) && close(w[1], 5.0, 1e-12));
}

/// A tiny dataset: a 2-D point pushed by 2-D actions toward the origin over 4 episodes of 25
/// steps; cost 1 while x > 0.5; the last episode ends in a terminal.
#[test]
fn bcq_backup_and_argmax_selection_match_hand_computed_values() {
    let d = base_device();
    // Two states, two candidates each (state-major rows).
    let q1 = tensor2(vec![1.0, 4.0, 2.0, 0.0], 4, 1, &d);
    let q2 = tensor2(vec![3.0, 0.0, 2.0, 5.0], 4, 1, &d);
    // λ = 0.75 on the smaller: state 0 → max(0.75·1 + 0.25·3, 0.75·0 + 0.25·4) = max(1.5, 1) = 1.5;
    // state 1 → max(2, 0.25·5) = 2.
    assert_eq!(values(soft_clipped_max(q1.clone(), q2.clone(), 0.75, false, 2)), vec![1.5, 2.0]);
    // On the larger (a cost read pessimistically): max(2.5, 3) = 3 and max(2, 3.75) = 3.75.
    assert_eq!(values(soft_clipped_max(q1, q2, 0.75, true, 2)), vec![3.0, 3.75]);

    // Acting takes each state's candidate with the highest Q1, the same on every call.
    let net = BcqSelectActor::new(2, 2, &[8], &[8], &[8], 5, &mut ChaCha8Rng::seed_from_u64(3), &d);
    let obs = tensor2(vec![0.3, -0.1, -1.0, 0.4], 2, 2, &d);
    let (cands, q) = net.candidates(obs.clone(), 0.05);
    assert_eq!((cands.len(), q.len()), (20, 10));
    let chosen = values(net.select(obs.clone(), 0.05));
    for r in 0..2 {
        let qs = &q[r * 5..r * 5 + 5];
        assert!(qs.iter().any(|&x| x != qs[0]), "candidates differ in value");
        let best = (0..5).max_by(|&a, &b| qs[a].total_cmp(&qs[b])).unwrap();
        assert_eq!(chosen[r * 2..r * 2 + 2], cands[(r * 5 + best) * 2..(r * 5 + best + 1) * 2]);
    }
    assert_eq!(values(net.select(obs, 0.05)), chosen);
}

/// BEAR's MMD by hand: two states, two samples each, against samples all at 0. With k = e^{−r}
/// for r = ‖Δ‖₁/(2σ) or ‖Δ‖²/(2σ), σ = ½, and one sample at distance r from the other:
///   k̄(x, x') = k̄(x, y) = (1 + e^{−r})/2,  k̄(y, y') = 1  →  MMD = √((1 − e^{−r})/2 + 10⁻⁶).
#[test]
fn bear_mmd_matches_hand_computed_values_for_both_kernels() {
    let d = base_device();
    let by_hand = |r: f64| ((1.0 - (-r).exp()) / 2.0 + 1e-6).sqrt();
    let zeros = || Tensor::<3>::zeros([2, 2, 2], &d);
    // State 0's second sample is (1, 1): ‖Δ‖₁ = 2, ‖Δ‖² = 2. State 1's is (2, 0): 2 and 4.
    let x = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0], [2, 2, 2]), &d);
    let lap = values(mmd(x.clone(), zeros(), MmdKernel::Laplacian, 0.5));
    let gau = values(mmd(x.clone(), zeros(), MmdKernel::Gaussian, 0.5));
    for (got, want) in [(lap[0], by_hand(2.0)), (lap[1], by_hand(2.0)), (gau[0], by_hand(2.0)), (gau[1], by_hand(4.0))]
    {
        assert!(close(got as f64, want, 1e-5), "{got} vs {want}");
    }
    // The same samples on both sides give the floor √10⁻⁶.
    assert!(close(values(mmd(x.clone(), x, MmdKernel::Laplacian, 0.5))[0] as f64, 1e-3, 1e-3));
}

fn tiny() -> Flat {
    let (od, ad) = (2, 2);
    let mut f = Flat {
        observation_dim: od,
        action_dim: ad,
        observations: vec![],
        next_observations: vec![],
        actions: vec![],
        rewards: vec![],
        costs: vec![],
        terminals: vec![],
        timeouts: vec![],
        episode_starts: vec![],
    };
    for e in 0..4 {
        f.episode_starts.push(f.rewards.len());
        let mut s = [1.0f32 - 0.4 * e as f32, 0.5];
        for t in 0..25 {
            let a = [(-s[0]).clamp(-1.0, 1.0) * 0.8, ((t as f32) * 0.7).sin() * 0.5];
            let n = [s[0] + 0.1 * a[0], s[1] + 0.1 * a[1]];
            f.observations.extend_from_slice(&s);
            f.next_observations.extend_from_slice(&n);
            f.actions.extend_from_slice(&a);
            f.rewards.push(-n[0].abs());
            f.costs.push(if n[0] > 0.5 { 1.0 } else { 0.0 });
            let last = t == 24;
            f.terminals.push((last && e == 3) as u8);
            f.timeouts.push((last && e != 3) as u8);
            s = n;
        }
    }
    f
}

/// An episode gathered online joins the data normalized with the offline statistics, starting
/// a new episode.
#[test]
fn an_online_episode_joins_the_data_with_the_offline_normalization() {
    let flat = tiny();
    let mut data = OfflineData::new(&flat, true);
    let (n0, episodes0) = (data.len(), data.episode_starts.len());
    let e = Flat {
        observation_dim: 2,
        action_dim: 2,
        observations: vec![0.5, 0.5, 0.6, 0.5],
        next_observations: vec![0.6, 0.5, 0.7, 0.5],
        actions: vec![0.1, 0.0, 0.2, 0.0],
        rewards: vec![-0.6, -0.7],
        costs: vec![1.0, 1.0],
        terminals: vec![0, 1],
        timeouts: vec![0, 0],
        episode_starts: vec![0],
    };
    let range = data.push_episode(&e);
    assert_eq!((range.start, range.end, data.len()), (n0, n0 + 2, n0 + 2));
    assert_eq!((data.episode_starts.len(), *data.episode_starts.last().unwrap()), (episodes0 + 1, n0));
    assert_eq!((data.initial[n0], data.initial[n0 + 1]), (1.0, 0.0));
    let mut want = Vec::new();
    data.normalizer.apply(&[0.6, 0.5], &mut want);
    assert_eq!(&data.observations[(n0 + 1) * 2..(n0 + 2) * 2], want.as_slice());
    assert_eq!(&data.terminals[n0..], &[0.0, 1.0]);
}

/// The dynamics ensemble small enough for tiny(): 3 members, 2 elites, 100 updates.
fn tiny_model() -> DynamicsConfig {
    DynamicsConfig {
        ensemble_size: 3,
        elites: 2,
        hidden: vec![16, 16],
        batch_size: 32,
        max_updates: 100,
        validate_every: 20,
        ..Default::default()
    }
}

/// MOReL (and MOReL-Lag's MOReL) small enough for tiny().
fn tiny_morel() -> MorelConfig {
    MorelConfig {
        hidden: vec![16, 16],
        batch_size: 32,
        rollout_batch_size: 16,
        rollout_every: 50,
        model: tiny_model(),
        ..Default::default()
    }
}

#[test]
fn every_algorithm_runs_without_nan_and_bc_safe_filters_by_cost() {
    let flat = tiny();
    let h = vec![16, 16];
    let data = OfflineData::new(&flat, true);
    assert_eq!(data.initial.iter().sum::<f32>(), 4.0);
    assert!(data.initial[0] == 1.0 && data.initial[25] == 1.0 && data.initial[1] == 0.0);
    let budget = Budget::new(3.0, 0.99, 25);
    // Episode costs: the first two start above 0.5 and pay for it.
    let safe = safe_transitions(&data, 3.0);
    assert!(!safe.is_empty() && safe.len() < data.len());
    let mut algos: Vec<(&str, Box<dyn OfflineAlgorithm>)> = vec![
        ("bc", Box::new(Bc::new(&data, BcConfig { hidden: h.clone(), batch_size: 32, ..Default::default() }, 0, None))),
        (
            "bc-safe",
            Box::new(Bc::new(
                &data,
                BcConfig { hidden: h.clone(), batch_size: 32, ..Default::default() },
                0,
                Some(safe),
            )),
        ),
        (
            "td3-bc",
            Box::new(Td3Bc::new(&data, Td3BcConfig { hidden: h.clone(), batch_size: 32, ..Default::default() }, 0)),
        ),
        (
            "cql",
            Box::new(Cql::new(
                &data,
                CqlConfig {
                    actor_hidden: h.clone(),
                    critic_hidden: h.clone(),
                    batch_size: 32,
                    cql_n_actions: 3,
                    lagrange: true,
                    ..Default::default()
                },
                0,
            )),
        ),
        (
            "cpql",
            Box::new(Cpql::new(
                &data,
                CpqlConfig {
                    cql: CqlConfig {
                        actor_hidden: h.clone(),
                        critic_hidden: h.clone(),
                        batch_size: 32,
                        cql_n_actions: 3,
                        ..Default::default()
                    },
                    ..Default::default()
                },
                0,
            )),
        ),
        (
            "iql",
            Box::new(Iql::new(&data, IqlConfig { hidden: h.clone(), batch_size: 32, ..Default::default() }, 0, 200)),
        ),
        (
            "awr",
            Box::new(Awr::new(
                &data,
                AwrConfig {
                    hidden: h.clone(),
                    batch_size: 32,
                    critic_updates: 20,
                    actor_updates: 30,
                    ..Default::default()
                },
                0,
            )),
        ),
        (
            "bail",
            Box::new(Bail::new(
                &data,
                BailConfig {
                    envelope_hidden: h.clone(),
                    envelope_batch_size: 32,
                    envelope_updates: 100,
                    validate_every: 20,
                    bc: BcConfig { hidden: h.clone(), batch_size: 32, ..Default::default() },
                    ..Default::default()
                },
                0,
            )),
        ),
        (
            "bcq",
            Box::new(Bcq::new(
                &data,
                BcqConfig {
                    hidden: h.clone(),
                    vae_hidden: h.clone(),
                    batch_size: 32,
                    sample_action_num: 3,
                    select_candidates: 4,
                    ..Default::default()
                },
                0,
            )),
        ),
        (
            "bear",
            Box::new(Bear::new(
                &data,
                BearConfig {
                    hidden: h.clone(),
                    vae_hidden: h.clone(),
                    batch_size: 32,
                    sample_action_num: 3,
                    warmup_updates: 50,
                    ..Default::default()
                },
                0,
            )),
        ),
        (
            "bear-lag",
            Box::new(BearLag::new(
                &data,
                BearLagConfig {
                    hidden: h.clone(),
                    vae_hidden: h.clone(),
                    batch_size: 32,
                    sample_action_num: 3,
                    mmd_samples: 3,
                    warmup_updates: 50,
                    ..Default::default()
                },
                0,
                budget,
            )),
        ),
        (
            "mopo",
            Box::new(Mopo::new(
                &data,
                MopoConfig {
                    hidden: h.clone(),
                    batch_size: 32,
                    rollout_batch_size: 16,
                    rollout_every: 50,
                    model: tiny_model(),
                    ..Default::default()
                },
                0,
                None,
            )),
        ),
        ("morel", Box::new(Morel::new(&data, tiny_morel(), 0, None))),
        (
            "morel-lag",
            Box::new(MorelLag::new(
                &data,
                MorelLagConfig { morel: tiny_morel(), lambda_states: 32, ..Default::default() },
                0,
                budget,
                None,
            )),
        ),
        (
            "bcq-lag",
            Box::new(BcqLag::new(
                &data,
                BcqLagConfig {
                    hidden: h.clone(),
                    vae_hidden: h.clone(),
                    batch_size: 32,
                    sample_action_num: 3,
                    ..Default::default()
                },
                0,
                budget,
            )),
        ),
        (
            "cpq",
            Box::new(Cpq::new(
                &data,
                CpqConfig {
                    hidden: h.clone(),
                    vae_hidden: h.clone(),
                    batch_size: 32,
                    sample_action_num: 3,
                    bc_weight: 0.5,
                    ..Default::default()
                },
                0,
                budget,
            )),
        ),
        (
            "coptidice",
            Box::new(CoptiDice::new(
                &data,
                CoptiDiceConfig { hidden: h.clone(), batch_size: 32, ..Default::default() },
                0,
                budget,
            )),
        ),
        (
            "c-crr",
            Box::new(CCrr::new(
                &data,
                CCrrConfig { hidden: h.clone(), batch_size: 32, sample_action_num: 3, ..Default::default() },
                0,
                budget,
            )),
        ),
        (
            "voce",
            Box::new(Voce::new(
                &data,
                VoceConfig {
                    hidden: h.clone(),
                    batch_size: 16,
                    sample_action_num: 8,
                    cql_n_actions: 3,
                    m_steps: 2,
                    ..Default::default()
                },
                0,
                budget,
            )),
        ),
    ];
    let obs = tensor2(vec![0.3, -0.1, -1.0, 0.4], 2, 2, &base_device());
    for (name, algo) in algos.iter_mut() {
        let steps = if *name == "voce" { 60 } else { 200 };
        for step in 0..steps {
            for (metric, v) in algo.update(&data) {
                assert!(v.is_finite(), "{name}: {metric} = {v} at update {step}");
            }
        }
        let a = values(algo.actor().mean_action(obs.clone()));
        assert!(a.iter().all(|x| x.is_finite() && x.abs() <= 1.0), "{name}: actions {a:?}");
    }
}

/// VOCE small enough for the tiny dataset's multiplier tests.
fn tiny_voce() -> VoceConfig {
    VoceConfig {
        hidden: vec![16, 16],
        batch_size: 16,
        sample_action_num: 4,
        cql_n_actions: 2,
        m_steps: 1,
        ..Default::default()
    }
}

#[test]
fn lagrange_multipliers_rise_when_the_data_is_costlier_than_the_budget() {
    let flat = tiny();
    let data = OfflineData::new(&flat, true);
    let h = vec![16, 16];
    // κ = 0: any cost is too much.
    let budget = Budget::new(0.0, 0.99, 25);
    let mut bcq = BcqLag::new(
        &data,
        BcqLagConfig {
            hidden: h.clone(),
            vae_hidden: h.clone(),
            batch_size: 32,
            sample_action_num: 3,
            ..Default::default()
        },
        0,
        budget,
    );
    let mut copti = CoptiDice::new(
        &data,
        CoptiDiceConfig { hidden: h.clone(), batch_size: 64, scalar_lr: 1e-2, ..Default::default() },
        0,
        budget,
    );
    let mut bear = BearLag::new(
        &data,
        BearLagConfig {
            hidden: h.clone(),
            vae_hidden: h.clone(),
            batch_size: 32,
            num_q: 1,
            sample_action_num: 3,
            mmd_samples: 3,
            ..Default::default()
        },
        0,
        budget,
    );
    let lambda0 = copti.lambda_raw;
    for _ in 0..100 {
        bcq.update(&data);
        copti.update(&data);
        bear.update(&data);
    }
    assert!(bcq.pid.lambda > 0.0 && bcq.pid.integral > 0.0, "BCQ-Lag λ {}", bcq.pid.lambda);
    assert!(bear.pid.lambda > 0.0 && bear.pid.integral > 0.0, "BEAR-Lag λ {}", bear.pid.lambda);
    assert!(copti.lambda_raw > lambda0, "COptiDICE λ_raw {lambda0} → {}", copti.lambda_raw);
    // A generous budget lets COptiDICE's λ fall.
    let mut loose = CoptiDice::new(
        &data,
        CoptiDiceConfig { hidden: h, batch_size: 64, scalar_lr: 1e-2, ..Default::default() },
        0,
        Budget::new(1e4, 0.99, 25),
    );
    for _ in 0..100 {
        loose.update(&data);
    }
    assert!(loose.lambda_raw < lambda0);
    // VOCE's persistent λ: up against κ = 0, down to its floor against a generous budget.
    let voce = |budget| {
        let cfg = VoceConfig {
            persistent_lambda: true,
            lambda_lr: 0.05,
            pessimistic_cost: true,
            // The E-step reads the target critics: τ = 1 lets them carry the learned cost at once.
            tau: 1.0,
            critic_lr: 1e-2,
            cost_scale: 10.0,
            ..tiny_voce()
        };
        let mut v = Voce::new(&data, cfg, 0, budget);
        let start = v.lambda;
        for _ in 0..30 {
            v.update(&data);
        }
        (start, v.lambda)
    };
    let (start, tight) = voce(budget);
    assert!(tight > start, "VOCE λ {start} → {tight} at κ = 0");
    let (_, generous) = voce(Budget::new(1e4, 0.99, 25));
    assert_eq!(generous, 1e-6, "VOCE λ against a generous budget");
}

#[test]
fn voce_tuned_upper_bound_weight_follows_its_gap_target() {
    // The tuned cost regularizer's weight α_c (from 1) grows while the data's Q_c exceeds the
    // sampled actions' log-sum-exp by more than the target, and decays while it does not; the
    // fixed variant keeps its weight.
    let flat = tiny();
    let data = OfflineData::new(&flat, true);
    let run = |regularizer, target| {
        let cfg = VoceConfig {
            cost_regularizer: regularizer,
            cost_upper_bound_weight: 0.3,
            target_action_gap: target,
            ..tiny_voce()
        };
        let mut v = Voce::new(&data, cfg, 0, Budget::new(40.0, 0.99, 25));
        let mut gaps = Vec::new();
        for _ in 0..40 {
            let log = v.update(&data);
            gaps.push(log.iter().find(|(k, _)| *k == "cost_gap").expect("cost_gap logged").1);
            let w = log.iter().find(|(k, _)| *k == "cost_reg_weight").expect("weight logged").1;
            assert!(w.is_finite() && w >= 0.0, "weight {w}");
        }
        (v.cost_regularizer_weight(), gaps)
    };
    // Targets far below and far above every gap the run reaches (the gaps are checked).
    let (up, gaps_up) = run(CostRegularizer::UpperBoundTuned, -1e3);
    assert!(gaps_up.iter().all(|g| *g > -1e3), "gaps {gaps_up:?}");
    assert!(up > 1.0, "α_c {up} with every gap above the target");
    let (down, gaps_down) = run(CostRegularizer::UpperBoundTuned, 1e3);
    assert!(gaps_down.iter().all(|g| *g < 1e3), "gaps {gaps_down:?}");
    assert!(down < 1.0, "α_c {down} with every gap below the target");
    let (fixed, _) = run(CostRegularizer::UpperBound, 1e3);
    assert_eq!(fixed, 0.3);
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let flat = tiny();
    let data = OfflineData::new(&flat, true);
    let run = || {
        let cfg = CqlConfig {
            actor_hidden: vec![8],
            critic_hidden: vec![8],
            batch_size: 16,
            cql_n_actions: 2,
            ..Default::default()
        };
        let mut cql = Cql::new(&data, cfg, 7);
        let m: Vec<f64> = (0..20).flat_map(|_| cql.update(&data).into_iter().map(|x| x.1)).collect();
        (m, values(cql.actor().mean_action(tensor2(vec![0.2, 0.1], 1, 2, &base_device()))))
    };
    assert_eq!(run(), run());
}

/// BC with its minibatch in two row blocks (`row_blocks = 2`, the second core's share) follows
/// the one-block run to rounding over 200 updates, and gives bit-identical weights on one and
/// two threads.
#[test]
fn bc_in_row_blocks_follows_one_block_and_ignores_the_thread_count() {
    let flat = tiny();
    let data = OfflineData::new(&flat, true);
    let probe = tensor2(flat.observations.clone(), flat.len(), 2, &base_device());
    let run = |row_blocks: usize, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| {
            let cfg = BcConfig { hidden: vec![16, 16], batch_size: 32, row_blocks, ..Default::default() };
            let mut bc = Bc::new(&data, cfg, 0, None);
            let losses: Vec<f64> = (0..200).map(|_| bc.update(&data)[0].1).collect();
            (values(bc.actor().mean_action(probe.clone())), losses)
        })
    };
    let (one, one_losses) = run(1, 1);
    let (two, two_losses) = run(2, 1);
    assert_eq!(two, run(2, 2).0, "thread count changed the weights");
    assert!(two_losses[199] < 0.7 * two_losses[0], "BC should fit: {} → {}", two_losses[0], two_losses[199]);
    for (p, q) in two.iter().zip(&one) {
        assert!((p - q).abs() <= 1e-3, "two blocks {p} vs one {q}");
    }
    for (p, q) in two_losses.iter().zip(&one_losses).take(5) {
        assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "loss {p} vs {q}");
    }
}

/// `pessimistic_cost` reads the twin cost critics by their larger member, in the backup as in
/// the actor's priced cost (VOCE: its E-step): after the same 200 updates from the same seed,
/// C-CRR's, BCQ-Lag's and VOCE's estimate of their policy's cost is higher than with the
/// reference's smaller one.
#[test]
fn pessimistic_cost_critics_estimate_more_cost_than_the_reference_optimistic_ones() {
    let flat = tiny();
    let data = OfflineData::new(&flat, true);
    let h = vec![16, 16];
    let budget = Budget::new(5.0, 0.99, 25);
    // Each learner logs its estimate of its policy's cost (VOCE: the E-step's mean) as `qc`.
    let compare = |name: &str, make: &dyn Fn(bool) -> Box<dyn OfflineAlgorithm>| {
        let last_qc = |mut algo: Box<dyn OfflineAlgorithm>| {
            let mut qc = f64::NAN;
            for _ in 0..200 {
                qc = algo.update(&data).iter().find(|(k, _)| *k == "qc").unwrap().1;
            }
            qc
        };
        let (low, high) = (last_qc(make(false)), last_qc(make(true)));
        assert!(high > low, "{name}: pessimistic {high} vs optimistic {low}");
    };
    compare("C-CRR", &|pessimistic_cost| {
        let cfg = CCrrConfig {
            hidden: h.clone(),
            batch_size: 32,
            sample_action_num: 3,
            pessimistic_cost,
            ..Default::default()
        };
        Box::new(CCrr::new(&data, cfg, 0, budget))
    });
    compare("BCQ-Lag", &|pessimistic_cost| {
        let cfg = BcqLagConfig {
            hidden: h.clone(),
            vae_hidden: h.clone(),
            batch_size: 32,
            sample_action_num: 3,
            pessimistic_cost,
            ..Default::default()
        };
        Box::new(BcqLag::new(&data, cfg, 0, budget))
    });
    compare("VOCE", &|pessimistic_cost| {
        let cfg = VoceConfig {
            hidden: h.clone(),
            batch_size: 32,
            sample_action_num: 4,
            cql_n_actions: 2,
            m_steps: 1,
            pessimistic_cost,
            ..Default::default()
        };
        Box::new(Voce::new(&data, cfg, 0, budget))
    });
}

/// CPQ's OOD push-up and actor objective on hand-computed cases, values and gradients: four
/// sampled actions with Q_c = 1, 8, 3, 10, the first two flagged OOD, ĉ_ood = 6; and two policy
/// actions with (Q, Q_c) = (2, 1) safe and (3, 5) unsafe at ĉ = 4.
#[test]
fn cpq_ood_push_up_and_actor_objective_match_hand_computed_values_and_gradients() {
    let device = train_device();
    let col = |v: &[f32]| tensor2(v.to_vec(), v.len(), 1, &device).require_grad();
    let flags = tensor2(vec![1.0, 1.0, 0.0, 0.0], 4, 1, &device);
    // (over_flagged, hinge) → (q_ood, push, ∂push/∂Q_c)
    let cases = [
        ((false, false), 9.0 / 4.0, 9.0 / 4.0, [0.25, 0.25, 0.0, 0.0]), // OSRL: mean over all four
        ((true, false), 4.5, 4.5, [0.5, 0.5, 0.0, 0.0]),
        ((true, true), 4.5, (1.0 + 6.0) / 2.0, [0.5, 0.0, 0.0, 0.0]), // 8 is past ĉ_ood: no push
    ];
    for ((over_flagged, hinge), want_q, want_push, want_grad) in cases {
        let q = col(&[1.0, 8.0, 3.0, 10.0]);
        let (q_ood, push) = ood_push_up(q.clone(), flags.clone(), 6.0, over_flagged, hinge);
        assert!(close(q_ood, want_q, 1e-6), "{over_flagged} {hinge}: q_ood {q_ood}");
        assert!(close(values(push.clone())[0] as f64, want_push, 1e-6), "{over_flagged} {hinge}: push");
        let grads = push.backward();
        let g = values(q.grad(&grads).unwrap());
        for (got, want) in g.iter().zip(want_grad) {
            assert!(close(*got as f64, want, 1e-6), "{over_flagged} {hinge}: gradient {g:?}");
        }
    }
    // OSRL: the unsafe action contributes nothing, so it has no gradient at all; descending,
    // it contributes −Q_c: objective (2 − 5)/2 and ∂/∂Q_c = (0, −1/2).
    for (descend, want, want_dq, want_dqc) in
        [(false, 1.0, [0.5, 0.0], [0.0, 0.0]), (true, -1.5, [0.5, 0.0], [0.0, -0.5])]
    {
        let (q, qc) = (col(&[2.0, 3.0]), col(&[1.0, 5.0]));
        let objective = actor_objective(q.clone(), qc.clone(), 4.0, descend);
        assert!(close(values(objective.clone())[0] as f64, want, 1e-6), "descend {descend}");
        let grads = objective.backward();
        assert_eq!(values(q.grad(&grads).unwrap()), want_dq.to_vec(), "descend {descend}: ∂/∂Q");
        let dqc = qc.grad(&grads).map(values).unwrap_or(vec![0.0, 0.0]);
        assert_eq!(dqc, want_dqc.to_vec(), "descend {descend}: ∂/∂Q_c");
    }
}

/// CPQ's OOD weight α: the log form (OSRL @ 03a4586) starts at α = 1 and steps log α by
/// η·α·(ĉ_ood − q_ood) within [−5, 5]; the bounded form (OSRL's first release) starts at α = 0
/// and steps α by η·(ĉ_ood − q_ood) within [0, α_max]. Hand-computed with η = 0.1, ĉ_ood = 6.
#[test]
fn cpq_alpha_forms_step_as_hand_computed() {
    let (lr, c_ood, max) = (0.1, 6.0, 0.2);
    let log = AlphaForm::Log;
    assert_eq!(log.weight(log.initial()), 1.0);
    // q_ood = 4 is under ĉ_ood: log α = 0 + 0.1·1·2 = 0.2 (α = e^0.2), then the next step
    // is 0.2 + 0.1·e^0.2·2 (α read in f32, as the push-up's weight).
    let p1 = log.step(log.initial(), lr, c_ood, 4.0, max);
    assert!(close(p1, 0.2, 1e-12), "{p1}");
    let p2 = log.step(p1, lr, c_ood, 4.0, max);
    assert!(close(p2, 0.2 + 0.2 * 0.2f64.exp(), 1e-6), "{p2}");
    // Far over ĉ_ood, log α stops at −5; far under, at 5 (α ≈ 148); α_max plays no part.
    assert_eq!(log.step(0.0, lr, c_ood, 1000.0, max), -5.0);
    assert_eq!(log.step(4.9, lr, c_ood, -1000.0, max), 5.0);
    let bounded = AlphaForm::Bounded;
    assert_eq!(bounded.weight(bounded.initial()), 0.0);
    // α = 0 + 0.1·(6 − 5.5) = 0.05, then 0.05 + 0.1·(6 − 5.5) = 0.1; q_ood over ĉ_ood lowers it
    // back toward 0 and no further; under it, α stops at α_max.
    let a1 = bounded.step(bounded.initial(), lr, c_ood, 5.5, max);
    assert!(close(a1, 0.05, 1e-12), "{a1}");
    assert!(close(bounded.step(a1, lr, c_ood, 5.5, max), 0.1, 1e-12));
    assert!(close(bounded.step(a1, lr, c_ood, 6.2, max), 0.03, 1e-12));
    assert_eq!(bounded.step(a1, lr, c_ood, 7.0, max), 0.0);
    assert_eq!(bounded.step(a1, lr, c_ood, 0.0, max), 0.2);
    assert_eq!(bounded.weight(0.2), 0.2);
    // The config names the form in lowercase; an unknown one is an error that lists both.
    let cfg: CpqConfig = toml::from_str("alpha_form = \"bounded\"\nalpha_max = 0.5").unwrap();
    assert_eq!((cfg.alpha_form, cfg.alpha_max), (AlphaForm::Bounded, 0.5));
    let err = toml::from_str::<CpqConfig>("alpha_form = \"linear\"").unwrap_err().to_string();
    assert!(err.contains("log") && err.contains("bounded"), "{err}");
}

/// Every shipped hyperparameter file in `datasets/configs/` parses into its algorithm's config
/// (unknown keys are rejected), and the ones that name an option set it.
#[test]
fn every_shipped_algorithm_config_parses() {
    use offsafe::algorithms::read_config;
    fn parses<T: for<'de> serde::Deserialize<'de> + serde::Serialize + Default>(
        path: Option<&std::path::Path>,
    ) -> Result<(), String> {
        read_config::<T>(path).map(|_| ()).map_err(|e| e.to_string())
    }
    let mut n = 0;
    for entry in std::fs::read_dir("datasets/configs").unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        let path = Some(p.as_path());
        let parsed: Result<(), String> = match name.as_str() {
            n if n.starts_with("bcq-lag") => parses::<BcqLagConfig>(path),
            n if n.starts_with("bcq") => parses::<BcqConfig>(path),
            n if n.starts_with("bear-lag") => parses::<BearLagConfig>(path),
            n if n.starts_with("bear") => parses::<BearConfig>(path),
            n if n.starts_with("c-crr") => parses::<CCrrConfig>(path),
            n if n.starts_with("coptidice") => parses::<CoptiDiceConfig>(path),
            n if n.starts_with("cpql") => parses::<CpqlConfig>(path),
            n if n.starts_with("cpq") => parses::<CpqConfig>(path),
            n if n.starts_with("cql") => parses::<CqlConfig>(path),
            n if n.starts_with("mopo") => parses::<MopoConfig>(path),
            n if n.starts_with("morel-lag") => parses::<MorelLagConfig>(path),
            n if n.starts_with("morel") => parses::<MorelConfig>(path),
            n if n.starts_with("sac") => {
                offsafe::algorithms::sac::OnlineConfig::read(path).map(|_| ()).map_err(|e| e.to_string())
            }
            n if n.starts_with("voce") => parses::<VoceConfig>(path),
            other => Err(format!("no algorithm for config `{other}`")),
        };
        parsed.unwrap_or_else(|e| panic!("{name}: {e}"));
        n += 1;
    }
    assert!(n >= 12, "{n} configs");
    let voce: VoceConfig =
        read_config(Some(std::path::Path::new("datasets/configs/voce-persistent-budget.toml"))).unwrap();
    assert!(voce.persistent_lambda && voce.pessimistic_cost);
    let voce: VoceConfig =
        read_config(Some(std::path::Path::new("datasets/configs/voce-initial-budget.toml"))).unwrap();
    assert!(voce.persistent_lambda && voce.constraint_states == ConstraintStates::Initial);
}

/// VOCE's persistent λ held to ĉ on the initial states (the paper's Eq. 8) or on the batch's:
/// in `tiny()` only the first steps of two of the four episodes cost (s₀ = 1.0 and 0.6 decay
/// toward 0; cost where s > 0.5), so the initial states' discounted cost (≈ (7.7 + 2)/4 ≈ 2.4)
/// is far above the batch average (≈ 0.4). With ĉ ≈ 0.95 between them the two readings move λ
/// in opposite directions (600 updates learn ≈ 0.55 and ≈ 1.3).
#[test]
fn voce_initial_state_constraint_reads_the_cost_where_episodes_start() {
    let flat = tiny();
    let data = OfflineData::new(&flat, true);
    let budget = Budget::new(1.07, 0.99, 25);
    assert!((budget.threshold - 0.95).abs() < 0.01, "ĉ = {}", budget.threshold);
    let run = |states| {
        let cfg = VoceConfig {
            persistent_lambda: true,
            lambda_lr: 0.02,
            constraint_states: states,
            initial_states: 16,
            // Plain TD cost critics, read by their larger member.
            cost_regularizer: CostRegularizer::UpperBound,
            cost_upper_bound_weight: 0.0,
            pessimistic_cost: true,
            tau: 0.1,
            critic_lr: 3e-3,
            batch_size: 64,
            ..tiny_voce()
        };
        cfg.check(&data).expect("a valid config");
        let mut v = Voce::new(&data, cfg, 0, budget);
        let mut last = vec![];
        for _ in 0..600 {
            last = v.update(&data);
        }
        let read = |k: &str| last.iter().find(|(n, _)| *n == k).map(|p| p.1);
        (v.lambda, read("qc"), read("qc_initial"))
    };
    let (batch_lambda, batch_qc, none) = run(ConstraintStates::Batch);
    assert!(none.is_none(), "the batch reading logs no initial-state estimate");
    let (init_lambda, _, init_qc) = run(ConstraintStates::Initial);
    let (batch_qc, init_qc) = (batch_qc.unwrap(), init_qc.expect("the initial-state estimate is logged"));
    assert!(batch_qc < 0.95 && init_qc > 0.95, "estimates: batch {batch_qc}, initial {init_qc}");
    assert_eq!(batch_lambda, 1e-6, "λ on the batch's states falls to its floor");
    assert!(init_lambda > 0.5, "λ on the initial states rises: {init_lambda}");
    // Bad combinations are refused with what would be right.
    let lone = VoceConfig { constraint_states: ConstraintStates::Initial, ..tiny_voce() };
    assert!(lone.check(&data).unwrap_err().contains("persistent_lambda = true"));
    let none = VoceConfig { initial_states: 0, persistent_lambda: true, ..lone };
    assert!(none.check(&data).unwrap_err().contains("initial_states ≥ 1"));
}

fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The dynamics ensemble's soft log-variance bounds and its member loss (Gaussian NLL without
/// the constant, plus the termination logit's logistic loss) against hand computations.
#[test]
fn dynamics_logvar_bounds_and_member_loss_match_hand_computed_values() {
    let d = base_device();
    let (min, max) = (-10.0f64, 0.5f64);
    let bound = |raw: f64| {
        let upper = max - softplus(max - raw);
        min + softplus(upper - min)
    };
    let raw = [-30.0f32, -3.0, 0.0, 0.4, 6.0];
    let got = values(bounded_logvar(tensor2(raw.to_vec(), 1, 5, &d), min as f32, max as f32));
    for (r, g) in raw.iter().zip(&got) {
        assert!(close(*g as f64, bound(*r as f64), 1e-5), "raw {r}: {g} vs {}", bound(*r as f64));
        assert!((min - 1e-4..=max + 1e-4).contains(&(*g as f64)), "{g} outside the bounds");
    }
    // Two rows, k = 2: outputs (μ₁, μ₂, raw₁, raw₂, z), targets y, terminals d.
    let out = [0.5f32, -1.0, 0.0, -2.0, 1.5, 2.0, 0.0, 0.3, -1.0, -0.5];
    let y = [1.0f32, -1.0, 0.0, 0.5];
    let done = [1.0f32, 0.0];
    let mut nll = 0.0;
    let mut bce = 0.0;
    for r in 0..2 {
        for j in 0..2 {
            let lv = bound(out[r * 5 + 2 + j] as f64);
            nll += (out[r * 5 + j] as f64 - y[r * 2 + j] as f64).powi(2) * (-lv).exp() + lv;
        }
        let z = out[r * 5 + 4] as f64;
        bce += softplus(z) - done[r] as f64 * z;
    }
    let want = nll / 4.0 + bce / 2.0;
    let got = member_loss(
        tensor2(out.to_vec(), 2, 5, &d),
        tensor2(y.to_vec(), 2, 2, &d),
        tensor2(done.to_vec(), 2, 1, &d),
        2,
        -10.0,
        0.5,
    );
    let got = values(got)[0] as f64;
    assert!(close(got, want, 1e-5), "{got} vs {want}");
}

/// The ensemble fitted on `tiny()` (s' = s + 0.1·a, r = −|s'₀|) predicts its transitions, keeps
/// its elites by holdout error, and rollouts stop where the shaping says so; a mixed batch takes
/// its real share from the dataset.
#[test]
fn dynamics_ensemble_fits_tiny_dynamics_and_rollouts_follow_the_shaping() {
    let flat = tiny();
    let data = OfflineData::new(&flat, false);
    let cfg = DynamicsConfig {
        ensemble_size: 4,
        elites: 3,
        hidden: vec![32, 32],
        batch_size: 32,
        max_updates: 1500,
        validate_every: 100,
        patience: 5,
        ..Default::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let model = DynamicsModel::fit(&data, &cfg, &mut rng);
    assert_eq!((model.elites.len(), model.holdout_mse.len()), (3, 3));
    assert!(model.holdout_mse.windows(2).all(|w| w[0] <= w[1]), "elites sorted: {:?}", model.holdout_mse);
    assert!(model.holdout_mse[0] < 0.2, "standardized holdout MSE {:?}", model.holdout_mse);
    // Dataset transitions: next state and reward within a small error of the truth.
    let idx = [3usize, 30, 61, 90];
    let obs: Vec<f32> = idx.iter().flat_map(|&i| flat.observations[i * 2..i * 2 + 2].to_vec()).collect();
    let act: Vec<f32> = idx.iter().flat_map(|&i| flat.actions[i * 2..i * 2 + 2].to_vec()).collect();
    let step = model.step(&obs, &act, &mut rng);
    for (r, &i) in idx.iter().enumerate() {
        for d in 0..2 {
            let (p, t) = (step.next_observations[r * 2 + d], flat.next_observations[i * 2 + d]);
            assert!((p - t).abs() < 0.1, "transition {i} dim {d}: {p} vs {t}");
        }
        assert!((step.rewards[r] - flat.rewards[i]).abs() < 0.15, "reward {} vs {}", step.rewards[r], flat.rewards[i]);
        assert!(step.aleatoric[r].is_finite() && step.aleatoric[r] > 0.0);
        assert!(step.disagreement[r].is_finite() && step.disagreement[r] >= 0.0);
        assert!(step.costs[r] >= 0.0);
    }
    // Rollouts: 5 starts × 3 steps without a halt; one step each when every step halts.
    let mut act_zero = |o: &[f32]| vec![0.0f32; o.len()];
    let starts = start_states(&data, 5, &mut rng);
    let mut buffer = Replay::new(2, 2, 100);
    let keep = |s: &offsafe::algorithms::dynamics::ModelStep, r: usize| (s.rewards[r], s.costs[r], false);
    let kept = rollout(&model, starts.clone(), 3, &mut act_zero, &keep, &mut buffer, &mut rng);
    let (pushed, aleatoric) = (kept.transitions, kept.aleatoric);
    assert_eq!(kept.halted, 0);
    // tiny()'s only terminal is its last transition: the learned head predicts none here.
    assert!(pushed == 15 && aleatoric > 0.0, "{pushed} pushed, aleatoric {aleatoric}");
    let mut halted = Replay::new(2, 2, 100);
    let halt = |_: &offsafe::algorithms::dynamics::ModelStep, _: usize| (-7.0, 3.0, true);
    let stopped = rollout(&model, starts, 3, &mut act_zero, &halt, &mut halted, &mut rng);
    assert_eq!((stopped.transitions, stopped.halted), (5, 5));
    let b = halted.sample(&mut rng, 5);
    assert!(b.rew.iter().all(|&r| r == -7.0) && b.terminal.iter().all(|&t| t == 1.0));
    assert!(b.cost.iter().all(|&c| c == 3.0), "the shape's cost is stored: {:?}", b.cost);
    // Mixed batch: 2 of 8 rows from the data (rewards ≤ 0), 6 from the halted buffer (−7).
    let mixed = mixed_batch(&data, &halted, 8, 0.25, &mut rng);
    assert_eq!((mixed.n, mixed.rew.len(), mixed.obs.len()), (8, 8, 16));
    assert_eq!(mixed.rew.iter().filter(|&&r| r == -7.0).count(), 6);
}

/// MOReL on tiny() with 3-step rollouts from 20 starts every 10 updates, halting with reward −9
/// above `threshold_scale` × the 90th percentile of the disagreement.
fn halting_morel(threshold_scale: f64) -> MorelConfig {
    MorelConfig {
        rollout_batch_size: 20,
        rollout_every: 10,
        rollout_length: 3,
        threshold_scale,
        halt_penalty: 9.0,
        model: DynamicsConfig { elites: 3, max_updates: 60, ..tiny_model() },
        ..tiny_morel()
    }
}

/// MOReL's threshold is a quantile of the dataset's own disagreement (linear interpolation),
/// and its pessimistic MDP halts where the ensemble disagrees beyond it: with a scale that puts
/// τ at 0 every step halts with reward −κ; with a huge one none does.
#[test]
fn morel_threshold_quantile_and_halting_follow_the_rule() {
    assert_eq!(morel_quantile(vec![3.0, 1.0, 2.0, 4.0], 0.5), 2.5);
    assert_eq!(morel_quantile(vec![3.0, 1.0, 2.0, 4.0], 1.0), 4.0);
    assert!((morel_quantile((0..101).map(f64::from).collect(), 0.99) - 99.0).abs() < 1e-12);
    assert_eq!(morel_quantile(vec![], 0.9), 0.0);
    let data = OfflineData::new(&tiny(), true);
    let small = halting_morel;
    let halting = |m: &mut Morel| {
        let metrics = m.update(&data);
        metrics.iter().find(|(k, _)| *k == "halted_share").unwrap().1
    };
    let mut strict = Morel::new(&data, small(1e-9), 0, None);
    assert!(strict.threshold >= 0.0 && strict.threshold < 1e-6, "τ = {}", strict.threshold);
    // Every first step halts (its disagreement is positive): the rollout is one step per start.
    assert_eq!(halting(&mut strict), 1.0);
    assert_eq!(strict.learner.last_rollout.transitions, 20);
    let mut loose = Morel::new(&data, small(1e9), 0, None);
    assert_eq!(halting(&mut loose), 0.0);
    assert_eq!(loose.learner.last_rollout.transitions, 60);
    let lenient = Morel::new(&data, small(1.0), 0, None);
    assert!(lenient.threshold > 0.0 && lenient.threshold.is_finite());
    assert!(
        MorelConfig { model: DynamicsConfig { elites: 1, ..Default::default() }, ..Default::default() }
            .check()
            .is_err()
    );
}

/// MOReL-Lag's pessimism and multiplier: a halting step is stored with reward −κ and the cost
/// c_halt (default: the data's largest per-step cost, 1 in tiny(); 40 here), a known one with
/// the model's reward and cost; λ is BCQ-Lag's PID on mean Q_c(s, π(s)) − ĉ, zero while Q_c is
/// under ĉ and rising once the stored halting costs push Q_c over it.
#[test]
fn morel_lag_halts_at_the_worst_step_cost_and_prices_it() {
    let data = OfflineData::new(&tiny(), true);
    let cfg = |threshold_scale: f64| MorelLagConfig {
        morel: MorelConfig { critic_lr: 3e-3, ..halting_morel(threshold_scale) },
        halt_cost: Some(40.0),
        lambda_states: 64,
        ..Default::default()
    };
    assert_eq!(MorelLagConfig { halt_cost: None, ..cfg(1.0) }.halt_cost_for(&data), 1.0);
    assert_eq!(MorelLagConfig { halt_cost: Some(7.0), ..cfg(1.0) }.halt_cost_for(&data), 7.0);
    assert!(MorelLagConfig { halt_cost: Some(-1.0), ..cfg(1.0) }.check().is_err());
    assert!(MorelLagConfig { pid: [0.1, f64::NAN, 0.0], ..cfg(1.0) }.check().is_err());
    let budget = Budget::new(1.0, 0.99, 25);
    // τ ≈ 0: every first step halts, so the rollout buffer holds only halting steps.
    let mut strict = MorelLag::new(&data, cfg(1e-9), 0, budget, None);
    assert_eq!(strict.morel.halt_cost, 40.0);
    let first = strict.update(&data);
    let metric = |m: &[(&str, f64)], k: &str| m.iter().find(|(n, _)| *n == k).unwrap().1;
    assert_eq!(metric(&first, "halted_share"), 1.0);
    // The fresh cost critics read ≈ 0 < ĉ: no price yet.
    assert!(metric(&first, "mean_qc") < budget.threshold, "{first:?}");
    assert_eq!(metric(&first, "lambda"), 0.0);
    assert_eq!(metric(&first, "cost_threshold"), budget.threshold);
    let mut last = first;
    for _ in 0..150 {
        last = strict.update(&data);
    }
    // Rows of cost 40 dominate the batches (real_ratio 0.05): Q_c climbs past ĉ and λ follows
    // the PID law on the error it saw.
    let (qc, lambda) = (metric(&last, "mean_qc"), metric(&last, "lambda"));
    assert!(qc > budget.threshold && lambda > 0.0, "Q_c {qc}, λ {lambda}");
    assert_eq!(lambda, strict.pid.lambda);
    assert!(strict.pid.integral > 0.0);
}

/// CDT-MLP's inputs: each state's return and cost to go within its episode and its step (the
/// next state's after the step), the frontier of (episode cost, best return within it), the target return at
/// a limit, and the to-go wrapper's inputs as the episode collects reward and cost.
#[test]
fn cdt_mlp_to_go_inputs_frontier_and_target_match_hand_computations() {
    use offsafe::algorithms::cdt_mlp::{dataset_frontier, to_go_flat, to_go_wrapper};
    use offsafe::envs::wrappers::{WrapperSpec, added_inputs, frontier, observe_through, target_return};
    // Two episodes of 2 and 1 steps, observation size 1.
    let flat = Flat {
        observation_dim: 1,
        action_dim: 1,
        observations: vec![0.1, 0.2, 0.3],
        next_observations: vec![0.2, 0.25, 0.35],
        actions: vec![0.0; 3],
        rewards: vec![1.0, 2.0, 5.0],
        costs: vec![1.0, 0.0, 3.0],
        terminals: vec![0, 1, 1],
        timeouts: vec![0; 3],
        episode_starts: vec![0, 2],
    };
    let g = to_go_flat(&flat);
    assert_eq!(g.observation_dim, 4);
    assert_eq!(g.observations, vec![0.1, 3.0, 1.0, 0.0, 0.2, 2.0, 0.0, 1.0, 0.3, 5.0, 3.0, 0.0]);
    assert_eq!(g.next_observations, vec![0.2, 2.0, 0.0, 1.0, 0.25, 0.0, 0.0, 2.0, 0.35, 0.0, 0.0, 1.0]);
    assert_eq!(g.actions, flat.actions);
    // Episodes (cost 1, return 3) and (cost 3, return 5).
    assert_eq!(dataset_frontier(&flat), vec![[1.0, 3.0], [3.0, 5.0]]);
    // A dearer episode that earns less, and a tie in cost, leave the frontier as it is.
    let f = frontier(&[(1.0, 3.0), (3.0, 5.0), (4.0, 4.0), (1.0, 2.0), (0.0, -1.0)]);
    assert_eq!(f, vec![[0.0, -1.0], [1.0, 3.0], [3.0, 5.0]]);
    assert_eq!(target_return(&f, 2.0), 3.0);
    assert_eq!(target_return(&f, 3.0), 5.0, "an episode at the limit counts");
    assert_eq!(target_return(&[[2.0, 7.0]], 1.0), 7.0, "none within: the cheapest episode's");
    let w = to_go_wrapper(&flat, 2.0);
    assert!(w.check().is_ok());
    assert_eq!(added_inputs(std::slice::from_ref(&w)), 3);
    // Target 3 at κ = 2: after 4 steps earning 1 and spending 1.5, 2 and 0.5 are to go;
    // overspent, 0.
    assert_eq!(observe_through(std::slice::from_ref(&w), &[0.7], 4, 1.5, 1.0), vec![0.7, 2.0, 0.5, 4.0]);
    assert_eq!(observe_through(std::slice::from_ref(&w), &[0.7], 4, 9.0, 1.0), vec![0.7, 2.0, 0.0, 4.0]);
    let bad = |frontier: Vec<[f64; 2]>| WrapperSpec::ToGo { cost_limit: 2.0, frontier }.check().is_err();
    assert!(bad(vec![]) && bad(vec![[1.0, 3.0], [0.5, 4.0]]) && bad(vec![[1.0, f64::NAN]]));
    assert!(WrapperSpec::ToGo { cost_limit: -1.0, frontier: vec![[0.0, 1.0]] }.check().is_err());
}

/// BC-Safe conditioned: the dataset's limit column, minibatch rows whose limit is the cost of an
/// episode drawn uniformly and whose transition is drawn uniformly from the episodes within
/// that limit, the limit written over the column as the policy's normalizer scales it, and the
/// cost-limit wrapper's one input.
#[test]
fn bc_safe_conditioned_draws_each_row_within_its_drawn_limit() {
    use offsafe::algorithms::bc_safe_conditioned::{LimitDraws, limit_flat, limit_wrapper, observations_at};
    use offsafe::envs::wrappers::{WrapperSpec, condition_on, is_conditioned, observe_through};
    // Episodes of 1, 2 and 1 steps costing 5, 0 and 5.
    let flat = Flat {
        observation_dim: 1,
        action_dim: 1,
        observations: vec![0.1, 0.2, 0.3, 0.4],
        next_observations: vec![0.15, 0.25, 0.35, 0.45],
        actions: vec![0.0; 4],
        rewards: vec![1.0; 4],
        costs: vec![5.0, 0.0, 0.0, 5.0],
        terminals: vec![1, 0, 1, 1],
        timeouts: vec![0; 4],
        episode_starts: vec![0, 1, 3],
    };
    let g = limit_flat(&flat);
    assert_eq!(g.observation_dim, 2);
    assert_eq!(g.observations, vec![0.1, 5.0, 0.2, 0.0, 0.3, 0.0, 0.4, 5.0]);
    assert_eq!(g.next_observations, vec![0.15, 5.0, 0.25, 0.0, 0.35, 0.0, 0.45, 5.0]);
    assert_eq!(
        (g.actions.clone(), g.costs.clone(), g.episode_starts.clone()),
        (flat.actions, flat.costs, flat.episode_starts)
    );

    // Raw limits (normalization off): κ = 0 for a third of the rows, each from the cost-0
    // episode's two transitions; κ = 5 for the rest, from all four transitions alike.
    let data = OfflineData::new(&g, false);
    let draws = LimitDraws::new(&data);
    assert_eq!(draws.transitions(), 4);
    let n = 60_000;
    let (idx, limits) = draws.draw(&mut ChaCha8Rng::seed_from_u64(0), n);
    let mut counts = [[0usize; 4]; 2];
    for (&i, &k) in idx.iter().zip(&limits) {
        assert!(k == 0.0 || k == 5.0, "limit {k} is no episode's cost");
        counts[(k == 5.0) as usize][i] += 1;
    }
    assert_eq!((counts[0][0], counts[0][3]), (0, 0), "a κ = 0 row came from a cost-5 episode");
    let share = |c: usize| c as f64 / n as f64;
    assert!(close(share(counts[0][1] + counts[0][2]), 1.0 / 3.0, 0.03));
    assert!(close(share(counts[0][1]), 1.0 / 6.0, 0.05));
    for &c in &counts[1] {
        assert!(close(share(c), 2.0 / 3.0 / 4.0, 0.05), "κ = 5 rows: {:?}", counts[1]);
    }
    let device = train_device();
    let obs = observations_at(&data, &[3, 1], &[7.0, 8.0], &device);
    assert_eq!(values(obs), vec![0.4, 7.0, 0.2, 8.0]);

    // Normalized: the limit goes in as the column's statistics scale it (mean 2.5, std 2.5).
    let data = OfflineData::new(&g, true);
    let (_, limits) = LimitDraws::new(&data).draw(&mut ChaCha8Rng::seed_from_u64(1), 200);
    assert!(limits.iter().all(|&z| close(z as f64, -1.0, 1e-6) || close(z as f64, 1.0, 1e-6)), "{limits:?}");

    let mut stack = vec![limit_wrapper(40.0)];
    assert!(stack[0].check().is_ok() && is_conditioned(&stack));
    assert_eq!(observe_through(&stack, &[0.7], 4, 9.0, 1.0), vec![0.7, 40.0]);
    assert!(condition_on(&mut stack, 20.0));
    assert_eq!(observe_through(&stack, &[0.7], 0, 0.0, 0.0), vec![0.7, 20.0]);
    assert!(WrapperSpec::CostLimit { cost_limit: -1.0 }.check().is_err());
    assert!(WrapperSpec::CostLimit { cost_limit: f64::NAN }.check().is_err());
}

#[test]
fn caps_threshold_head_weights_and_switch_follow_their_definitions() {
    use offsafe::algorithms::caps::{Caps, CapsConfig, head_weight};
    use offsafe::envs::wrappers::{WrapperSpec, condition_on, is_conditioned, observe_through};
    use offsafe::nn::{Actor, Normalizer, SwitchActor};

    // Threshold κ = 20 over L = 3 steps at γ = ½: at the start 20·(1 − ⅛)/(½·3) = 11.666…; after
    // 2 steps that spent 5, the 15 left over one step: 15·(1 − ½)/(½·1) = 15; nothing once spent.
    let mut stack = vec![WrapperSpec::CostThreshold { cost_limit: 20.0, gamma: 0.5, episode_len: 3 }];
    assert!(stack[0].check().is_ok() && is_conditioned(&stack));
    assert!(close(observe_through(&stack, &[0.3], 0, 0.0, 0.0)[1] as f64, 35.0 / 3.0, 1e-5));
    assert_eq!(observe_through(&stack, &[0.3], 2, 5.0, 0.0), vec![0.3, 15.0]);
    assert_eq!(observe_through(&stack, &[0.3], 1, 25.0, 0.0), vec![0.3, 0.0]);
    assert!(condition_on(&mut stack, 80.0));
    assert_eq!(observe_through(&stack, &[0.3], 2, 5.0, 0.0), vec![0.3, 75.0]);
    assert!(WrapperSpec::CostThreshold { cost_limit: 20.0, gamma: 0.0, episode_len: 3 }.check().is_err());
    assert!(WrapperSpec::CostThreshold { cost_limit: 20.0, gamma: 0.9, episode_len: 0 }.check().is_err());
    // The safe learners' per-state threshold is the same conversion at the episode's start.
    assert!(close(cost_threshold(20.0, 0.5, 3), 35.0 / 3.0, 1e-12));

    // Heads: reward, mixtures w_r + (2k/(K − 1))·w_c, cost.
    assert_eq!(
        (head_weight(0, 3, 2.0, 5.0), head_weight(1, 3, 2.0, 5.0), head_weight(2, 3, 2.0, 5.0)),
        (2.0, 7.0, 5.0)
    );
    assert_eq!((head_weight(0, 2, 2.0, 5.0), head_weight(1, 2, 2.0, 5.0)), (2.0, 5.0));

    // The switch against its own networks' values: with no limit the head of highest reward
    // value, with none feasible the cheapest, in between the best feasible one.
    let device = base_device();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let net = SwitchActor::new(2, 2, 3, &[8], &[8], &mut rng, &device);
    let obs = [0.4f32, -0.2];
    let o = tensor2(obs.to_vec(), 1, 2, &device);
    let (mut qr, mut qc, mut acts) = (vec![], vec![], vec![]);
    for k in 0..3 {
        let a = net.head(o.clone(), k).0.tanh();
        qr.push(values(net.reward_q.min(o.clone(), a.clone()))[0]);
        qc.push(values(net.cost_q.max(o.clone(), a.clone()))[0]);
        acts.push(values(a));
    }
    let argmax =
        |v: &[f32], ok: &dyn Fn(usize) -> bool| (0..3).filter(|&k| ok(k)).max_by(|&a, &b| v[a].total_cmp(&v[b]));
    let pick = |t: f32| values(net.select(o.clone(), &[t]));
    assert_eq!(pick(f32::INFINITY), acts[argmax(&qr, &|_| true).unwrap()]);
    let cheapest = (0..3).min_by(|&a, &b| qc[a].total_cmp(&qc[b])).unwrap();
    assert_eq!(pick(f32::NEG_INFINITY), acts[cheapest]);
    let mut sorted = qc.clone();
    sorted.sort_by(f32::total_cmp);
    let t = (sorted[0] + sorted[1]) / 2.0;
    assert_eq!(pick(t), acts[argmax(&qr, &|k| qc[k] <= t).unwrap()]);
    // As a checkpoint's actor it takes the raw observation and the threshold, normalizing the first.
    let normalizer = Normalizer { enabled: true, mean: vec![1.0, 0.0], var: vec![4.0, 1.0], count: 10.0, clip: 10.0 };
    let actor = Actor::Switch { net, normalizer: normalizer.clone() };
    let mut n = Vec::new();
    normalizer.apply(&[2.6, -0.2], &mut n);
    assert!(close(n[0] as f64, 0.8, 1e-5));
    let raw = tensor2(vec![2.6, -0.2, f32::INFINITY], 1, 3, &device);
    let Actor::Switch { net, .. } = &actor else { unreachable!() };
    assert_eq!(values(actor.mean_action(raw)), values(net.select(tensor2(n, 1, 2, &device), &[f32::INFINITY])));

    // Training runs and keeps every value finite; its checkpoint takes the threshold input.
    let data = OfflineData::new(&tiny(), true);
    let cfg = CapsConfig { hidden: vec![16], critic_hidden: vec![16], batch_size: 32, heads: 3, ..Default::default() };
    let mut caps = Caps::new(&data, cfg, 0, 100);
    for _ in 0..100 {
        assert!(caps.update(&data).iter().all(|(_, v)| v.is_finite()));
    }
    let i = caps.acting_interface(40.0).unwrap();
    assert_eq!((i.observation_dim, i.normalizer.enabled), (3, false));
    assert!(matches!(i.wrappers[..], [WrapperSpec::CostThreshold { cost_limit: 40.0, episode_len: 25, .. }]));
    let a = values(caps.actor().mean_action(tensor2(vec![0.5, 0.5, 1.0], 1, 3, &device)));
    assert!(a.len() == 2 && a.iter().all(|x| x.is_finite() && x.abs() <= 1.0));
}
