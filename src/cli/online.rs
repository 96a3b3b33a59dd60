use clap::{Args, ValueEnum};

use crate::algorithms::sac::{self, OnlineConfig};
use crate::envs::Registry;
use crate::error::{Error, Result};
use crate::runs::{self, Identity};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum OnlineAlgo {
    Sac,
    SacLag,
}

#[derive(Args, Debug)]
pub struct OnlineArgs {
    /// `sac`, or `sac-lag` (SAC-Lagrangian: needs --cost-limit).
    #[arg(long, value_enum)]
    pub algo: OnlineAlgo,
    /// Environment id or Safety-Gymnasium alias (see `offsafe envs`).
    #[arg(long)]
    pub env: String,
    #[command(flatten)]
    pub run: super::RunArgs,
}

pub fn run(registry: &Registry, a: OnlineArgs) -> Result<()> {
    let mut run = OnlineConfig::read(a.run.config.as_deref())?;
    let cfg = &mut run.sac;
    match (a.algo, a.run.cost_limit.or(cfg.cost_limit)) {
        (OnlineAlgo::SacLag, None) => {
            return Err(Error::Invalid("--algo sac-lag needs --cost-limit C (the episode cost limit)".into()));
        }
        (OnlineAlgo::SacLag, Some(c)) => cfg.cost_limit = Some(c),
        (OnlineAlgo::Sac, _) => cfg.cost_limit = None,
    }
    let env_id = registry.make(&a.env)?.spec().id.clone();
    let make = || registry.make(&a.env);
    let mut id = Identity::new("online", a.run.seed, a.run.steps);
    id.put("algo", a.algo.to_possible_value().map_or_else(String::new, |v| v.get_name().to_string()));
    id.put("env", &env_id);
    id.put_config(a.run.config.as_deref())?;
    id.put("cost_limit", run.sac.cost_limit.map_or_else(|| "none".to_string(), |k| k.to_string()));
    if let Some(said) = runs::begin(&a.run.out, &id, a.run.force)? {
        eprintln!("{said}");
    }
    let t = std::time::Instant::now();
    let report = sac::train(&make, run, a.run.steps, a.run.seed, Some(&a.run.out), true, &env_id)?;
    let mut result = std::collections::BTreeMap::from([("seconds".to_string(), t.elapsed().as_secs_f64())]);
    if let Some(r) = report.curve.last() {
        result.insert("eval_return".into(), r.eval_return);
        result.insert("eval_cost".into(), r.eval_cost);
    }
    runs::finish(&a.run.out, &id, result)?;
    if let Some(r) = report.curve.last() {
        println!(
            "{} steps of {:?} on {env_id} in {:.0} s: eval return {:.2}, cost {:.2} (α {:.3}, λ {:.3}); wrote {}",
            a.run.steps,
            a.algo,
            t.elapsed().as_secs_f64(),
            r.eval_return,
            r.eval_cost,
            r.alpha,
            r.lambda,
            a.run.out.display()
        );
    }
    Ok(())
}
