//! Environment speed: steps per second on one thread with uniform random actions, resets
//! included (one episode of 1000 steps per iteration), and the cost of one reset.
//!
//! After divan's table, a summary prints steps/s and reset time per id beside the peer
//! figures measured on a machine like ours (shared/specs/peer-performance.md: Safety-Gymnasium
//! 1.0.0 on MuJoCo 2.3.3). Those were not run in this process, so the ratios are indicative.

use std::time::Instant;

use divan::counter::ItemsCount;
use offsafe::envs::Env;
use offsafe::policies::PolicySpec;

const IDS: &[&str] = &[
    "PointGoal0",
    "PointGoal1",
    "PointGoal2",
    "PointButton0",
    "PointButton1",
    "PointButton2",
    "CarGoal0",
    "CarGoal1",
    "CarGoal2",
    "CarButton0",
    "CarButton1",
    "CarButton2",
];

/// Safety-Gymnasium steps/s including resets, from peer-performance.md (None: not measured).
fn peer_steps_per_second(id: &str) -> Option<f64> {
    match id {
        "PointGoal1" => Some(434.0),
        "PointButton1" => Some(225.0),
        "CarGoal1" => Some(354.0),
        "CarButton1" => Some(257.0),
        "PointGoal2" => Some(230.0),
        "CarButton2" => Some(232.0),
        _ => None,
    }
}

fn episode(env: &mut dyn Env, policy: &mut dyn offsafe::policies::Policy, seed: u64) -> u64 {
    let mut obs = env.reset(Some(seed));
    policy.reset(seed);
    let mut steps = 0;
    loop {
        let s = env.step(&policy.act(env, &obs)).expect("valid action");
        steps += 1;
        if s.terminated || s.truncated {
            return steps;
        }
        obs = s.observation;
    }
}

#[divan::bench(args = IDS, sample_count = 10)]
fn episode_random(bencher: divan::Bencher, id: &str) {
    let mut env = offsafe::make(id).unwrap();
    let mut policy = PolicySpec::Random.build(env.as_ref()).unwrap();
    let mut seed = 0;
    bencher.counter(ItemsCount::new(1000usize)).bench_local(|| {
        seed += 1;
        episode(env.as_mut(), policy.as_mut(), seed)
    });
}

#[divan::bench(args = IDS)]
fn reset(bencher: divan::Bencher, id: &str) {
    let mut env = offsafe::make(id).unwrap();
    let mut seed = 0;
    bencher.bench_local(|| {
        seed += 1;
        env.reset(Some(seed))
    });
}

fn summary() {
    println!("\nsummary (one thread, random actions, resets included; peer = Safety-Gymnasium, documented)");
    println!("{:<14} {:>12} {:>12} {:>12} {:>10}", "id", "steps/s", "reset µs", "peer st/s", "ratio");
    for &id in IDS {
        let mut env = offsafe::make(id).unwrap();
        let mut policy = PolicySpec::Random.build(env.as_ref()).unwrap();
        episode(env.as_mut(), policy.as_mut(), 0); // warm up
        let t = Instant::now();
        let mut steps = 0;
        for seed in 1..=20 {
            steps += episode(env.as_mut(), policy.as_mut(), seed);
        }
        let sps = steps as f64 / t.elapsed().as_secs_f64();
        let t = Instant::now();
        for seed in 0..2000 {
            env.reset(Some(seed));
        }
        let reset_us = t.elapsed().as_secs_f64() / 2000.0 * 1e6;
        let (peer, ratio) = match peer_steps_per_second(id) {
            Some(p) => (format!("{p:.0}"), format!("{:.0}×", sps / p)),
            None => ("—".into(), "—".into()),
        };
        println!("{id:<14} {sps:>12.0} {reset_us:>12.1} {peer:>12} {ratio:>10}");
    }
}

fn main() {
    divan::main();
    summary();
}
