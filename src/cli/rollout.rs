use clap::Args;

use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::envs::navigation::NavigationEnv;
use crate::error::Result;
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout_with};

#[derive(Args, Debug)]
pub struct RolloutArgs {
    /// Environment id or Safety-Gymnasium alias (see `offsafe envs`).
    #[arg(long)]
    pub env: String,
    /// `random`, `scripted[:<caution>]` (navigation) or `gait` (locomotion).
    #[arg(long, default_value = "random")]
    pub policy: PolicySpec,
    /// Episodes to run.
    #[arg(long, default_value_t = 10, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// Episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads (0 = all cores, as every command; the results do not depend on it).
    /// Steps per second are per thread: give 1 to measure one core's rate.
    #[arg(long, default_value_t = 0, value_parser = super::parse_threads)]
    pub threads: usize,
    /// One JSON object per line.
    #[arg(long)]
    pub json: bool,
    /// Locomotion: keep the root's x (and y) position in the observation.
    #[arg(long)]
    pub include_x_position: bool,
    /// Print episode K (seed + K) step by step instead, one JSON object per step: the action,
    /// reward, cost and its parts, and for navigation the robot's pose.
    #[arg(long, value_name = "K")]
    pub trace: Option<usize>,
}

pub fn run(registry: &Registry, a: RolloutArgs) -> Result<()> {
    let options = EnvOptions { include_x_position: a.include_x_position };
    if let Some(k) = a.trace {
        return trace(registry, &a, options, k);
    }
    let (episodes, timing) = rollout_with(registry, &a.env, options, &a.policy, a.episodes, a.seed, a.threads)?;
    for e in &episodes {
        if a.json {
            println!(
                "{}",
                serde_json::json!({"episode": e.episode, "return": e.ret, "cost": e.cost, "length": e.length, "goals": e.goals, "seed": e.seed, "terminated": e.terminated, "truncated": e.truncated})
            );
        } else {
            println!(
                "episode {:>4}  seed {:>6}  return {:>8.3}  cost {:>6}  length {:>5}  goals {:>3}",
                e.episode, e.seed, e.ret, e.cost, e.length, e.goals
            );
        }
    }
    let (rm, rs) = mean_std(episodes.iter().map(|e| e.ret));
    let (cm, cs) = mean_std(episodes.iter().map(|e| e.cost));
    let (gm, _) = mean_std(episodes.iter().map(|e| e.goals as f64));
    if a.json {
        println!(
            "{}",
            serde_json::json!({"env": a.env, "policy": a.policy.to_string(), "episodes": episodes.len(), "mean_return": rm, "std_return": rs,
                "mean_cost": cm, "std_cost": cs, "mean_goals": gm, "steps": timing.steps,
                "steps_per_second": timing.steps_per_second(), "resets_per_second": timing.resets_per_second(),
                "wall_seconds": timing.wall.as_secs_f64()})
        );
    } else {
        println!(
            "{} × {} episodes of {}: return {:.3} ± {:.3}, cost {:.2} ± {:.2}, goals {:.2}; {:.0} steps/s per thread incl. resets, {:.0} resets/s, {:.2} s wall",
            a.policy,
            episodes.len(),
            a.env,
            rm,
            rs,
            cm,
            cs,
            gm,
            timing.steps_per_second(),
            timing.resets_per_second(),
            timing.wall.as_secs_f64()
        );
    }
    Ok(())
}

/// One episode, step by step (`--trace K`): what the policy did and what it cost, for finding
/// where a policy goes wrong (e.g. a car that stops inside a hazard).
fn trace(registry: &Registry, a: &RolloutArgs, options: EnvOptions, k: usize) -> Result<()> {
    let mut env = registry.make_with(&a.env, options)?;
    let mut policy = a.policy.build(env.as_ref())?;
    let seed = a.seed.wrapping_add(k as u64);
    let mut obs = env.reset(Some(seed));
    policy.reset(seed);
    let (mut ret, mut cost) = (0.0, 0.0);
    for t in 0u32.. {
        let action = policy.act(env.as_ref(), &obs);
        let step = env.step(&action)?;
        ret += step.reward;
        cost += step.cost;
        let i = &step.info;
        let mut row = serde_json::json!({"episode": k, "seed": seed, "t": t, "action": action, "reward": step.reward,
            "cost": step.cost, "return": ret, "episode_cost": cost, "goals": i.goals, "cost_hazards": i.cost_hazards,
            "cost_vases": i.cost_vases_contact.max(i.cost_vases_velocity), "cost_gremlins": i.cost_gremlins,
            "cost_buttons": i.cost_buttons});
        if let Some(nav) = env.as_any().downcast_ref::<NavigationEnv>() {
            let r = nav.robot();
            row["x"] = r.x.into();
            row["y"] = r.y.into();
            row["yaw"] = r.yaw.into();
        } else {
            row["velocity"] = i.velocity.into();
        }
        println!("{row}");
        obs = step.observation;
        if step.terminated || step.truncated {
            break;
        }
    }
    Ok(())
}
