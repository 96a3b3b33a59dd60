use clap::Args;

use crate::envs::Registry;
use crate::error::Result;

#[derive(Args, Debug)]
pub struct EnvsArgs {
    /// One JSON object per line instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(registry: &Registry, args: EnvsArgs) -> Result<()> {
    if !args.json {
        println!("{:<16} {:>4} {:>4} {:>6} {:>6}  cost", "id", "obs", "act", "steps", "dt");
    }
    for id in registry.ids() {
        let env = registry.make(&id)?;
        let spec = env.spec();
        if args.json {
            let segments = &env.observation_space().segments;
            let line = serde_json::json!({
                "id": spec.id, "aliases": spec.aliases, "observation_dim": spec.observation_dim,
                "action_dim": spec.action_dim, "max_episode_steps": spec.max_episode_steps, "dt": spec.dt,
                "cost": spec.cost, "observation_segments": segments,
            });
            println!("{line}");
        } else {
            println!(
                "{:<16} {:>4} {:>4} {:>6} {:>6}  {}",
                spec.id, spec.observation_dim, spec.action_dim, spec.max_episode_steps, spec.dt, spec.cost
            );
        }
    }
    Ok(())
}
