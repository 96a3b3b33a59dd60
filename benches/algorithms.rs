//! Updates per second of every offline algorithm with its spec-default hyperparameters, one and
//! two threads, beside PyTorch's CPU figure for a CORL-sized CQL update (5.6 updates/s on one
//! thread, shared/specs/peer-performance.md). Offline RL rows use HalfCheetah's sizes (obs 17,
//! act 6); safe rows PointGoal1's (obs 60, act 2), on random data of 20 episodes × 500 steps.

use std::time::Instant;

// The binary's allocator, so updates are timed as `offsafe train` runs them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use offsafe::algorithms::bc::{Bc, BcConfig};
use offsafe::algorithms::bcq::{Bcq, BcqConfig};
use offsafe::algorithms::bcq_lag::{BcqLag, BcqLagConfig};
use offsafe::algorithms::bear::{Bear, BearConfig};
use offsafe::algorithms::bear_lag::{BearLag, BearLagConfig};
use offsafe::algorithms::c_crr::{CCrr, CCrrConfig};
use offsafe::algorithms::coptidice::{CoptiDice, CoptiDiceConfig};
use offsafe::algorithms::cpq::{Cpq, CpqConfig};
use offsafe::algorithms::cpql::{Cpql, CpqlConfig};
use offsafe::algorithms::cql::{Cql, CqlConfig};
use offsafe::algorithms::iql::{Iql, IqlConfig};
use offsafe::algorithms::offline::{Budget, OfflineAlgorithm, OfflineData};
use offsafe::algorithms::td3_bc::{Td3Bc, Td3BcConfig};
use offsafe::algorithms::voce::{Voce, VoceConfig};
use offsafe::datasets::Flat;
use rand::{Rng, SeedableRng};

fn random_flat(od: usize, ad: usize) -> Flat {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let (eps, len) = (20, 500);
    let n = eps * len;
    let mut v = |k: usize| -> Vec<f32> { (0..k).map(|_| rng.random_range(-1.0..1.0)).collect() };
    Flat {
        observation_dim: od,
        action_dim: ad,
        observations: v(n * od),
        next_observations: v(n * od),
        actions: v(n * ad),
        rewards: v(n),
        costs: v(n).into_iter().map(|c| (c > 0.8) as u8 as f32).collect(),
        terminals: vec![0; n],
        timeouts: (0..n).map(|i| (i % len == len - 1) as u8).collect(),
        episode_starts: (0..eps).map(|e| e * len).collect(),
    }
}

fn rate(algo: &mut dyn OfflineAlgorithm, data: &OfflineData, min_secs: f64) -> f64 {
    algo.update(data); // warm up
    let t = Instant::now();
    let mut n = 0;
    while t.elapsed().as_secs_f64() < min_secs || n < 2 {
        algo.update(data);
        n += 1;
    }
    n as f64 / t.elapsed().as_secs_f64()
}

type Make = fn(&OfflineData) -> Box<dyn OfflineAlgorithm>;

fn main() {
    offsafe::alloc::keep_freed_pages();
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let secs = std::env::var("OFFSAFE_BENCH_SECS").ok().and_then(|v| v.parse().ok()).unwrap_or(3.0);
    let cases: [(&str, bool, Make); 15] = [
        ("BC", false, |d| Box::new(Bc::new(d, BcConfig::default(), 0, None))),
        ("BC, 2 row blocks", false, |d| {
            Box::new(Bc::new(d, BcConfig { row_blocks: 2, ..BcConfig::default() }, 0, None))
        }),
        ("TD3+BC", false, |d| Box::new(Td3Bc::new(d, Td3BcConfig::default(), 0))),
        ("CQL (CORL sizes)", false, |d| Box::new(Cql::new(d, CqlConfig::default(), 0))),
        ("CPQL (n = 5)", false, |d| Box::new(Cpql::new(d, CpqlConfig::default(), 0))),
        ("IQL", false, |d| Box::new(Iql::new(d, IqlConfig::default(), 0, 1_000_000))),
        ("BCQ", false, |d| Box::new(Bcq::new(d, BcqConfig::default(), 0))),
        ("BEAR", false, |d| Box::new(Bear::new(d, BearConfig::default(), 0))),
        ("BC-Safe", true, |d| Box::new(Bc::new(d, BcConfig::default(), 0, None))),
        ("BCQ-Lag", true, |d| Box::new(BcqLag::new(d, BcqLagConfig::default(), 0, Budget::new(20.0, 0.99, 500)))),
        ("BEAR-Lag", true, |d| Box::new(BearLag::new(d, BearLagConfig::default(), 0, Budget::new(20.0, 0.99, 500)))),
        ("CPQ", true, |d| Box::new(Cpq::new(d, CpqConfig::default(), 0, Budget::new(20.0, 0.99, 500)))),
        ("COptiDICE", true, |d| {
            Box::new(CoptiDice::new(d, CoptiDiceConfig::default(), 0, Budget::new(20.0, 0.99, 500)))
        }),
        ("C-CRR", true, |d| Box::new(CCrr::new(d, CCrrConfig::default(), 0, Budget::new(20.0, 0.99, 500)))),
        ("VOCE", true, |d| Box::new(Voce::new(d, VoceConfig::default(), 0, Budget::new(20.0, 0.99, 500)))),
    ];
    let loco = OfflineData::new(&random_flat(17, 6), true);
    let nav = OfflineData::new(&random_flat(60, 2), false);
    println!(
        "{:<20} {:>12} {:>12} {:>9} {:>22}",
        "algorithm", "1 thread/s", "2 threads/s", "2t / 1t", "PyTorch CQL 1 thread"
    );
    // `cargo bench --bench algorithms -- BC` runs the cases whose name contains "BC".
    let filter = std::env::args().skip(1).find(|a| !a.starts_with("--"));
    for (name, safe, make) in cases {
        if filter.as_ref().is_some_and(|f| !name.contains(f.as_str())) {
            continue;
        }
        let data = if safe { &nav } else { &loco };
        let mut r = Vec::new();
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            r.push(pool.install(|| rate(make(data).as_mut(), data, secs)));
        }
        println!("{name:<20} {:>12.1} {:>12.1} {:>8.2}× {:>22}", r[0], r[1], r[1] / r[0], "5.6");
    }
}
