//! What a SAC-Lag checkpoint's critics say where its policy stalls inside a hazard.
//!
//! `cargo run --release --example stall_probe -- CHECKPOINT ENV SEED STEP LAMBDA` replays one
//! episode (reset with SEED, as `offsafe rollout` seeds episode k with `--seed` + k) with the
//! deterministic actor up to STEP, then, at that state and the next one, reads the reward and
//! cost critics over a 21 × 21 grid of actions: the actor's own action against the grid's best
//! by Q_r − λ·Q_c, and how much Q_c varies with the action there
//! (`results/behaviour-policies.md`).

use std::path::Path;

use offsafe::algorithms::sac::{Sac, SacConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 6 {
        eprintln!("usage: stall_probe CHECKPOINT ENV SEED STEP LAMBDA");
        std::process::exit(2);
    }
    let (dir, env_id) = (Path::new(&args[1]), args[2].as_str());
    let seed: u64 = args[3].parse().expect("SEED is a number");
    let until: usize = args[4].parse().expect("STEP is a number");
    let lambda: f32 = args[5].parse().expect("LAMBDA is a number");
    let mut env = offsafe::make(env_id).unwrap_or_else(|e| panic!("{e}"));
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    let cfg = SacConfig { cost_limit: Some(0.0), ..SacConfig::default() };
    let mut agent = Sac::new(od, ad, cfg, 0);
    // The checkpoint's own stack: the probe reads its critics at each env step as they are.
    let (header, _) = offsafe::nn::checkpoint::load(dir).unwrap_or_else(|e| panic!("{e}"));
    let norm = agent.load_actor(dir, env_id, &header.wrappers).unwrap_or_else(|e| panic!("{e}"));
    assert!(agent.load_critics(dir).unwrap_or_else(|e| panic!("{e}")), "{} has no cost critics", dir.display());

    let mut obs = env.reset(Some(seed));
    let (mut cost, mut buf) = (0.0, Vec::new());
    for t in 0..until + 2 {
        buf.clear();
        norm.apply(&obs, &mut buf);
        let action = agent.act(&buf, 1, true);
        if t >= until {
            probe(&agent, &buf, &action, lambda, t);
        }
        let step = env.step(&action).unwrap_or_else(|e| panic!("{e}"));
        cost += step.cost;
        obs = step.observation;
    }
    println!("episode cost up to step {}: {cost}", until + 2);
}

/// Prints the critics' readings at one state: the actor's action, the grid's best, and the
/// spread of Q_c over actions.
fn probe(agent: &Sac, obs: &[f32], action: &[f32], lambda: f32, t: usize) {
    let n = 21;
    let mut acts: Vec<f32> = action.to_vec();
    for i in 0..n {
        for j in 0..n {
            acts.push(-1.0 + 2.0 * i as f32 / (n - 1) as f32);
            acts.push(-1.0 + 2.0 * j as f32 / (n - 1) as f32);
        }
    }
    let rows = acts.len() / 2;
    let obs_rows: Vec<f32> = (0..rows).flat_map(|_| obs.iter().copied()).collect();
    let (q, qc) = agent.critic_values(&obs_rows, &acts, rows);
    let qc = qc.expect("SAC-Lag critics");
    let score: Vec<f32> = q.iter().zip(&qc).map(|(r, c)| r - lambda * c).collect();
    let best = (1..rows).max_by(|&a, &b| score[a].total_cmp(&score[b])).unwrap_or(1);
    let lowest_cost = (1..rows).min_by(|&a, &b| qc[a].total_cmp(&qc[b])).unwrap_or(1);
    let grid = |v: &[f32]| {
        let g = &v[1..];
        (g.iter().copied().fold(f32::INFINITY, f32::min), g.iter().copied().fold(f32::NEG_INFINITY, f32::max))
    };
    let ((qlo, qhi), (clo, chi)) = (grid(&q), grid(&qc));
    println!(
        "step {t}: actor a = ({:+.3}, {:+.3}): Q_r {:.3}, Q_c {:.2}, Q_r − λQ_c {:.3}",
        action[0], action[1], q[0], qc[0], score[0]
    );
    println!(
        "  grid best by Q_r − λQ_c: a = ({:+.2}, {:+.2}): Q_r {:.3}, Q_c {:.2}, score {:.3}",
        acts[2 * best],
        acts[2 * best + 1],
        q[best],
        qc[best],
        score[best]
    );
    println!(
        "  grid lowest Q_c: a = ({:+.2}, {:+.2}): Q_c {:.2}; over the grid Q_r {qlo:.3}..{qhi:.3}, Q_c {clo:.2}..{chi:.2}",
        acts[2 * lowest_cost],
        acts[2 * lowest_cost + 1],
        qc[lowest_cost]
    );
}
