//! Where one stage of the pipeline needs a later one: a `replay` recipe's behaviour is an online
//! training run, so collecting it joins the dataset layer with the algorithms. Everything that
//! collects (the CLI, benches, tests) comes through here; `datasets` does not import
//! `algorithms`.

use crate::algorithms::sac::{self, OnlineConfig, Recorder};
use crate::datasets::collect::{self, Collection};
use crate::datasets::recipe::Recipe;
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::Result;

/// Collects any recipe: fixed behaviours on `threads` threads (the bytes do not depend on it),
/// or a replay recipe's training run (D4RL's `medium-replay`: SAC trained from the recipe's
/// seed, every episode it collected kept in order; training is deterministic, so the same recipe
/// gives the same file).
pub fn collect(registry: &Registry, recipe: &Recipe, threads: usize, progress: bool) -> Result<Collection> {
    let Some(r) = &recipe.replay else { return collect::collect(registry, recipe, threads, progress) };
    let options = EnvOptions { include_x_position: recipe.include_x_position };
    let cfg = OnlineConfig::read(r.config.as_deref().map(std::path::Path::new))?;
    let make = || registry.make_with(&recipe.env, options);
    let probe = make()?;
    let env_id = probe.spec().id.clone();
    let max_steps = recipe.trajectories as u64 * probe.spec().max_episode_steps as u64;
    let mut rec = Recorder { max_episodes: recipe.trajectories, until_return: r.until_return, episodes: Vec::new() };
    let report = sac::train_recorded(&make, cfg, max_steps, recipe.seed, progress, &env_id, &mut rec)?;
    let last = report.curve.last().map_or("—".into(), |c| format!("{:.1} at step {}", c.eval_return, c.step));
    let behavior = format!("sac training run from step 0 (seed {}), last evaluation {last}", recipe.seed);
    collect::replay_collection(registry, recipe, rec.episodes, behavior)
}
