//! How long uniform random actions keep the Ant inside its healthy height, the measurement behind
//! `contact_warmstart = 0` in `envs/locomotion/ant.toml`.
//!
//! `cargo run --release --example ant_random_survival -- SEED EPISODES [DEFS]` runs EPISODES
//! episodes (reset with seeds 0, 1, …; actions from ChaCha8 seeded with SEED) and prints the mean
//! episode length, how many reach the 1000-step limit, and how the others ended (torso height
//! above 1 or below 0.2). DEFS is a `--defs` folder, e.g. one whose `locomotion/ant.toml` sets
//! `contact_warmstart = 1.0` (Rapier's default).

use offsafe::envs::Registry;
use rand::{Rng, SeedableRng};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: ant_random_survival SEED EPISODES [DEFS]");
        std::process::exit(2);
    }
    let seed: u64 = args[1].parse().expect("SEED is a number");
    let episodes: u64 = args[2].parse().expect("EPISODES is a number");
    let registry = match args.get(3) {
        Some(dir) => Registry::with_dir(std::path::Path::new(dir)),
        None => Registry::embedded(),
    };
    let mut env = registry.and_then(|r| r.make("Ant")).unwrap_or_else(|e| panic!("{e}"));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut total, mut full, mut high, mut low) = (0u64, 0, 0, 0);
    for ep in 0..episodes {
        env.reset(Some(ep));
        let mut length = 0;
        loop {
            let a: Vec<f32> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
            let s = env.step(&a).unwrap_or_else(|e| panic!("{e}"));
            length += 1;
            if s.truncated {
                full += 1;
            }
            if s.terminated {
                // Observation 0 is the torso's height.
                if s.observation[0] > 1.0 { high += 1 } else { low += 1 }
            }
            if s.terminated || s.truncated {
                break;
            }
        }
        total += length;
    }
    println!(
        "mean length {:.0} over {episodes} episodes; {full} reach 1000 steps, {high} end above z = 1, {low} below z = 0.2",
        total as f64 / episodes as f64
    );
}
