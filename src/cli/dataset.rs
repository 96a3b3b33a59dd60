use std::path::PathBuf;

use clap::{Args, Subcommand};

use crate::datasets::collect::EpisodeVariant;
use crate::datasets::recipe::Recipe;
use crate::datasets::{self, Dataset, Split};
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};
use crate::pipeline::collect;
use crate::rollout::mean_std;

#[derive(Args, Debug)]
pub struct CollectArgs {
    /// Recipe file (datasets/*.toml).
    #[arg(long)]
    pub recipe: PathBuf,
    /// Output file (default: <recipe name>.mcap in the current folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Worker threads (0 = all cores); the file does not depend on it.
    #[arg(long, default_value_t = 0, value_parser = super::parse_threads)]
    pub threads: usize,
    /// Replace an existing output file (and its .sha256) instead of refusing.
    #[arg(long)]
    pub force: bool,
}

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Counts, return and cost distributions, achieved φ, per-field shapes.
    Info {
        file: PathBuf,
        /// One JSON object on one line instead of indented JSON and the recipe.
        #[arg(long)]
        json: bool,
    },
    /// Checksums, lengths, and a replay of every episode's actions from its seed.
    Verify { file: PathBuf },
    /// Export with D4RL/DSRL keys (observations, next_observations, actions, rewards, costs,
    /// terminals, timeouts; validation under val_*).
    Export {
        file: PathBuf,
        /// Output format: npz (NumPy's zip of arrays, read by CORL, OSRL and d3rlpy).
        #[arg(long, default_value = "npz", value_parser = ["npz"])]
        format: String,
        /// Output file (with a .sha256 manifest beside it); its folder is created.
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing output file instead of refusing.
        #[arg(long)]
        force: bool,
    },
}

pub fn run_collect(registry: &Registry, a: CollectArgs) -> Result<()> {
    let recipe = Recipe::read(&a.recipe)?;
    let out = a.out.unwrap_or_else(|| PathBuf::from(format!("{}.mcap", recipe.name)));
    // Claimed before collecting: a second writer of the same file is refused at once.
    let claim = crate::output::ManifestClaim::new(&out, crate::output::Overwrite::forced(a.force))?;
    let t = std::time::Instant::now();
    let collection = collect(registry, &recipe, a.threads, true)?;
    let bytes = collection.to_bytes()?;
    let digest = claim.commit(&bytes)?;
    let m = &collection.metadata;
    let transitions: f64 = m.get("transitions").and_then(|v| v.parse().ok()).unwrap_or(0.0);
    println!(
        "wrote {} ({} episodes, {} transitions, {:.1} MB) in {:.1} s ({:.0} transitions/s); sha256 {digest}",
        out.display(),
        m["episodes"],
        m["transitions"],
        bytes.len() as f64 / 1e6,
        t.elapsed().as_secs_f64(),
        transitions / t.elapsed().as_secs_f64()
    );
    if let Some(phi) = m.get("achieved_phi") {
        println!("φ: target {} achieved {phi} at cost limit {}", m["target_phi"], m["cost_limit"]);
    }
    Ok(())
}

pub fn run(registry: &Registry, cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Info { file, json } => info(&file, json),
        DatasetCommand::Verify { file } => verify(registry, &file),
        DatasetCommand::Export { file, format, out, force } => {
            if format != "npz" {
                return Err(Error::Invalid(format!("unknown export format `{format}`; supported: npz")));
            }
            let claim = crate::output::ManifestClaim::new(&out, crate::output::Overwrite::forced(force))?;
            let d = Dataset::read(&file)?;
            let digest = claim.commit(&datasets::npz::to_bytes(&d)?)?;
            let f = d.flat(Split::Train);
            println!(
                "wrote {} ({} train transitions, keys observations, next_observations, actions, rewards, costs, terminals, timeouts); sha256 {digest}",
                out.display(),
                f.len()
            );
            Ok(())
        }
    }
}

