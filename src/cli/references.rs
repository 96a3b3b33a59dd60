//! `offsafe references`: measures the reference returns that normalize scores and writes
//! `datasets/reference_scores.toml`, so the table is generated from runs, never typed.
//!
//! Per env: the uniform random policy and the expert — the zoo's `expert` level where the zoo
//! has one, else the scripted goal-seeking controller at caution 0 (navigation) or the open-loop
//! gait (locomotion) — each over the same fresh episodes, seeds `first_seed`, `first_seed + 1`, …
//! (disjoint from the seeds of collection, zoo selection and confirmation, training and bench
//! evaluations).

use std::path::PathBuf;

use clap::Args;

use super::zoo::Manifest;
use crate::envs::Registry;
use crate::error::{Error, Result};
use crate::evaluation::{REFERENCE_SEED, Reference, ReferenceScores};
use crate::output::{Overwrite, sha256_hex};
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout};

#[derive(Args, Debug)]
pub struct ReferencesArgs {
    /// Episodes per policy and env (fresh seeds from --first-seed).
    #[arg(long, default_value_t = 100, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// Seed of the first episode.
    #[arg(long, default_value_t = REFERENCE_SEED)]
    pub first_seed: u64,
    /// The zoo manifest whose `expert` levels are the experts.
    #[arg(long, default_value = "datasets/policies/manifest.toml")]
    pub manifest: PathBuf,
    /// Only these envs (comma-separated); default all.
    #[arg(long, value_delimiter = ',')]
    pub envs: Option<Vec<String>>,
    /// Where to write the table (replaced); without it the table is printed.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Worker threads (0 = all cores; the numbers do not depend on it).
    #[arg(long, default_value_t = 0, value_parser = super::parse_threads)]
    pub threads: usize,
}

/// The expert policy of `env` and the SHA-256 of its weights (for a zoo checkpoint).
fn expert_of(registry: &Registry, manifest: &Manifest, env: &str) -> Result<(PolicySpec, Option<String>)> {
    if let Some(row) = manifest.policy.iter().find(|p| p.env == env && p.level == "expert") {
        let weights = std::path::Path::new(&row.path).join("actor.safetensors");
        let bytes =
            std::fs::read(&weights).map_err(|e| Error::Io { path: weights.display().to_string(), source: e })?;
        let spec: PolicySpec = format!("checkpoint:{}", row.path).parse()?;
        return Ok((spec, Some(sha256_hex(&bytes))));
    }
    let probe = registry.make(env)?;
    let navigation = probe.as_any().downcast_ref::<crate::envs::navigation::NavigationEnv>().is_some();
    Ok((if navigation { PolicySpec::Scripted { caution: 0.0 } } else { PolicySpec::Gait { scale: 1.0 } }, None))
}

/// Measures one env's reference row.
fn measure(
    registry: &Registry,
    manifest: &Manifest,
    env: &str,
    episodes: usize,
    first_seed: u64,
    threads: usize,
) -> Result<Reference> {
    let (expert, expert_sha256) = expert_of(registry, manifest, env)?;
    let (random, _) = rollout(registry, env, &PolicySpec::Random, episodes, first_seed, threads)?;
    let (experts, _) = rollout(registry, env, &expert, episodes, first_seed, threads)?;
    let (random_return, random_return_std) = mean_std(random.iter().map(|e| e.ret));
    let (expert_return, expert_return_std) = mean_std(experts.iter().map(|e| e.ret));
    Ok(Reference {
        random_return,
        random_return_std,
        random_cost: mean_std(random.iter().map(|e| e.cost)).0,
        expert_return,
        expert_return_std,
        expert_cost: mean_std(experts.iter().map(|e| e.cost)).0,
        expert_policy: expert.to_string(),
        expert_sha256,
        episodes,
        first_seed,
    })
}

pub fn run(registry: &Registry, a: ReferencesArgs) -> Result<()> {
    let manifest = Manifest::read(&a.manifest)?;
    let ids = a.envs.clone().unwrap_or_else(|| registry.ids());
    let mut table = ReferenceScores { version: crate::evaluation::REFERENCE_VERSION, env: Default::default() };
    for id in &ids {
        let t = std::time::Instant::now();
        let r = measure(registry, &manifest, id, a.episodes, a.first_seed, a.threads)?;
        eprintln!(
            "{id}: random {:.2} ± {:.2}, expert ({}) {:.2} ± {:.2} over {} episodes in {:.0} s",
            r.random_return,
            r.random_return_std,
            r.expert_policy,
            r.expert_return,
            r.expert_return_std,
            r.episodes,
            t.elapsed().as_secs_f64()
        );
        if r.expert_return <= r.random_return {
            return Err(Error::Invalid(format!(
                "{id}: the expert's return {:.2} is not above the random policy's {:.2}: no reference span",
                r.expert_return, r.random_return
            )));
        }
        table.env.insert(id.clone(), r);
    }
    let command = format!(
        "offsafe references --episodes {} --first-seed {} --manifest {}{} --out datasets/reference_scores.toml",
        a.episodes,
        a.first_seed,
        a.manifest.display(),
        a.envs.as_ref().map_or(String::new(), |e| format!(" --envs {}", e.join(",")))
    );
    let body = toml::to_string(&table).map_err(|e| Error::Invalid(format!("cannot write the table: {e}")))?;
    let text = format!(
        "# Reference returns for normalized scores, 100·(R − R_random)/(R_expert − R_random), written by\n\
         #   {command}\n\
         # (offsafe {}): per env the uniform random policy and the expert (the zoo's `expert` level where\n\
         # there is one, else the scripted controller at caution 0 or the gait), over the same fresh\n\
         # episodes. Normalized scores compare only under the same `version`.\n\n{body}",
        env!("CARGO_PKG_VERSION")
    );
    match &a.out {
        Some(out) => {
            crate::output::write(out, text.as_bytes(), Overwrite::Replace)?;
            println!("wrote {} ({} envs)", out.display(), table.env.len());
        }
        None => print!("{text}"),
    }
    Ok(())
}
