use offsafe::envs::Env;
use offsafe::envs::locomotion::EnvOptions;
use rand::{Rng, SeedableRng};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let reg = offsafe::registry();
    let mut env = reg.make_locomotion(&args[1], EnvOptions::default()).unwrap();
    let mode = args.get(2).cloned().unwrap_or("zero".into());
    env.reset(Some(0));
    let n = env.action_space().dim();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for t in 0..1000 {
        let a: Vec<f32> = match mode.as_str() {
            "zero" => vec![0.0; n],
            _ => (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        };
        let s = env.step(&a).unwrap();
        let (q, v) = env.sim().unwrap().state();
        if t % 50 == 0 || s.terminated {
            println!(
                "t {t} r {:.3} term {} q {:?} v0 {:.2}",
                s.reward,
                s.terminated,
                q.iter().take(6).map(|x| format!("{x:.3}")).collect::<Vec<_>>(),
                v[0]
            );
        }
        if s.terminated {
            break;
        }
    }
}
