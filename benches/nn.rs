//! Update rates of the network layer, one and two threads, beside PyTorch 2.15 CPU figures from
//! shared/specs/peer-performance.md (one thread: Q-net 310 updates/s, CQL 5.6 updates/s).
//!
//! - Q-net: 62→256→256→256→1, batch 256, MSE to random targets, Adam; as one graph, or with
//!   the batch in two row blocks side by side (`block_grads`, data parallelism).
//! - SAC: a full SAC update (twin 2×256 critics, tanh-Gaussian actor, temperature, Polyak), obs 60, act 2;
//!   with `concurrent_actor` the actor steps beside the critics.
//! - Twin critics, SAC-sized (2×256, 256 rows) and CQL-sized (3×256 over 256 × 31 state-action
//!   rows: 1 data + 30 sampled actions per state, the bulk of a CQL update): forward, backward and
//!   Adam as one graph, or side by side (`EnsembleAdam`: each member on its own rayon task).

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Tensor;
use offsafe::algorithms::replay::Batch;
use offsafe::algorithms::sac::{Sac, SacConfig};
use offsafe::nn::{EnsembleAdam, Mlp, QEnsemble, block_grads, member_mse, tensor2, train_device};
use rand::{Rng, SeedableRng};

fn random(n: usize, rng: &mut impl Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

fn rate(mut f: impl FnMut(), min_secs: f64) -> f64 {
    f(); // warm up
    let t = Instant::now();
    let mut n = 0;
    while t.elapsed().as_secs_f64() < min_secs {
        f();
        n += 1;
    }
    n as f64 / t.elapsed().as_secs_f64()
}

/// `blocks` = 1: one forward/backward over the batch; more: `block_grads` (row blocks side by
/// side, their gradients summed).
fn qnet_update(blocks: usize) -> impl FnMut() {
    let dev = train_device();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut net = Mlp::new(&[62, 256, 256, 256, 1], &mut rng, &dev);
    let mut opt = AdamConfig::new().init();
    let batches: Vec<(Vec<f32>, Vec<f32>)> =
        (0..16).map(|_| (random(256 * 62, &mut rng), random(256, &mut rng))).collect();
    let mut k = 0;
    move || {
        let (x, y) = &batches[k % 16];
        k += 1;
        let grads = if blocks == 1 {
            let loss = (net.forward(tensor2(x.clone(), 256, 62, &dev)) - tensor2(y.clone(), 256, 1, &dev))
                .powi_scalar(2)
                .mean();
            GradientsParams::from_grads(loss.backward(), &net)
        } else {
            block_grads(&net, 256, blocks, |copy: &Mlp, start, len| {
                let xs = tensor2(x[start * 62..(start + len) * 62].to_vec(), len, 62, &dev);
                let ys = tensor2(y[start..start + len].to_vec(), len, 1, &dev);
                ((copy.forward(xs) - ys).powi_scalar(2).sum() / 256.0, ())
            })
            .0
        };
        net = opt.step(3e-4, net.clone(), grads);
    }
}

/// Twin critics over `rows` state-action rows regressing on random targets: one graph and one
/// Adam over both (the way a single loss trains an ensemble), or `EnsembleAdam` (each member its
/// own loss, backward and step, side by side).
fn twin_critic_update(rows: usize, hidden: &'static [usize], side_by_side: bool) -> impl FnMut() {
    let dev = train_device();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut q = Some(QEnsemble::new(2, 60, 2, hidden, &mut rng, &dev));
    let mut opt = AdamConfig::new().init();
    let mut members = EnsembleAdam::new();
    let (obs, act, y) = (random(rows * 60, &mut rng), random(rows * 2, &mut rng), random(rows, &mut rng));
    move || {
        let critic = q.take().expect("critic");
        let (o, a) = (tensor2(obs.clone(), rows, 60, &dev), tensor2(act.clone(), rows, 2, &dev));
        let target = tensor2(y.clone(), rows, 1, &dev);
        q = Some(if side_by_side {
            let x = Tensor::cat(vec![o, a], 1);
            members.step(3e-4, critic, None, member_mse(&x, &target, 1.0)).0
        } else {
            let qs = critic.forward(o, a);
            let loss =
                qs.into_iter().map(|v| (v - target.clone()).powi_scalar(2).mean()).reduce(|a, b| a + b).expect("twin");
            let grads = GradientsParams::from_grads(loss.backward(), &critic);
            opt.step(3e-4, critic, grads)
        });
    }
}

fn sac_update(concurrent_actor: bool) -> impl FnMut() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let mut agent = Sac::new(60, 2, SacConfig { concurrent_actor, ..SacConfig::default() }, 0);
    let n = 256;
    let batch = Batch {
        n,
        obs: random(n * 60, &mut rng),
        act: random(n * 2, &mut rng),
        rew: random(n, &mut rng),
        cost: vec![0.0; n],
        next_obs: random(n * 60, &mut rng),
        terminal: vec![0.0; n],
    };
    move || {
        agent.update(&batch);
    }
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let secs = std::env::var("OFFSAFE_BENCH_SECS").ok().and_then(|v| v.parse().ok()).unwrap_or(3.0);
    println!(
        "{:<30} {:>12} {:>12} {:>10} {:>16}",
        "update", "1 thread/s", "2 threads/s", "2t / 1t", "PyTorch 1 thread"
    );
    type Case = (&'static str, fn() -> Box<dyn FnMut()>, &'static str);
    let cases: [Case; 8] = [
        ("Q-net 62→256³→1, batch 256", || Box::new(qnet_update(1)), "310"),
        ("Q-net, 2 row blocks", || Box::new(qnet_update(2)), "310"),
        ("SAC update (obs 60, act 2)", || Box::new(sac_update(false)), "—"),
        ("SAC update, concurrent actor", || Box::new(sac_update(true)), "—"),
        ("SAC twin critic, one graph", || Box::new(twin_critic_update(256, &[256, 256], false)), "—"),
        ("SAC twin critic, side by side", || Box::new(twin_critic_update(256, &[256, 256], true)), "—"),
        (
            "CQL twin critic, one graph",
            || Box::new(twin_critic_update(256 * 31, &[256, 256, 256], false)),
            "5.6 (full CQL)",
        ),
        (
            "CQL twin critic, side by side",
            || Box::new(twin_critic_update(256 * 31, &[256, 256, 256], true)),
            "5.6 (full CQL)",
        ),
    ];
    // `cargo bench --bench nn -- Q-net` runs the cases whose name contains "Q-net".
    let filter = std::env::args().skip(1).find(|a| !a.starts_with("--"));
    let mut one_graph_1t = 0.0;
    for (name, make, torch) in cases {
        if filter.as_ref().is_some_and(|f| !name.contains(f.as_str())) {
            continue;
        }
        let mut r = Vec::new();
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            r.push(pool.install(|| {
                let f = make();
                rate(f, secs)
            }));
        }
        println!("{name:<30} {:>12.1} {:>12.1} {:>9.2}× {:>16}", r[0], r[1], r[1] / r[0], torch);
        // The gain that counts: side by side on two threads against one graph on one.
        if name.ends_with("one graph") || name.starts_with("SAC update (") || name.ends_with("batch 256") {
            one_graph_1t = r[0];
        } else if name.ends_with("side by side") || name.ends_with("row blocks") {
            println!("{:<30} {:>38.2}×", "  side by side 2t / one graph 1t", r[1] / one_graph_1t);
        } else if name.ends_with("concurrent actor") {
            println!("{:<30} {:>38.2}×", "  concurrent 2t / default 1t", r[1] / one_graph_1t);
        }
    }
}
