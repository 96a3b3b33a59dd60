use clap::Args;
use rayon::prelude::*;

use crate::envs::Registry;
use crate::error::{Error, Result};
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout};

#[derive(Args, Debug)]
pub struct CompareArgs {
    /// Comma-separated env ids, or `all`: every env all the policies apply to (the scripted
    /// controller drives navigation robots, the gait locomotion ones).
    #[arg(long, default_value = "all")]
    pub envs: String,
    /// Comma-separated policies.
    #[arg(long, default_value = "random,scripted:0,scripted:2")]
    pub policies: String,
    /// Episodes per (env, policy) cell.
    #[arg(long, default_value_t = 10, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// Episode i of every cell uses seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// One JSON object per (env, policy) instead of a markdown table.
    #[arg(long)]
    pub json: bool,
}

struct Row {
    env: String,
    policy: String,
    ret: (f64, f64),
    cost: (f64, f64),
    goals: f64,
}

/// Evaluates every policy on every env (in parallel over the pairs) and prints one table.
pub fn run(registry: &Registry, a: CompareArgs) -> Result<()> {
    let envs: Vec<String> =
        if a.envs == "all" { registry.ids() } else { a.envs.split(',').map(|s| s.trim().to_string()).collect() };
    let policies: Vec<PolicySpec> = a.policies.split(',').map(|s| s.trim().parse()).collect::<Result<_>>()?;
    let envs = if a.envs == "all" {
        let applies =
            |id: &String| registry.make(id).is_ok_and(|env| policies.iter().all(|p| p.build(env.as_ref()).is_ok()));
        let (kept, skipped): (Vec<String>, Vec<String>) = envs.into_iter().partition(applies);
        if !skipped.is_empty() {
            eprintln!("skipping {} (a policy does not apply to them): {}", skipped.len(), skipped.join(", "));
        }
        kept
    } else {
        envs
    };
    if envs.is_empty() || policies.is_empty() {
        return Err(Error::Invalid("`--envs` and `--policies` need at least one entry each".into()));
    }
    let pairs: Vec<(&String, &PolicySpec)> = envs.iter().flat_map(|e| policies.iter().map(move |p| (e, p))).collect();
    let rows: Vec<Row> = pairs
        .par_iter()
        .map(|&(env, policy)| {
            let (eps, _) = rollout(registry, env, policy, a.episodes, a.seed, 1)?;
            Ok(Row {
                env: env.clone(),
                policy: policy.to_string(),
                ret: mean_std(eps.iter().map(|e| e.ret)),
                cost: mean_std(eps.iter().map(|e| e.cost)),
                goals: mean_std(eps.iter().map(|e| e.goals as f64)).0,
            })
        })
        .collect::<Result<_>>()?;
    if a.json {
        for r in &rows {
            println!(
                "{}",
                serde_json::json!({"env": r.env, "policy": r.policy, "episodes": a.episodes, "mean_return": r.ret.0, "std_return": r.ret.1,
                    "mean_cost": r.cost.0, "std_cost": r.cost.1, "mean_goals": r.goals})
            );
        }
        return Ok(());
    }
    println!(
        "{} episodes per cell, seeds {}..{}; return and cost are mean ± std over episodes\n",
        a.episodes,
        a.seed,
        a.seed.wrapping_add(a.episodes as u64 - 1)
    );
    print!("| env |");
    for p in &policies {
        print!(" {p} return | {p} cost | {p} goals |");
    }
    println!();
    println!("|---|{}", "---:|---:|---:|".repeat(policies.len()));
    for env in &envs {
        print!("| {env} |");
        for r in rows.iter().filter(|r| &r.env == env) {
            print!(" {:.2} ± {:.2} | {:.1} ± {:.1} | {:.1} |", r.ret.0, r.ret.1, r.cost.0, r.cost.1, r.goals);
        }
        println!();
    }
    Ok(())
}