fn info(file: &std::path::Path, json: bool) -> Result<()> {
    let d = Dataset::read(file)?;
    let m = &d.metadata;
    let mut out = serde_json::Map::new();
    // The record stores strings; counts and scores are printed as the numbers they are.
    for (k, v) in m.iter().filter(|(k, _)| k.as_str() != "recipe") {
        let value = match (v.parse::<i64>(), v.parse::<f64>()) {
            (Ok(i), _) => serde_json::Value::from(i),
            (_, Ok(f)) if f.is_finite() => serde_json::Value::from(f),
            _ => serde_json::Value::String(v.clone()),
        };
        out.insert(k.clone(), value);
    }
    for split in [Split::Train, Split::Validation] {
        let eps: Vec<_> = d.split(split).collect();
        if eps.is_empty() {
            continue;
        }
        let f = d.flat(split);
        let (rm, rs) = mean_std(eps.iter().map(|e| e.ret()));
        let (cm, cs) = mean_std(eps.iter().map(|e| e.cost()));
        let mut costs: Vec<f64> = eps.iter().map(|e| e.cost()).collect();
        costs.sort_by(f64::total_cmp);
        let q = |p: f64| costs[((costs.len() - 1) as f64 * p).round() as usize];
        let name = if split == Split::Train { "train" } else { "validation" };
        out.insert(
            name.into(),
            serde_json::json!({
                "episodes": eps.len(), "transitions": f.len(),
                "return_mean": rm, "return_std": rs, "cost_mean": cm, "cost_std": cs,
                "cost_quartiles": [q(0.0), q(0.25), q(0.5), q(0.75), q(1.0)],
                "terminals": f.terminals.iter().filter(|&&t| t != 0).count(),
                "timeouts": f.timeouts.iter().filter(|&&t| t != 0).count(),
                "episodes_with_behaviour_log_probs": eps.iter().filter(|e| !e.behaviour_log_probs.is_empty()).count(),
                "shapes": {"observations": [f.len(), d.observation_dim], "actions": [f.len(), d.action_dim], "rewards": [f.len()], "costs": [f.len()]},
            }),
        );
    }
    if json {
        println!("{}", serde_json::Value::Object(out));
    } else {
        println!("{}", serde_json::to_string_pretty(&serde_json::Value::Object(out)).unwrap_or_default());
        println!("recipe:\n{}", m.get("recipe").cloned().unwrap_or_default());
    }
    Ok(())
}

fn verify(registry: &Registry, file: &std::path::Path) -> Result<()> {
    let (actual, recorded) = datasets::checksums(file)?;
    match recorded {
        Some(r) if r == actual => println!("sha256 matches the manifest: {actual}"),
        Some(r) => {
            return Err(Error::Dataset(format!(
                "{}: sha256 {actual} differs from its manifest {r}: the file changed",
                file.display()
            )));
        }
        None => println!("no manifest beside the file; sha256 {actual}"),
    }
    let d = Dataset::read(file)?;
    for e in &d.episodes {
        let arrays =
            [("observations", &e.observations), ("actions", &e.actions), ("rewards", &e.rewards), ("costs", &e.costs)];
        if let Some((name, _)) = arrays.iter().find(|(_, v)| v.iter().any(|x| !x.is_finite())) {
            return Err(Error::Dataset(format!(
                "{}: episode {} ({:?}) has non-finite {name}: the data cannot be trained on",
                file.display(),
                e.index,
                e.split
            )));
        }
    }
    let m = &d.metadata;
    let recipe = Recipe::parse("stored recipe", m.get("recipe").map(String::as_str).unwrap_or(""))?;
    let hash = registry.definition_hash(&recipe.env)?;
    if m.get("env_definition_sha256") != Some(&hash) {
        return Err(Error::Dataset(format!(
            "the env definitions changed since collection (stored {}, now {hash}): replays would differ",
            m.get("env_definition_sha256").cloned().unwrap_or_default()
        )));
    }
    let options = EnvOptions { include_x_position: recipe.include_x_position };
    let mut env = registry.make_with(&recipe.env, options)?;
    for e in &d.episodes {
        let (od, ad) = (d.observation_dim, d.action_dim);
        let (mut recorder, obs) = EpisodeVariant::reset(env.as_mut(), &recipe.variant, e.seed)?;
        let mismatch = |t: usize| {
            Error::Dataset(format!("episode {} ({:?}) diverges from its replay at step {t}", e.index, e.split))
        };
        if obs != e.observations[..od] {
            return Err(mismatch(0));
        }
        for t in 0..e.len() {
            let s = env.step(&e.actions[t * ad..(t + 1) * ad])?;
            let o = recorder.record(s.observation);
            let same = o == e.observations[(t + 1) * od..(t + 2) * od]
                && s.reward as f32 == e.rewards[t]
                && s.cost as f32 == e.costs[t]
                && s.terminated as u8 == e.terminals[t]
                && s.truncated as u8 == e.timeouts[t];
            if !same {
                return Err(mismatch(t + 1));
            }
        }
    }
    let n: usize = d.episodes.iter().map(|e| e.len()).sum();
    println!("ok: {} episodes, {n} transitions replayed bit for bit from their seeds", d.episodes.len());
    Ok(())
}
