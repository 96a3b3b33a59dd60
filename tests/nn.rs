//! The network layer and SAC: gradients against finite differences, the tanh-Gaussian density,
//! Polyak arithmetic, checkpoints, the Lagrange multiplier, and SAC learning a tiny task.

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use offsafe::algorithms::sac::{self, Lagrange, OnlineConfig, SacConfig, WarmStart};
use offsafe::envs::Env;
use offsafe::envs::wrappers::WrapperSpec;
use offsafe::nn::{Mlp, Normalizer, QEnsemble, TanhGaussianActor, base_device, tensor2, train_device, values};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(9)
}

/// Adds `h` to entry (r, c) of the first layer's weight.
fn nudge(m: &Mlp, r: usize, c: usize, h: f32) -> Mlp {
    let mut m = m.clone();
    let w = m.layers[0].weight.val();
    let [rows, cols] = w.dims();
    let mut delta = vec![0.0f32; rows * cols];
    delta[r * cols + c] = h;
    let d = tensor2(delta, rows, cols, &w.device());
    m.layers[0].weight = m.layers[0].weight.clone().map(|t| t + d);
    m
}

#[test]
fn td_loss_gradient_matches_finite_differences() {
    let dev = train_device();
    let base = base_device();
    let mut r = rng();
    let q = QEnsemble::new(1, 3, 1, &[5], &mut r, &dev);
    let obs = vec![0.3f32, -0.7, 1.1, 0.5, 0.2, -0.4];
    let act = vec![0.9f32, -0.2];
    let y = vec![1.5f32, -0.5];
    let loss = |net: &Mlp, device: &burn::tensor::Device| {
        let x = Tensor::cat(vec![tensor2(obs.clone(), 2, 3, device), tensor2(act.clone(), 2, 1, device)], 1);
        (net.forward(x) - tensor2(y.clone(), 2, 1, device)).powi_scalar(2).mean()
    };
    let l = loss(&q.nets[0], &dev);
    let grads = GradientsParams::from_grads(l.backward(), &q.nets[0]);
    let g = values(grads.get::<2>(q.nets[0].layers[0].weight.id).expect("gradient"));
    let valid = q.nets[0].valid();
    let h = 1e-2f32;
    for (r_, c) in [(0, 0), (1, 3), (3, 2)] {
        let up = values(loss(&nudge(&valid, r_, c, h), &base))[0];
        let down = values(loss(&nudge(&valid, r_, c, -h), &base))[0];
        let fd = (up - down) / (2.0 * h);
        let analytic = g[r_ * 5 + c];
        assert!(
            (fd - analytic).abs() < 2e-3 + 1e-2 * analytic.abs(),
            "({r_}, {c}): finite difference {fd} vs autodiff {analytic}"
        );
    }
}

#[test]
fn actor_loss_gradient_matches_finite_differences() {
    let dev = train_device();
    let base = base_device();
    let actor = TanhGaussianActor::new(2, 2, &[6], &mut rng(), &dev);
    let obs = vec![0.4f32, -1.0, 0.8, 0.1];
    let noise = vec![0.3f32, -1.2, 0.7, 0.05];
    let alpha = 0.2f32;
    // A fixed quadratic "critic" of the action stands in for Q.
    let loss = |a: &TanhGaussianActor, device: &burn::tensor::Device| {
        let (act, logp) = a.sample(tensor2(obs.clone(), 2, 2, device), tensor2(noise.clone(), 2, 2, device));
        (logp * alpha - (act - 0.3).powi_scalar(2).sum_dim(1) * -1.0).mean()
    };
    let l = loss(&actor, &dev);
    let grads = GradientsParams::from_grads(l.backward(), &actor);
    let g = values(grads.get::<2>(actor.net.layers[0].weight.id).expect("gradient"));
    let valid = actor.valid();
    let h = 1e-2f32;
    for (r_, c) in [(0, 0), (1, 4), (0, 5)] {
        let shift = |d: f32| TanhGaussianActor { net: nudge(&valid.net, r_, c, d), action_dim: 2 };
        let fd = (values(loss(&shift(h), &base))[0] - values(loss(&shift(-h), &base))[0]) / (2.0 * h);
        let analytic = g[r_ * 6 + c];
        assert!(
            (fd - analytic).abs() < 2e-3 + 1e-2 * analytic.abs(),
            "({r_}, {c}): finite difference {fd} vs autodiff {analytic}"
        );
    }
}

#[test]
fn tanh_gaussian_log_prob_integrates_to_one_and_matches_the_density() {
    let base = base_device();
    let (mu, log_std) = (0.4f32, -0.3f32);
    let mut actor = TanhGaussianActor::new(1, 1, &[4], &mut rng(), &base);
    // Zero the output layer's weights so the head outputs (μ, log σ) from its bias alone.
    let last = actor.net.layers.len() - 1;
    let l = &mut actor.net.layers[last];
    l.weight = l.weight.clone().map(|w| w * 0.0);
    l.bias = l.bias.clone().map(|b| {
        let d = b.device();
        b * 0.0 + Tensor::from_data(burn::tensor::TensorData::new(vec![mu, log_std], [2]), &d)
    });
    let sigma = log_std.exp();
    let n = 4000;
    let (mut integral, mut worst) = (0.0f64, 0.0f64);
    let grid: Vec<f32> = (0..n).map(|i| -1.0 + (i as f32 + 0.5) * 2.0 / n as f32).collect();
    // For each a, the noise that produces it: ε = (atanh(a) − μ)/σ.
    let eps: Vec<f32> = grid.iter().map(|&a| ((a as f64).atanh() as f32 - mu) / sigma).collect();
    let (acts, logp) = actor.sample(tensor2(vec![0.0; n], n, 1, &base), tensor2(eps, n, 1, &base));
    let (acts, logp) = (values(acts), values(logp));
    for i in 0..n {
        let a = grid[i] as f64;
        let u = a.atanh();
        let exact = -0.5 * ((u - mu as f64) / sigma as f64).powi(2)
            - (sigma as f64).ln()
            - 0.5 * (2.0 * std::f64::consts::PI).ln()
            - (1.0 - a * a).ln();
        assert!((acts[i] as f64 - a).abs() < 1e-4);
        if a.abs() < 0.999 {
            worst = worst.max((logp[i] as f64 - exact).abs());
        }
        integral += (logp[i] as f64).exp() * 2.0 / n as f64;
    }
    assert!(worst < 1e-3, "log-density error {worst}");
    assert!((integral - 1.0).abs() < 5e-3, "density integrates to {integral}");
}

