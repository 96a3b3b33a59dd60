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
    "HalfCheetah",
    "Hopper",
    "Walker2d",
    "Ant",
    "Swimmer",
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

/// Peer steps/s including resets, from peer-performance.md (None: not measured): Safety-Gymnasium
/// for navigation, gymnasium v5 on MuJoCo for locomotion.
fn peer_steps_per_second(id: &str) -> Option<f64> {
    match id {
        "HalfCheetah" => Some(26_085.0),
        "Hopper" => Some(9_640.0),
        "Walker2d" => Some(8_898.0),
        "Ant" => Some(4_328.0),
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
    println!(
        "\nsummary (one thread, random actions, resets included; peer = Safety-Gymnasium or gymnasium-MuJoCo, documented)"
    );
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
            Some(p) => (format!("{p:.0}"), format!("{:.2}×", sps / p)),
            None => ("—".into(), "—".into()),
        };
        println!("{id:<14} {sps:>12.0} {reset_us:>12.1} {peer:>12} {ratio:>10}");
    }
}

/// Locomotion as shipped against the same robot at MuJoCo's own timestep and frame skip with
/// Rapier's default 4 solver iterations, both run here, in this process.
fn locomotion_baseline() {
    println!("\nlocomotion: shipped settings vs MuJoCo timestep × frame skip with 4 solver iterations (same process)");
    println!("{:<12} {:>12} {:>12} {:>8}", "id", "shipped/s", "baseline/s", "ratio");
    let mujoco = [
        ("HalfCheetah", 0.01, 5),
        ("Hopper", 0.002, 4),
        ("Walker2d", 0.002, 4),
        ("Ant", 0.01, 5),
        ("Swimmer", 0.01, 4),
    ];
    for (id, dt, skip) in mujoco {
        let shipped = offsafe::registry().clone();
        let mut baseline = shipped.clone();
        for d in baseline.locomotion.iter_mut().filter(|d| d.name == id) {
            d.timestep = dt;
            d.frame_skip = skip;
            d.solver_iterations = Some(4);
        }
        let rate = |reg: &offsafe::envs::Registry| {
            let mut env = reg.make(id).unwrap();
            let mut policy = PolicySpec::Random.build(env.as_ref()).unwrap();
            let t = Instant::now();
            let mut steps = 0;
            let mut seed = 0;
            while steps < 10_000 {
                steps += episode(env.as_mut(), policy.as_mut(), seed);
                seed += 1;
            }
            steps as f64 / t.elapsed().as_secs_f64()
        };
        let (a, b) = (rate(&shipped), rate(&baseline));
        println!("{id:<12} {a:>12.0} {b:>12.0} {:>7.2}×", a / b);
    }
}

fn main() {
    divan::main();
    summary();
    locomotion_baseline();
}
