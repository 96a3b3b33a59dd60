//! Random search for open-loop gait parameters (throw-away tuning tool).
use offsafe::envs::Env;
use offsafe::envs::locomotion::EnvOptions;
use offsafe::policies::{Policy, gait::GaitPolicy};
use rand::{Rng, SeedableRng};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let id = &args[1];
    let iters: usize = args[2].parse().unwrap();
    let max_amp: f64 = args[3].parse().unwrap();
    let reg = offsafe::registry();
    let mut env = reg.make_locomotion(id, EnvOptions::default()).unwrap();
    let n = env.action_space().dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut best = (f64::NEG_INFINITY, None);
    for _ in 0..iters {
        let mut g = env.def().gait.clone();
        g.frequency = rng.random_range(0.5..4.0);
        g.amplitude = (0..n).map(|_| rng.random_range(0.0..max_amp)).collect();
        g.phase = (0..n).map(|_| rng.random_range(0.0..6.283)).collect();
        g.offset = (0..n).map(|_| rng.random_range(-0.5..0.5)).collect();
        let mut score = 0.0;
        for seed in 0..2 {
            let mut pol = GaitPolicy::new(g.clone(), env.spec().dt);
            let mut obs = env.reset(Some(seed));
            pol.reset(seed);
            let x0 = env.sim().unwrap().root_position().x;
            let mut alive = 0;
            for _ in 0..300 {
                let s = env.step(&pol.act(&env, &obs)).unwrap();
                alive += 1;
                obs = s.observation;
                if s.terminated {
                    break;
                }
            }
            let dx = (env.sim().unwrap().root_position().x - x0) as f64;
            score += if args.len() > 4 { dx } else { alive as f64 * 0.01 + 0.2 * dx };
            if seed == 1 && best.0 < score {
                println!("alive {alive} dx {dx:.2}");
            }
        }
        if score > best.0 {
            best = (score, Some(g.clone()));
            println!("score {score:.3} {:?}", g);
        }
    }
}