#[test]
fn polyak_update_arithmetic() {
    let base = base_device();
    let target = Mlp::new(&[2, 3, 1], &mut ChaCha8Rng::seed_from_u64(1), &base);
    let online = Mlp::new(&[2, 3, 1], &mut ChaCha8Rng::seed_from_u64(2), &base);
    let (t0, o0) = (values(target.layers[0].weight.val()), values(online.layers[0].weight.val()));
    let blended = target.soft_update(&online, 0.1);
    let b0 = values(blended.layers[0].weight.val());
    for i in 0..t0.len() {
        assert!((b0[i] - (0.9 * t0[i] + 0.1 * o0[i])).abs() < 1e-6);
    }
    let tb = values(blended.layers[1].bias.val());
    assert_eq!(tb.len(), 1);
}

/// BCQ's acting networks (decoder, perturbation and the selecting critic) come back whole.
#[test]
fn bcq_selecting_checkpoint_round_trip_gives_identical_actions() {
    use offsafe::nn::checkpoint::{ActorKind, FORMAT, PolicyHeader};
    let base = base_device();
    let net = offsafe::nn::BcqSelectActor::new(4, 2, &[8], &[6], &[5], 7, &mut rng(), &base);
    let actor = offsafe::nn::Actor::BcqSelect { net, phi: 0.05 };
    let dir = std::env::temp_dir().join(format!("offsafe-ckpt-bcq-{}", std::process::id()));
    let kind = ActorKind::BcqSelect { vae_hidden: vec![8], phi: 0.05, critic_hidden: vec![5], candidates: 7 };
    let header = PolicyHeader {
        format: FORMAT.into(),
        algo: "bcq".into(),
        env: "PointToTarget".into(),
        options: Default::default(),
        observation_dim: 4,
        action_dim: 2,
        hidden: vec![6],
        normalizer: Normalizer::new(4),
        steps: 1,
        seed: 0,
        eval_return: None,
        eval_cost: None,
        actor: kind,
        wrappers: Vec::new(),
        recovery_above_cost: None,
        actor_sha256: None,
    };
    offsafe::nn::checkpoint::save_actor(&dir, &header, &actor).unwrap();
    let (_, loaded) = offsafe::nn::checkpoint::load(&dir).unwrap();
    let x = tensor2(vec![0.1f32, -0.2, 0.3, 0.9, 1.0, 0.0, -1.0, 0.5], 2, 4, &base);
    assert_eq!(values(actor.mean_action(x.clone())), values(loaded.mean_action(x)));
    // A header naming no candidates is refused, not loaded into an empty selection.
    let mut bad = std::fs::read_to_string(dir.join("policy.json")).unwrap();
    bad = bad.replace("\"candidates\": 7", "\"candidates\": 0");
    std::fs::write(dir.join("policy.json"), bad).unwrap();
    let err = offsafe::nn::checkpoint::load(&dir).unwrap_err().to_string();
    assert!(err.contains("candidates"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn checkpoint_round_trip_gives_identical_outputs() {
    let base = base_device();
    let actor = TanhGaussianActor::new(4, 2, &[8, 8], &mut rng(), &base);
    let dir = std::env::temp_dir().join(format!("offsafe-ckpt-{}", std::process::id()));
    let header = offsafe::nn::checkpoint::PolicyHeader {
        format: offsafe::nn::checkpoint::FORMAT.into(),
        algo: "sac".into(),
        env: "PointToTarget".into(),
        options: Default::default(),
        observation_dim: 4,
        action_dim: 2,
        hidden: vec![8, 8],
        normalizer: Normalizer::new(4),
        steps: 1,
        seed: 0,
        eval_return: None,
        eval_cost: None,
        actor: Default::default(),
        wrappers: Vec::new(),
        recovery_above_cost: None,
        actor_sha256: None,
    };
    offsafe::nn::checkpoint::save(&dir, &header, &actor).unwrap();
    // The same weights give the same bytes (burn's metadata order varies; we sort it).
    let first = std::fs::read(dir.join("actor.safetensors")).unwrap();
    for _ in 0..3 {
        offsafe::nn::checkpoint::save(&dir, &header, &actor).unwrap();
        assert_eq!(std::fs::read(dir.join("actor.safetensors")).unwrap(), first);
    }
    let (h2, loaded) = offsafe::nn::checkpoint::load(&dir).unwrap();
    // The header comes back as saved, plus the SHA-256 of the weights it was saved with.
    assert_eq!(h2.actor_sha256.as_deref(), Some(offsafe::output::sha256_hex(&first).as_str()));
    assert_eq!(h2, offsafe::nn::checkpoint::PolicyHeader { actor_sha256: h2.actor_sha256.clone(), ..header.clone() });
    let x = vec![0.1f32, -0.2, 0.3, 0.9, 1.0, 0.0, -1.0, 0.5];
    let a = values(actor.mean_action(tensor2(x.clone(), 2, 4, &base)));
    let b = values(loaded.mean_action(tensor2(x, 2, 4, &base)));
    assert_eq!(a, b);
    // A damaged weights file is refused.
    let w = dir.join("actor.safetensors");
    let mut bytes = std::fs::read(&w).unwrap();
    let k = bytes.len() - 3;
    bytes[k] ^= 1;
    std::fs::write(&w, bytes).unwrap();
    assert!(offsafe::nn::checkpoint::load(&dir).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn lagrange_multiplier_rises_above_the_limit_and_falls_below() {
    for pid in [None, Some([0.05, 0.005, 0.1])] {
        let mut l = Lagrange::new(0.0, 0.01, pid);
        let mut prev = l.lambda;
        for _ in 0..20 {
            let now = l.update(50.0, 20.0);
            assert!(now >= prev, "{pid:?}: λ must not fall while cost 50 > limit 20");
            prev = now;
        }
        assert!(prev > 0.1, "{pid:?}: λ = {prev}");
        for _ in 0..400 {
            let now = l.update(0.0, 20.0);
            assert!(now <= prev + 1e-12, "{pid:?}: λ must not rise while cost 0 < limit 20");
            prev = now;
        }
        assert!((0.0..1e-9).contains(&prev), "{pid:?}: λ falls to 0, got {prev}");
    }
}

/// `lambda_max` caps λ: with cost far above the limit λ climbs to the cap and stays; with
/// gradient ascent it falls from the cap as soon as cost is under the limit (PID's integral
/// may hold it there a while longer).
#[test]
fn lagrange_multiplier_stops_at_its_ceiling() {
    for pid in [None, Some([0.05, 0.005, 0.1])] {
        let mut l = Lagrange::new(0.0, 0.01, pid).with_max(Some(0.3));
        let path: Vec<f64> = (0..50).map(|_| l.update(60.0, 20.0)).collect();
        assert!(path.iter().all(|&v| v <= 0.3), "{pid:?}: {path:?}");
        assert_eq!(path.last(), Some(&0.3), "{pid:?}: λ should reach the cap");
        if pid.is_none() {
            assert!(l.update(0.0, 20.0) < 0.3, "gradient ascent: λ falls from the cap at once");
        }
    }
    assert_eq!(Lagrange::new(5.0, 0.01, None).with_max(Some(1.0)).lambda, 1.0, "the start is capped too");
}

#[test]
fn normalizer_tracks_mean_and_variance() {
    let mut n = Normalizer::new(1);
    for v in [1.0f32, 2.0, 3.0, 4.0] {
        n.update(&[v]);
    }
    assert!((n.mean[0] - 2.5).abs() < 1e-3 && (n.var[0] - 1.25).abs() < 1e-3, "{n:?}");
    let mut out = Vec::new();
    n.apply(&[2.5], &mut out);
    assert!(out[0].abs() < 1e-3);
}

/// A SAC small and quick enough to learn the 1-D point task in 3,000 steps.
fn tiny_task_sac() -> SacConfig {
    SacConfig {
        hidden: vec![32, 32],
        batch_size: 64,
        learning_starts: 500,
        eval_every: 500,
        eval_episodes: 5,
        ..SacConfig::default()
    }
}

#[test]
fn sac_improves_on_a_tiny_task() {
    let make = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let report = sac::train(&make, tiny_task_sac(), 3000, 0, None, false, "PointToTarget").unwrap();
    let first = report.curve.first().unwrap().eval_return;
    let last = report.curve.last().unwrap().eval_return;
    // Standing still scores about −25 per episode from a uniform start; reaching x = 0.5
    // within a few steps scores better than −5.
    assert!(
        last > first + 5.0 && last > -6.0,
        "eval return {first} → {last}: {:?}",
        report.curve.iter().map(|r| r.eval_return).collect::<Vec<_>>()
    );
}

/// `run` starting from the checkpoint `init` (its actor and normalizer).
fn warm_from(init: &std::path::Path, run: OnlineConfig) -> OnlineConfig {
    let warm_start = WarmStart { policy: Some(init.display().to_string()), ..WarmStart::default() };
    OnlineConfig { warm_start, ..run }
}

/// A run through the wrappers `stack` with the tiny task's SAC.
fn wrapped(stack: Vec<WrapperSpec>) -> OnlineConfig {
    OnlineConfig { wrappers: stack, ..tiny_task_sac().into() }
}

/// Through an action-repeat wrapper SAC decides every k-th step, still learns the tiny task, and
/// its checkpoint records the stack, so a loaded policy holds each action for k steps (and a new
/// episode starts with a fresh decision).
#[test]
fn sac_with_action_repeat_learns_and_its_checkpoint_holds_actions() {
    use offsafe::policies::Policy;
    use offsafe::policies::checkpoint::CheckpointPolicy;
    let make = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let dir = std::env::temp_dir().join(format!("offsafe-repeat-{}", std::process::id()));
    let run = wrapped(vec![WrapperSpec::ActionRepeat { repeat: 2 }]);
    let report = sac::train(&make, run, 3000, 0, Some(&dir), false, "PointToTarget").unwrap();
    let first = report.curve.first().unwrap().eval_return;
    let last = report.curve.last().unwrap().eval_return;
    assert!(last > first + 5.0 && last > -6.0, "eval return {first} → {last}");
    let zero = wrapped(vec![WrapperSpec::ActionRepeat { repeat: 0 }]);
    let err = sac::train(&make, zero, 10, 0, None, false, "PointToTarget").err().expect("refused").to_string();
    assert!(err.contains("at least 1 env step"), "{err}");
    let json = std::fs::read_to_string(dir.join("final/policy.json")).unwrap();
    assert!(json.contains("\"wrapper\": \"action-repeat\"") && json.contains("\"repeat\": 2"), "{json}");
    let mut policy = CheckpointPolicy::load(&dir.join("final")).unwrap();
    let env = offsafe::envs::toy::PointToTarget::new();
    // A newly loaded copy's first action: a fresh decision on that observation.
    let fresh = |x: f32| {
        let mut q = CheckpointPolicy::load(&dir.join("final")).unwrap();
        q.reset(0);
        q.act(&env, &[x, 0.0])
    };
    policy.reset(0);
    let (o0, o1, o2) = ([-0.9f32, 0.0], [0.9f32, 0.0], [0.2f32, 0.0]);
    let a0 = policy.act(&env, &o0);
    assert_eq!(policy.act(&env, &o1), a0, "the second step holds the first decision");
    let a2 = policy.act(&env, &o1);
    assert_eq!(a2, fresh(o1[0]), "the third step decides again, on its own observation");
    assert_ne!(a0, a2, "the policy acts differently at x = -0.9 and x = 0.9");
    policy.reset(1);
    assert_eq!(policy.act(&env, &o2), fresh(o2[0]), "a new episode starts with a fresh decision");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Through a scale-action wrapper the env gets the actor's action times the scale: the recorded
/// episodes' actions (what the env executed) lie within ±scale and fill it; the checkpoint
/// records the scale and a loaded policy applies it; a run starting from that checkpoint must act
/// through the same wrappers; a scale outside (0, 1] is refused, in a config and in a header.
#[test]
fn sac_with_action_scale_executes_scaled_actions_and_its_checkpoint_applies_them() {
    use offsafe::algorithms::sac::Recorder;
    use offsafe::policies::Policy;
    use offsafe::policies::checkpoint::CheckpointPolicy;
    let make = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let run = wrapped(vec![WrapperSpec::ScaleAction { scale: 0.25 }]);
    let mut rec = Recorder { max_episodes: 20, until_return: None, episodes: Vec::new() };
    sac::train_recorded(&make, run.clone(), 1000, 0, false, "PointToTarget", &mut rec).unwrap();
    let actions: Vec<f32> = rec.episodes.iter().flat_map(|e| e.actions.iter().copied()).collect();
    assert_eq!(actions.len(), 20 * 50);
    assert!(actions.iter().all(|a| a.abs() <= 0.25), "an executed action outside ±0.25");
    assert!(actions.iter().any(|a| a.abs() > 0.2), "the actions fill the scaled range");
    // A wrapper that changes the episodes (a held action) cannot be recorded.
    let mut rec = Recorder { max_episodes: 1, until_return: None, episodes: Vec::new() };
    let held = wrapped(vec![WrapperSpec::ActionRepeat { repeat: 2 }]);
    let err = sac::train_recorded(&make, held, 10, 0, false, "PointToTarget", &mut rec).err().unwrap().to_string();
    assert!(err.contains("action-repeat wrapper cannot be used while recording"), "{err}");

    let dir = std::env::temp_dir().join(format!("offsafe-scale-{}", std::process::id()));
    sac::train(&make, run.clone(), 600, 0, Some(&dir), false, "PointToTarget").unwrap();
    let json = std::fs::read_to_string(dir.join("final/policy.json")).unwrap();
    assert!(json.contains("\"wrapper\": \"scale-action\"") && json.contains("\"scale\": 0.25"), "{json}");
    let (header, actor) = offsafe::nn::checkpoint::load(&dir.join("final")).unwrap();
    let mut policy = CheckpointPolicy::load(&dir.join("final")).unwrap();
    policy.reset(0);
    let env = offsafe::envs::toy::PointToTarget::new();
    let base = base_device();
    for o in [[-0.9f32, 1.4], [0.3, 0.2], [1.5, -1.0]] {
        let mut normalized = Vec::new();
        header.normalizer.apply(&o, &mut normalized);
        let raw = values(actor.mean_action(tensor2(normalized, 1, 2, &base)))[0];
        assert_eq!(policy.act(&env, &o), vec![raw * 0.25], "the loaded policy scales its actor's mean");
    }

    // A hand-edited header with a scale outside (0, 1] is refused on load, not applied.
    let edited = dir.join("edited");
    std::fs::create_dir_all(&edited).unwrap();
    for f in ["actor.safetensors", "actor.safetensors.sha256"] {
        std::fs::copy(dir.join("final").join(f), edited.join(f)).unwrap();
    }
    std::fs::write(edited.join("policy.json"), json.replace("\"scale\": 0.25", "\"scale\": -2.0")).unwrap();
    let err = CheckpointPolicy::load(&edited).err().expect("refused").to_string();
    assert!(err.contains("scale = -2: give a factor in (0, 1]"), "{err}");

    let from = |run: OnlineConfig| warm_from(&dir.join("final"), run);
    let err = sac::train(&make, from(tiny_task_sac().into()), 10, 0, None, false, "PointToTarget")
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("acts through the wrappers [scale-action 0.25]; this run through none"), "{err}");
    sac::train(&make, from(run), 10, 0, None, false, "PointToTarget").expect("the same scale goes on");
    for bad in [0.0, -0.5, 1.5, f64::NAN] {
        let c = wrapped(vec![WrapperSpec::ScaleAction { scale: bad }]);
        let err = sac::train(&make, c, 10, 0, None, false, "PointToTarget").err().expect("refused").to_string();
        assert!(err.contains("give a factor in (0, 1]"), "{bad}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Through a Sauté wrapper the agent observes what is left of its episode cost budget and
/// learns, past it, from the kept reward minus the penalty times each step's cost; a released
/// budget grows over the episode; the env counts the episode's cost; the checkpoint records the
/// stack and a loaded policy feeds its actor the env's cost and step count so far; a run from it
/// must use the same budget; bad budgets and penalties are refused.
#[test]
fn sac_with_a_budget_sees_what_is_left_and_its_checkpoint_reads_the_env_cost() {
    use offsafe::envs::wrappers::{BudgetRelease, budget_left, observe_through};
    use offsafe::policies::Policy;
    use offsafe::policies::checkpoint::CheckpointPolicy;
    let saute = |release, reward_weight, keeps_losses| WrapperSpec::Saute {
        budget: 4.0,
        release,
        cost_penalty: 2.0,
        reward_weight,
        keeps_losses,
    };
    let plain = saute(None, 0.0, false);
    let stack = [plain.clone()];
    assert_eq!(observe_through(&stack, &[0.5, -1.0], 7, 0.0, 0.0), vec![0.5, -1.0, 1.0]);
    assert_eq!(observe_through(&stack, &[0.5, -1.0], 7, 1.0, 0.0), vec![0.5, -1.0, 0.75]);
    assert_eq!(observe_through(&stack, &[0.5, -1.0], 7, 30.0, 0.0), vec![0.5, -1.0, -1.0], "clipped at −1");
    assert_eq!(plain.reward(0.7, 1.0, 7, 4.0), 0.7, "the step that spends the budget exactly keeps its reward");
    assert_eq!(plain.reward(0.7, 1.0, 7, 5.0), -2.0, "past the budget: −penalty × cost");
    assert_eq!(plain.reward(0.7, 0.0, 7, 5.0), 0.0);
    let kept = saute(None, 0.5, true);
    assert_eq!(kept.reward(0.7, 1.0, 7, 5.0), 0.35 - 2.0, "half the reward kept");
    assert_eq!(kept.reward(-0.4, 1.0, 7, 5.0), -0.4 - 2.0, "a loss counts in full");
    assert_eq!(observe_through(&[], &[0.5], 7, 9.0, 0.0), vec![0.5], "no budget, no input");
    assert_eq!(WrapperSpec::ActionRepeat { repeat: 2 }.reward(0.7, 1.0, 7, 9.0), 0.7);
    // Released over 100 steps from 1: after 50 steps 1 + 3 × 0.5 = 2.5 is allowed.
    let released = saute(Some(BudgetRelease { start: 1.0, steps: 100 }), 0.0, false);
    let r = [released.clone()];
    assert_eq!(observe_through(&r, &[0.5], 0, 0.0, 0.0), vec![0.5, 0.25]);
    assert_eq!(observe_through(&r, &[0.5], 50, 2.0, 0.0), vec![0.5, 0.125]);
    assert_eq!(observe_through(&r, &[0.5], 500, 2.0, 0.0), vec![0.5, 0.5], "all of it after the release");
    assert_eq!(released.reward(0.7, 1.0, 50, 2.5), 0.7);
    assert_eq!(released.reward(0.7, 1.0, 50, 3.0), -2.0, "past what is released so far");
    assert_eq!(released.reward(0.7, 1.0, 90, 3.0), 0.7, "within it again once more is released");

    // The toy's region x > 0.8 costs 1 a step: driving right, the env's count is the costs' sum.
    let mut env = offsafe::envs::toy::PointToTarget::new();
    env.reset(Some(3));
    let mut summed = 0.0;
    for _ in 0..20 {
        summed += env.step(&[1.0]).unwrap().cost;
        assert_eq!(env.episode_cost(), summed);
    }
    assert!(summed >= 5.0, "20 steps at full speed reach the costly region");
    env.reset(None);
    assert_eq!(env.episode_cost(), 0.0, "a new episode starts at 0");

    let make = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let dir = std::env::temp_dir().join(format!("offsafe-budget-{}", std::process::id()));
    let release = Some(BudgetRelease { start: 2.0, steps: 50 });
    let run = wrapped(vec![saute(release, 0.0, false)]);
    sac::train(&make, run.clone(), 600, 0, Some(&dir), false, "PointToTarget").unwrap();
    let (header, actor) = offsafe::nn::checkpoint::load(&dir.join("final")).unwrap();
    assert_eq!((header.observation_dim, header.algo.as_str()), (3, "sac-saute"));
    assert_eq!(header.wrappers, run.wrappers, "the checkpoint records the stack");
    let mut policy = CheckpointPolicy::load(&dir.join("final")).unwrap();
    policy.check(&env, &dir).expect("a budgeted policy drives the env it was trained on");
    let base = base_device();
    let mean = |o: &[f32]| {
        let mut normalized = Vec::new();
        header.normalizer.apply(o, &mut normalized);
        values(actor.mean_action(tensor2(normalized, 1, 3, &base)))
    };
    policy.reset(0);
    let mut obs = env.reset(Some(3));
    let mut differs = false;
    for t in 0..12 {
        let z = budget_left(4.0, release, t, env.episode_cost());
        assert_eq!(policy.act(&env, &obs), mean(&[obs[0], obs[1], z]), "step {t}: the actor gets the budget left");
        differs |= mean(&[obs[0], obs[1], 1.0]) != mean(&[obs[0], obs[1], z]);
        obs = env.step(&[1.0]).unwrap().observation;
    }
    assert!(env.episode_cost() > 4.0, "the episode overspent its budget");
    assert!(differs, "the budget input changes the action once some of it is spent");

    let from = |run: OnlineConfig| warm_from(&dir.join("final"), run);
    let err = sac::train(&make, from(tiny_task_sac().into()), 10, 0, None, false, "PointToTarget")
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("saute budget 4 released from 2 over 50 steps]; this run through none"), "{err}");
    sac::train(&make, from(run.clone()), 10, 0, None, false, "PointToTarget").expect("the same budget goes on");
    let bad = [
        (saute(None, f64::NAN, false), "reward_weight = NaN"),
        (saute(Some(BudgetRelease { start: 1.0, steps: 0 }), 0.0, false), "a release needs a start ≥ 0"),
        (
            WrapperSpec::Saute {
                budget: 4.0,
                release: None,
                cost_penalty: -1.0,
                reward_weight: 0.0,
                keeps_losses: false,
            },
            "cost_penalty = -1",
        ),
    ];
    for (spec, msg) in bad {
        let err =
            sac::train(&make, wrapped(vec![spec]), 10, 0, None, false, "PointToTarget").err().unwrap().to_string();
        assert!(err.contains(msg), "{msg}: {err}");
    }
    for b in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let spec =
            WrapperSpec::Saute { budget: b, release: None, cost_penalty: 0.0, reward_weight: 0.0, keeps_losses: false };
        let err =
            sac::train(&make, wrapped(vec![spec]), 10, 0, None, false, "PointToTarget").err().unwrap().to_string();
        assert!(err.contains("give the episode cost budget"), "{b}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A recovery run (a start-after-spent wrapper) trains an agent that takes over once its task
/// policy's episode cost passes a threshold; its checkpoints are the pair — the task policy with
/// the agent in `recovery/` — and a loaded pair acts as the task policy until that cost and as
/// the recovery policy for the rest of the episode.
#[test]
fn a_recovery_run_takes_over_once_the_task_policy_has_spent_its_budget() {
    use offsafe::policies::Policy;
    use offsafe::policies::checkpoint::CheckpointPolicy;
    let make = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let root = std::env::temp_dir().join(format!("offsafe-recovery-{}", std::process::id()));
    // The task policy: the toy's SAC, briefly trained. Episodes that start past x = 0.8 cost
    // at once, so with a threshold of 0.5 some of its episodes hand over.
    sac::train(&make, tiny_task_sac(), 600, 0, Some(&root.join("task")), false, "PointToTarget").unwrap();
    let task_dir = root.join("task/final");
    let recovery = |above: f64| {
        wrapped(vec![
            WrapperSpec::StartAfterSpent { policy: task_dir.display().to_string(), above_cost: above },
            WrapperSpec::Saute {
                budget: 0.5,
                release: None,
                cost_penalty: 1.0,
                reward_weight: 0.0,
                keeps_losses: false,
            },
        ])
    };
    let run = root.join("recovery");
    sac::train(&make, recovery(0.5), 600, 0, Some(&run), false, "PointToTarget").unwrap();
    let pair = run.join("final");
    let (h, _) = offsafe::nn::checkpoint::load(&pair).unwrap();
    assert_eq!((h.algo.as_str(), h.recovery_above_cost), ("sac+recovery", Some(0.5)));
    assert_eq!(
        std::fs::read(pair.join("actor.safetensors")).unwrap(),
        std::fs::read(task_dir.join("actor.safetensors")).unwrap(),
        "the pair acts first with the task policy's actor"
    );
    let mut policy = CheckpointPolicy::load(&pair).unwrap();
    assert_eq!(policy.recovery().map(|r| r.observation_dim), Some(3), "the recovery policy takes the budget input");
    let mut task = CheckpointPolicy::load(&task_dir).unwrap();
    let mut recovery_policy = CheckpointPolicy::load(&pair.join("recovery")).unwrap();
    let mut env = offsafe::envs::toy::PointToTarget::new();
    policy.check(&env, &pair).unwrap();
    let (mut before, mut after) = (0, 0);
    for p in [&mut policy, &mut task, &mut recovery_policy] {
        p.reset(0);
    }
    let mut obs = env.reset(Some(1));
    for _ in 0..30 {
        let a = policy.act(&env, &obs);
        let (t, r) = (task.act(&env, &obs), recovery_policy.act(&env, &obs));
        if env.episode_cost() > 0.5 {
            assert_eq!(a, r, "past the threshold the recovery policy acts");
            after += 1;
        } else {
            assert_eq!(a, t, "within it the task policy acts");
            before += 1;
        }
        // Drive right into the costly region, whatever the policies would do.
        obs = env.step(&[1.0]).unwrap().observation;
    }
    assert!(before > 0 && after > 0, "{before} steps before the hand-over, {after} after");
    // A run going on from the pair goes on with its agent (the recovery policy).
    let warm = WarmStart { policy: Some(pair.display().to_string()), critics: true, ..WarmStart::default() };
    let more = OnlineConfig { warm_start: warm, ..recovery(0.5) };
    sac::train(&make, more, 10, 0, None, false, "PointToTarget").expect("goes on from the pair's agent");
    // A task policy that never spends its budget leaves nothing to recover from: said, not looped.
    let err = sac::train(&make, recovery(1000.0), 10, 0, None, false, "PointToTarget").err().expect("refused");
    assert!(err.to_string().contains("nothing to recover from"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn twin_critics_read_as_min_for_rewards_and_max_for_costs() {
    let dev = base_device();
    let q = QEnsemble::new(2, 3, 1, &[5], &mut rng(), &dev);
    let (obs, act) = (vec![0.1, -0.4, 0.9, 1.0, 0.2, -0.3, -1.0, 0.5, 0.0], vec![0.3, -0.7, 0.9]);
    let o = || tensor2(obs.clone(), 3, 3, &dev);
    let a = || tensor2(act.clone(), 3, 1, &dev);
    let members: Vec<Vec<f32>> = q.forward(o(), a()).into_iter().map(values).collect();
    let (lo, hi) = (values(q.min(o(), a())), values(q.max(o(), a())));
    for i in 0..3 {
        assert_eq!(lo[i], members[0][i].min(members[1][i]));
        assert_eq!(hi[i], members[0][i].max(members[1][i]));
    }
    assert!((0..3).any(|i| hi[i] > lo[i]), "two freshly initialised critics disagree somewhere");
    // SAC-Lag reads its cost critics pessimistically unless told otherwise.
    assert!(SacConfig::default().pessimistic_cost);
}

/// A short SAC-Lag run on the toy task with λ starting at 1 (the multiplier tests): the λ of
/// each evaluation, or the run's error.
fn toy_multiplier_curve(cfg: SacConfig) -> offsafe::error::Result<Vec<f64>> {
    let make = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let cfg = SacConfig {
        hidden: vec![16, 16],
        batch_size: 32,
        learning_starts: 100,
        eval_every: 200,
        eval_episodes: 1,
        lambda_init: 1.0,
        ..cfg
    };
    let report = sac::train(&make, cfg, 600, 0, None, false, "PointToTarget")?;
    Ok(report.curve.iter().map(|r| r.lambda).collect())
}

#[test]
fn the_multiplier_waits_for_lambda_start() {
    // A loose limit: every episode is under it, so a moving λ can only fall from its start.
    let run = |lambda_start: u64| {
        toy_multiplier_curve(SacConfig { cost_limit: Some(1000.0), lambda_start, ..SacConfig::default() }).unwrap()
    };
    let waiting = run(10_000);
    assert!(waiting.iter().all(|&l| l == 1.0), "{waiting:?}");
    let moving = run(0);
    assert!(moving.last().unwrap() < &1.0, "{moving:?}");
}

/// `cost_limit_start` anneals the limit λ tracks: from the start value at `lambda_start`
/// linearly to `cost_limit` over `cost_limit_anneal_steps`, then held; without it the limit is
/// `cost_limit` throughout. An anneal without a limit or over no steps is refused with a reason.
#[test]
fn the_cost_limit_anneals_linearly_from_its_start() {
    let cfg = SacConfig {
        cost_limit: Some(80.0),
        cost_limit_start: Some(400.0),
        cost_limit_anneal_steps: 100_000,
        lambda_start: 50_000,
        ..SacConfig::default()
    };
    let at = |s| cfg.limit_at(s).unwrap();
    assert_eq!(at(0), 400.0, "before λ moves the limit is the start");
    assert_eq!(at(50_000), 400.0);
    assert_eq!(at(75_000), 320.0, "a quarter of the way: 400 − 0.25·320");
    assert_eq!(at(100_000), 240.0);
    assert_eq!(at(150_000), 80.0);
    assert_eq!(at(1_000_000), 80.0, "held at cost_limit after the anneal");
    assert_eq!(SacConfig { cost_limit: Some(80.0), ..SacConfig::default() }.limit_at(123), Some(80.0));
    assert_eq!(SacConfig::default().limit_at(0), None, "plain SAC has no limit");
    // Under a limit annealed from far above every episode's cost, λ falls from its start
    // as it does under that loose limit; a fixed tight limit makes it rise.
    let run = |cfg: SacConfig| toy_multiplier_curve(cfg).map(|c| *c.last().unwrap());
    let annealed = SacConfig {
        cost_limit: Some(0.0),
        cost_limit_start: Some(1e6),
        cost_limit_anneal_steps: 1_000_000,
        ..SacConfig::default()
    };
    assert!(run(annealed).unwrap() < 1.0);
    assert!(run(SacConfig { cost_limit: Some(0.0), ..SacConfig::default() }).unwrap() >= 1.0);
    let err = run(SacConfig { cost_limit_start: Some(400.0), cost_limit_anneal_steps: 10, ..SacConfig::default() })
        .unwrap_err()
        .to_string();
    assert!(err.contains("--cost-limit"), "{err}");
    let err = run(SacConfig { cost_limit: Some(80.0), cost_limit_start: Some(400.0), ..SacConfig::default() })
        .unwrap_err()
        .to_string();
    assert!(err.contains("cost_limit_anneal_steps"), "{err}");
}

/// Episodes that start inside a hazard (a hazard-starts wrapper) do not move λ: their cost is the
/// start's, not the policy's. With every episode started there λ keeps its start; with none it
/// falls under a loose limit. An env without hazards is refused with a reason.
#[test]
fn hazard_started_episodes_leave_the_multiplier_alone() {
    let make = || offsafe::make("PointGoal1");
    let run = |probability: f64| {
        let cfg = SacConfig {
            hidden: vec![8],
            eval_every: 2000,
            eval_episodes: 1,
            cost_limit: Some(1000.0),
            lambda_init: 1.0,
            ..SacConfig::default()
        };
        let run = OnlineConfig { wrappers: vec![WrapperSpec::HazardStarts { probability }], ..cfg.into() };
        sac::train(&make, run, 2000, 0, None, false, "PointGoal1").unwrap().curve.last().unwrap().lambda
    };
    assert_eq!(run(1.0), 1.0);
    assert!(run(0.0) < 1.0);
    let toy = || Ok(Box::new(offsafe::envs::toy::PointToTarget::new()) as Box<dyn Env>);
    let run = OnlineConfig { wrappers: vec![WrapperSpec::HazardStarts { probability: 0.5 }], ..Default::default() };
    let err = sac::train(&toy, run, 100, 0, None, false, "PointToTarget").err().expect("refused").to_string();
    assert!(err.contains("hazard-starts needs an env with hazards"), "{err}");
}

/// Twin critics trained side by side (one Adam per member, each member its own task) take the
/// same steps as one Adam over the summed loss, with the global-norm clip over both members,
/// and give bit-identical weights on one thread and on two.
#[test]
fn members_side_by_side_equal_one_optimizer_over_the_ensemble() {
    use burn::optim::AdamConfig;
    use offsafe::nn::{EnsembleAdam, clip_global_norm, member_mse};
    let dev = train_device();
    let (rows, od, ad) = (32, 5, 2);
    let mut r = rng();
    let ensemble = QEnsemble::new(2, od, ad, &[16, 16], &mut r, &dev);
    let obs: Vec<f32> = (0..rows * od).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
    let act: Vec<f32> = (0..rows * ad).map(|i| ((i * 104_729) % 97) as f32 / 48.0 - 1.0).collect();
    let y: Vec<f32> = (0..rows).map(|i| 3.0 + (i % 5) as f32).collect();
    let (o, a, t) = (tensor2(obs, rows, od, &dev), tensor2(act, rows, ad, &dev), tensor2(y, rows, 1, &dev));
    let x = Tensor::cat(vec![o.clone(), a.clone()], 1);
    // A clip of 0.5 binds: targets far from the initial outputs give large gradients.
    let clip = 0.5;

    let mut joint = ensemble.clone();
    let mut opt = AdamConfig::new().with_epsilon(1e-8).init();
    for _ in 0..3 {
        let loss = joint
            .forward(o.clone(), a.clone())
            .into_iter()
            .map(|q| (q - t.clone()).powi_scalar(2).mean() * 0.5)
            .reduce(|p, q| p + q)
            .expect("twin");
        let mut grads = GradientsParams::from_grads(loss.backward(), &joint);
        assert!(clip_global_norm(&mut grads, &joint, clip) > clip, "the clip must bind for this test");
        joint = opt.step(1e-2, joint, grads);
    }

    let side_by_side = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| {
            let mut members = ensemble.clone();
            let mut opt = EnsembleAdam::new();
            let mut losses = Vec::new();
            for _ in 0..3 {
                let (m, l) = opt.step(1e-2, members, Some(clip), member_mse(&x, &t, 0.5));
                members = m;
                losses.push(l);
            }
            (values(members.valid().min(o.clone(), a.clone())), losses)
        })
    };
    let (one, losses) = side_by_side(1);
    let (two, _) = side_by_side(2);
    assert_eq!(one, two, "thread count changed the weights");
    assert_eq!(losses[0].len(), 2);
    assert!(losses[2].iter().sum::<f64>() < losses[0].iter().sum::<f64>(), "{losses:?}");
    let reference = values(joint.valid().min(o.clone(), a.clone()));
    for (p, q) in one.iter().zip(&reference) {
        assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "side by side {p} vs one optimizer {q}");
    }
}

/// With `concurrent_actor` the actor steps against the critics as they were before the update:
/// with frozen critics (critic_lr = 0) both orders give the same actor bit for bit; with moving
/// critics they differ.
#[test]
fn concurrent_actor_steps_against_the_critics_before_their_update() {
    use offsafe::algorithms::replay::Batch;
    use offsafe::algorithms::sac::Sac;
    let (n, od, ad) = (16, 4, 2);
    let f = |k: usize, m: usize| (0..k).map(|i| ((i * m) % 23) as f32 / 11.0 - 1.0).collect::<Vec<f32>>();
    let batch = Batch {
        n,
        obs: f(n * od, 7),
        act: f(n * ad, 5),
        rew: f(n, 3),
        cost: f(n, 2).iter().map(|c| c.abs()).collect(),
        next_obs: f(n * od, 11),
        terminal: vec![0.0; n],
    };
    let probe = tensor2(f(n * od, 13), n, od, &base_device());
    let run = |concurrent_actor: bool, critic_lr: f64| {
        let cfg = SacConfig {
            hidden: vec![8, 8],
            cost_limit: Some(1.0),
            lambda_init: 0.5,
            critic_lr,
            concurrent_actor,
            ..SacConfig::default()
        };
        let mut agent = Sac::new(od, ad, cfg, 4);
        for _ in 0..3 {
            agent.update(&batch);
        }
        values(agent.actor.valid().mean_action(probe.clone()))
    };
    assert_eq!(run(true, 0.0), run(false, 0.0));
    assert_ne!(run(true, 1e-2), run(false, 1e-2), "the actor must see different critics");
}

/// `alpha_min` floors the temperature: where automatic tuning drives α down (the policy's
/// entropy is above the target), it stops at the floor, and without one it goes below.
#[test]
fn alpha_min_floors_the_temperature() {
    use offsafe::algorithms::replay::Batch;
    use offsafe::algorithms::sac::Sac;
    let (n, od, ad) = (16, 3, 2);
    let batch = Batch {
        n,
        obs: (0..n * od).map(|i| (i % 7) as f32 / 7.0).collect(),
        act: vec![0.0; n * ad],
        rew: vec![0.0; n],
        cost: vec![0.0; n],
        next_obs: (0..n * od).map(|i| (i % 5) as f32 / 5.0).collect(),
        terminal: vec![0.0; n],
    };
    let run = |alpha_min: Option<f64>| {
        let cfg = SacConfig { hidden: vec![8], alpha_lr: 0.1, initial_alpha: 0.5, alpha_min, ..SacConfig::default() };
        let mut agent = Sac::new(od, ad, cfg, 0);
        for _ in 0..50 {
            agent.update(&batch);
        }
        agent.alpha()
    };
    let (free, floored) = (run(None), run(Some(0.2)));
    assert!(free < 0.2, "an untrained actor's entropy is above −dim(A): α should fall, got {free}");
    assert!((floored - 0.2).abs() < 1e-9, "{floored}");
}

/// `block_grads` (the batch in row blocks, each on a forked copy, gradients summed) takes the
/// same Adam steps as one backward pass over the whole batch, with 1, 2 and 3 blocks (3 leaves
/// blocks of unequal size), and gives bit-identical weights on one thread and on two.
#[test]
fn row_blocks_equal_one_backward_pass_over_the_batch() {
    use burn::optim::AdamConfig;
    use offsafe::nn::{Mlp, block_grads};
    let dev = train_device();
    let (rows, d) = (32, 5);
    let net = Mlp::new(&[d, 16, 16, 1], &mut rng(), &dev);
    let x: Vec<f32> = (0..rows * d).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
    let y: Vec<f32> = (0..rows).map(|i| 3.0 + (i % 5) as f32).collect();
    let probe = tensor2(x.clone(), rows, d, &offsafe::nn::base_device());
    let train = |blocks: usize, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        pool.install(|| {
            let mut net = net.clone();
            let mut opt = AdamConfig::new().with_epsilon(1e-8).init();
            for _ in 0..3 {
                let grads = if blocks == 0 {
                    let loss = (net.forward(tensor2(x.clone(), rows, d, &dev)) - tensor2(y.clone(), rows, 1, &dev))
                        .powi_scalar(2)
                        .mean();
                    GradientsParams::from_grads(loss.backward(), &net)
                } else {
                    block_grads(&net, rows, blocks, |copy: &Mlp, start, len| {
                        let xs = tensor2(x[start * d..(start + len) * d].to_vec(), len, d, &dev);
                        let ys = tensor2(y[start..start + len].to_vec(), len, 1, &dev);
                        ((copy.forward(xs) - ys).powi_scalar(2).sum() / rows as f32, ())
                    })
                    .0
                };
                net = opt.step(1e-2, net, grads);
            }
            values(net.valid().forward(probe.clone()))
        })
    };
    let reference = train(0, 1);
    let start = values(net.valid().forward(probe.clone()));
    assert!(reference.iter().zip(&start).any(|(a, b)| (a - b).abs() > 1e-3), "three steps should move the net");
    for blocks in [1, 2, 3] {
        let one = train(blocks, 1);
        assert_eq!(one, train(blocks, 2), "{blocks} blocks: thread count changed the weights");
        for (p, q) in one.iter().zip(&reference) {
            assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "{blocks} blocks: {p} vs one pass {q}");
        }
    }
}
