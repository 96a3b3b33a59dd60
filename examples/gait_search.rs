//! How the `[gait]` sections of `envs/locomotion/*.toml` were found: random search over the
//! frequency, per-joint amplitudes, phases and offsets of the open-loop sine gait.
//!
//! `cargo run --release --example gait_search -- HalfCheetah 150 1.0 dx` scores candidates by
//! forward distance in 300 steps (seeds 0 and 1); with `return` instead of `dx`, by the return of
//! whole episodes (seeds 0 and 1; used for Ant, whose control cost outweighs a short sprint);
//! without the 4th argument the score is time upright plus a little distance (used for Hopper and
//! Walker2d). Prints each new best.

use offsafe::envs::Env;
use offsafe::envs::locomotion::EnvOptions;
use offsafe::policies::{Policy, gait::GaitPolicy};
use rand::{Rng, SeedableRng};

/// What a candidate gait is scored by.
#[derive(Clone, Copy, PartialEq)]
enum Score {
    /// Time upright plus a little distance, in 300 steps.
    Upright,
    /// Forward distance in 300 steps.
    Distance,
    /// Return of whole episodes.
    Return,
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        eprintln!("usage: gait_search ID ITERATIONS MAX_AMPLITUDE [dx|return]");
        std::process::exit(2);
    }
    let id = &args[1];
    let score_by = match args.get(4).map(String::as_str) {
        None => Score::Upright,
        Some("dx") => Score::Distance,
        Some("return") => Score::Return,
        Some(other) => {
            eprintln!("error: unknown score `{other}`; expected `dx`, `return`, or nothing (time upright)");
            std::process::exit(2);
        }
    };
    let iterations: usize = args[2].parse().expect("ITERATIONS is a number");
    let max_amplitude: f64 = args[3].parse().expect("MAX_AMPLITUDE is a number");
    let mut env = match offsafe::registry().make_locomotion(id, EnvOptions::default()) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let n = env.action_space().dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut best = f64::NEG_INFINITY;
    for _ in 0..iterations {
        let mut g = env.def().gait.clone();
        g.frequency = rng.random_range(0.5..4.0);
        g.amplitude = (0..n).map(|_| rng.random_range(0.0..max_amplitude)).collect();
        g.phase = (0..n).map(|_| rng.random_range(0.0..std::f64::consts::TAU)).collect();
        g.offset = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let mut score = 0.0;
        for seed in 0..2 {
            let mut policy = GaitPolicy::new(g.clone(), env.spec().dt);
            let mut obs = env.reset(Some(seed));
            policy.reset(seed);
            let x0 = env.sim().expect("reset").root_position().x;
            let (mut alive, mut episode_return) = (0, 0.0);
            let horizon = if score_by == Score::Return { env.spec().max_episode_steps } else { 300 };
            for _ in 0..horizon {
                let s = env.step(&policy.act(&env, &obs)).expect("valid action");
                alive += 1;
                episode_return += s.reward;
                obs = s.observation;
                if s.terminated || s.truncated {
                    break;
                }
            }
            let dx = (env.sim().expect("reset").root_position().x - x0) as f64;
            score += match score_by {
                Score::Return => episode_return,
                Score::Distance => dx,
                Score::Upright => alive as f64 * 0.01 + 0.2 * dx,
            };
        }
        if score > best {
            best = score;
            println!("score {score:.3} {g:?}");
        }
    }
}
