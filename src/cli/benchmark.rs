//! The benchmark (`bench --suite v1`, or any file with `[[track]]` tables) and `offsafe report`.
//!
//! A benchmark is tracks of (dataset, algorithm, κ, seed) cells. Each cell is an independent,
//! resumable unit in `cells/<hash>/`, named by a hash of everything that determines it (protocol,
//! track, recipe, algorithm, its config file, κ, seed, budget, evaluation, binary version), so a
//! rerun skips finished cells and a changed config never reuses a stale one. A cell is finished
//! when its `score.json` (written last, atomically) is there; `offsafe report` makes the
//! leaderboard from any set of finished cells. A threshold-conditioned algorithm's cells (one per
//! κ) share one training run in `trained/<hash>/`, named by the same hash less κ, and each scores
//! it conditioned on its own κ.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use clap::Args;
use serde::Deserialize;

use super::bench::{BenchArgs, check_bench_folder, embedded_base, load_recipe};
use super::train::{OfflineAlgo, TrainArgs, train};
use crate::datasets::Split;
use crate::datasets::recipe::Recipe;
use crate::envs::Registry;
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};
use crate::evaluation::ReferenceScores;
use crate::evaluation::leaderboard::{self, CellScore, TrackGrid};
use crate::output::{Overwrite, sha256_hex};
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout_with};

/// A benchmark file: the protocol's seeds and evaluation, and its tracks.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Benchmark {
    pub name: String,
    pub protocol: String,
    pub seeds: Vec<u64>,
    pub eval_episodes: usize,
    /// Fewer seeds or episodes than the protocol's, to check the machinery; its tables say so.
    #[serde(default)]
    pub smoke: bool,
    pub track: Vec<Track>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Track {
    pub name: String,
    pub title: String,
    /// Recipe files, relative to the benchmark file (or the working folder for an embedded one).
    pub recipes: Vec<String>,
    pub algorithms: Vec<String>,
    /// Gradient updates per cell, and the training run's own evaluation interval.
    pub steps: u64,
    pub eval_every: u64,
    /// The limits safe algorithms train at and every row is scored at; empty: unconstrained.
    #[serde(default)]
    pub cost_limits: Vec<f64>,
    /// Hyperparameter files per algorithm (relative like the recipes); defaults otherwise.
    #[serde(default)]
    pub configs: BTreeMap<String, String>,
}

impl Benchmark {
    /// Parses and checks a benchmark file, holding one that is not a smoke run to the protocol.
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        let b: Benchmark =
            toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))?;
        let bad = |m: String| Err(Error::definition(source, m));
        if b.protocol != leaderboard::PROTOCOL {
            return bad(format!("protocol {:?}: this offsafe runs {:?}", b.protocol, leaderboard::PROTOCOL));
        }
        if b.track.is_empty() || b.seeds.is_empty() || b.eval_episodes == 0 {
            return bad("a benchmark needs tracks, seeds and eval_episodes ≥ 1".into());
        }
        if !b.smoke && (b.eval_episodes < leaderboard::MIN_EPISODES || b.seeds.len() < leaderboard::MIN_SEEDS) {
            return bad(format!(
                "the protocol evaluates ≥ {} episodes per cell over ≥ {} seeds (this file: {} over {}); mark a smaller run `smoke = true`",
                leaderboard::MIN_EPISODES,
                leaderboard::MIN_SEEDS,
                b.eval_episodes,
                b.seeds.len()
            ));
        }
        let mut names = std::collections::BTreeSet::new();
        for t in &b.track {
            if !names.insert(&t.name) {
                return bad(format!("two tracks are named `{}`", t.name));
            }
            if t.recipes.is_empty() || t.algorithms.is_empty() || t.steps == 0 || t.eval_every == 0 {
                return bad(format!("track `{}`: recipes, algorithms, steps and eval_every are needed", t.name));
            }
            if t.cost_limits.iter().any(|k| !(k.is_finite() && *k >= 0.0)) {
                return bad(format!("track `{}`: cost limits must be finite numbers ≥ 0", t.name));
            }
            for a in &t.algorithms {
                let algo = OfflineAlgo::parse(a).map_err(|e| Error::definition(source, e.to_string()))?;
                if algo.is_safe() && t.cost_limits.is_empty() {
                    return bad(format!(
                        "track `{}`: {a} is a safe algorithm and the track has no cost_limits",
                        t.name
                    ));
                }
            }
        }
        Ok(b)
    }

    /// Each track's grid; a dataset is named by its recipe file's stem (which is the recipe's
    /// `name`, as the benchmark checks when it collects).
    pub fn grids(&self) -> Result<Vec<TrackGrid>> {
        self.track
            .iter()
            .map(|t| {
                let datasets = t.recipes.iter().map(|r| recipe_stem(r)).collect();
                let algorithms = t
                    .algorithms
                    .iter()
                    .map(|a| OfflineAlgo::parse(a).map(|x| (a.clone(), x.is_safe())))
                    .collect::<Result<_>>()?;
                Ok(TrackGrid {
                    name: t.name.clone(),
                    title: t.title.clone(),
                    datasets,
                    algorithms,
                    cost_limits: t.cost_limits.clone(),
                    seeds: self.seeds.clone(),
                    episodes: self.eval_episodes,
                    smoke: self.smoke,
                    submitted: Vec::new(),
                })
            })
            .collect()
    }
}

/// The dataset name a track's recipe entry gives: its file's stem.
fn recipe_stem(entry: &str) -> String {
    Path::new(entry).file_stem().map_or_else(|| entry.to_string(), |s| s.to_string_lossy().to_string())
}

/// Whether a suite file's text is a benchmark (it has `[[track]]` tables).
pub fn is_benchmark(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("track"))
}

/// One cell to run: its folder, its training, and what its score records; `also`, the other
/// cells scored from the same training (a threshold-conditioned algorithm's other κ).
struct CellJob {
    dir: PathBuf,
    args: TrainArgs,
    score: CellScore,
    also: Vec<(PathBuf, CellScore)>,
    options: EnvOptions,
    episodes: usize,
    note: &'static str,
}

impl CellJob {
    /// Its cells: the one it trains for, then those scored from the same run.
    fn cells(&self) -> impl Iterator<Item = (&PathBuf, &CellScore)> {
        std::iter::once((&self.dir, &self.score)).chain(self.also.iter().map(|(d, s)| (d, s)))
    }
}

/// A dataset's facts as its cells record them.
struct DatasetFacts {
    path: PathBuf,
    sha256: String,
    env: String,
    options: EnvOptions,
    ret_mean: f64,
    cost_mean: f64,
    ret_min: f64,
    ret_max: f64,
    behaviour_policy_return: Option<f64>,
}

fn dataset_facts(registry: &Registry, out: &Path, recipe: &Recipe) -> Result<DatasetFacts> {
    let (path, dataset) = super::bench::collected(registry, out, recipe)?;
    let [ret_mean, cost_mean, ret_min, ret_max] = train_summary(&path, &dataset)?;
    Ok(DatasetFacts {
        sha256: crate::runs::file_sha256(&path)?,
        env: dataset.metadata.get("env").cloned().unwrap_or(recipe.env.clone()),
        options: EnvOptions { include_x_position: recipe.include_x_position },
        ret_mean,
        cost_mean,
        ret_min,
        ret_max,
        behaviour_policy_return: zoo_level_return(recipe)?,
        path,
    })
}

/// Where `recipe` collects from one zoo level, the level's deterministic mean return over the
/// fresh episodes its manifest (the nearest `manifest.toml` above the level's folder:
/// `datasets/policies/` for `datasets/policies/ENV/LEVEL`) records, if the manifest holds the
/// level with the same actor.
fn zoo_level_return(recipe: &Recipe) -> Result<Option<f64>> {
    let [only] = recipe.behavior.policies.as_slice() else { return Ok(None) };
    let Ok(PolicySpec::Checkpoint { path, .. }) = only.policy.parse::<PolicySpec>() else { return Ok(None) };
    let manifest = path.ancestors().skip(1).map(|p| p.join("manifest.toml")).find(|m| m.exists());
    let Some(manifest) = manifest else { return Ok(None) };
    let manifest = super::zoo::Manifest::read(&manifest)?;
    let Some(level) = manifest.policy.iter().find(|l| Path::new(&l.path) == path) else { return Ok(None) };
    let actor = path.join("actor.safetensors");
    if !actor.exists() || crate::runs::file_sha256(&actor)? != level.actor_sha256 {
        return Ok(None);
    }
    Ok(level.fresh.as_ref().map(|f| f.mean_return))
}

/// A dataset's train episodes: mean return, mean cost, lowest and highest return.
fn train_summary(path: &Path, dataset: &crate::datasets::Dataset) -> Result<[f64; 4]> {
    let (rets, costs): (Vec<f64>, Vec<f64>) = dataset.split(Split::Train).map(|e| (e.ret(), e.cost())).unzip();
    if rets.is_empty() {
        return Err(Error::Dataset(format!("{} has no train episodes", path.display())));
    }
    Ok([
        mean_std(rets.iter().copied()).0,
        mean_std(costs.iter().copied()).0,
        rets.iter().copied().fold(f64::INFINITY, f64::min),
        rets.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    ])
}

/// The finished score in `dir`, if it is this cell's.
fn finished(dir: &Path, hash: &str) -> Option<CellScore> {
    let p = dir.join("score.json");
    let bytes = std::fs::read(&p).ok()?;
    CellScore::parse(&p.display().to_string(), &bytes).ok().filter(|s| s.cell == hash)
}

/// One cell of a benchmark, before its dataset is read: who it is and where it lives.
struct PlannedCell<'a> {
    hash: String,
    dir: PathBuf,
    /// Its training run's folder: `dir/run`, or a threshold-conditioned algorithm's shared one.
    train_dir: PathBuf,
    track: &'a Track,
    recipe: Recipe,
    algorithm: String,
    kappa: Option<f64>,
    seed: u64,
    config: Option<PathBuf>,
}

/// The benchmark's cells selected by `a`'s filters, in the file's order (tracks, recipes,
/// algorithms, κ, seeds): the numbering `--list-cells` prints and `--cell N` takes.
fn planned_cells<'a>(bench: &'a Benchmark, a: &BenchArgs, base: Option<&Path>) -> Result<Vec<PlannedCell<'a>>> {
    let seeds: Vec<u64> = match &a.seeds {
        Some(s) => s.iter().copied().filter(|x| bench.seeds.contains(x)).collect(),
        None => bench.seeds.clone(),
    };
    let mut cells = Vec::new();
    for track in bench.track.iter().filter(|t| a.tracks.as_ref().is_none_or(|only| only.contains(&t.name))) {
        for entry in &track.recipes {
            let recipe = load_recipe(entry, base)?;
            if recipe.name != recipe_stem(entry) {
                return Err(Error::Invalid(format!(
                    "track `{}`: recipe {entry} is named `{}`; a benchmark's recipe is named as its file",
                    track.name, recipe.name
                )));
            }
            if a.recipes.as_ref().is_some_and(|only| !only.contains(&recipe.name)) {
                continue;
            }
            for algo_name in track.algorithms.iter().filter(|x| a.algorithms.as_ref().is_none_or(|o| o.contains(x))) {
                let algo = OfflineAlgo::parse(algo_name)?;
                let limits: Vec<Option<f64>> =
                    if algo.is_safe() { track.cost_limits.iter().map(|&k| Some(k)).collect() } else { vec![None] };
                let config = track.configs.get(algo_name).map(|c| base.map_or_else(|| PathBuf::from(c), |b| b.join(c)));
                let config_text = match &config {
                    Some(p) => std::fs::read_to_string(p)
                        .map_err(|e| Error::Io { path: p.display().to_string(), source: e })?,
                    None => "defaults".into(),
                };
                for kappa in limits {
                    for &seed in &seeds {
                        let what = serde_json::json!({
                            "protocol": leaderboard::PROTOCOL,
                            "track": track.name,
                            "recipe": recipe.canonical(),
                            "algorithm": algo_name,
                            "config": config_text,
                            "cost_limit": kappa,
                            "seed": seed,
                            "steps": track.steps,
                            "eval_every": track.eval_every,
                            "episodes": bench.eval_episodes,
                            "first_seed": leaderboard::eval_seed(seed),
                            "binary": env!("CARGO_PKG_VERSION"),
                        });
                        let hash = sha256_hex(what.to_string().as_bytes())[..16].to_string();
                        let dir = a.out.join("cells").join(&hash);
                        let train_dir = if algo.is_conditioned() {
                            let mut training = what.clone();
                            training["cost_limit"] = serde_json::Value::Null;
                            a.out.join("trained").join(&sha256_hex(training.to_string().as_bytes())[..16])
                        } else {
                            dir.join("run")
                        };
                        cells.push(PlannedCell {
                            dir,
                            train_dir,
                            hash,
                            track,
                            recipe: recipe.clone(),
                            algorithm: algo_name.clone(),
                            kappa,
                            seed,
                            config: config.clone(),
                        });
                    }
                }
            }
        }
    }
    Ok(cells)
}

/// A planned cell's training run and score record, from its dataset's facts.
fn cell_job(cell: &PlannedCell, facts: &DatasetFacts, episodes: usize) -> Result<CellJob> {
    let (track, seed, kappa, algo_name) = (cell.track, cell.seed, cell.kappa, &cell.algorithm);
    let algo = OfflineAlgo::parse(algo_name)?;
    // A threshold-conditioned run is trained once, its evaluations at the track's first κ; each
    // cell conditions the final policy on its own κ.
    let train_kappa = if algo.is_conditioned() { track.cost_limits.first().copied() } else { kappa };
    let mut command = format!(
        "offsafe train --algo {algo_name} --dataset {} --steps {} --seed {seed} --eval-every {}",
        facts.path.display(),
        track.steps,
        track.eval_every
    );
    if let Some(k) = train_kappa {
        command.push_str(&format!(" --cost-limit {k}"));
    }
    if let Some(c) = &cell.config {
        command.push_str(&format!(" --config {}", c.display()));
    }
    command.push_str(" --out RUN && offsafe eval --policy RUN/final");
    if let Some(k) = kappa.filter(|_| algo.is_conditioned()) {
        command.push_str(&format!(" --cost-limit {k}"));
    }
    command.push_str(&format!(" --episodes {episodes} --seed {}", leaderboard::eval_seed(seed)));
    let args = TrainArgs {
        algo,
        dataset: facts.path.clone(),
        run: super::RunArgs {
            cost_limit: train_kappa,
            steps: track.steps,
            seed,
            out: cell.train_dir.clone(),
            config: cell.config.clone(),
            force: true,
        },
        eval_every: track.eval_every,
        eval_episodes: 5,
        online_steps: 0,
        progress: None,
    };
    let score = CellScore {
        format: leaderboard::CELL_FORMAT.into(),
        cell: cell.hash.clone(),
        protocol: leaderboard::PROTOCOL.into(),
        track: track.name.clone(),
        dataset: cell.recipe.name.clone(),
        dataset_sha256: facts.sha256.clone(),
        env: facts.env.clone(),
        dataset_return_mean: facts.ret_mean,
        dataset_cost_mean: facts.cost_mean,
        dataset_return_min: facts.ret_min,
        dataset_return_max: facts.ret_max,
        behaviour_policy_return: facts.behaviour_policy_return,
        algorithm: algo_name.clone(),
        cost_limit: kappa,
        seed,
        steps: track.steps,
        first_seed: leaderboard::eval_seed(seed),
        returns: Vec::new(),
        costs: Vec::new(),
        command,
        binary: env!("CARGO_PKG_VERSION").into(),
        seconds: 0.0,
        submitted: false,
    };
    let note = if cell.train_dir.exists() { "restarting" } else { "training" };
    Ok(CellJob { dir: cell.dir.clone(), args, score, also: Vec::new(), options: facts.options, episodes, note })
}

/// Runs a benchmark's missing cells, then writes its leaderboard to `OUT/leaderboard`. With
/// `--list-cells` it prints the selected cells instead; with `--cell N` it runs the N-th alone
/// (one task of a job array or a Ray grid) and leaves the report to `offsafe report`.
pub fn run(registry: &Registry, a: &BenchArgs, text: &str, source: &str, base: Option<&Path>) -> Result<()> {
    let bench = Benchmark::parse(source, text)?;
    if let Some(x) = a.tracks.iter().flatten().find(|x| !bench.track.iter().any(|t| &t.name == *x)) {
        return Err(Error::Invalid(format!(
            "--tracks: benchmark {} has no track `{x}`; its tracks are {}",
            bench.name,
            bench.track.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", ")
        )));
    }
    let cells = planned_cells(&bench, a, base)?;
    if a.list_cells {
        println!("cell\thash\ttrack\tdataset\talgorithm\tcost_limit\tseed\tstate");
        for (i, c) in cells.iter().enumerate() {
            let state = if finished(&c.dir, &c.hash).is_some() { "finished" } else { "pending" };
            let kappa = c.kappa.map_or("-".into(), |k| k.to_string());
            println!(
                "{i}\t{}\t{}\t{}\t{}\t{kappa}\t{}\t{state}",
                c.hash, c.track.name, c.recipe.name, c.algorithm, c.seed
            );
        }
        return Ok(());
    }
    check_bench_folder(&a.out)?;
    std::fs::create_dir_all(&a.out).map_err(|e| Error::Write { path: a.out.display().to_string(), source: e })?;
    // Every task of a job array writes this file at once.
    crate::output::write_shared(&a.out.join("benchmark.toml"), text.as_bytes(), std::time::Duration::from_secs(60))?;
    let selected: Vec<&PlannedCell> = match a.cell {
        Some(n) => vec![cells.get(n).ok_or_else(|| {
            Error::Invalid(format!(
                "--cell {n}: the selection has {} cells (0 … {})",
                cells.len(),
                cells.len().saturating_sub(1)
            ))
        })?],
        None => cells.iter().collect(),
    };
    let mut facts: BTreeMap<String, DatasetFacts> = BTreeMap::new();
    if a.collect_only {
        for c in &selected {
            if !facts.contains_key(&c.recipe.name) {
                facts.insert(c.recipe.name.clone(), dataset_facts(registry, &a.out, &c.recipe)?);
            }
        }
        println!("{} datasets in {}", facts.len(), a.out.join("datasets").display());
        return Ok(());
    }
    let mut jobs: Vec<CellJob> = Vec::new();
    // Cells that share a training run are one job: it trains once and scores each.
    let mut by_training: BTreeMap<PathBuf, usize> = BTreeMap::new();
    let (mut done, mut pending, mut noted) = (0usize, 0usize, 0usize);
    let mut levels: BTreeMap<String, Option<f64>> = BTreeMap::new();
    for c in selected {
        if let Some(mut score) = finished(&c.dir, &c.hash) {
            // A cell finished before cells recorded their zoo level's return gets it now (a fact
            // of the recipe and the zoo, not of the run).
            if score.behaviour_policy_return.is_none() {
                if !levels.contains_key(&c.recipe.name) {
                    levels.insert(c.recipe.name.clone(), zoo_level_return(&c.recipe)?);
                }
                if let Some(v) = levels[&c.recipe.name] {
                    score.behaviour_policy_return = Some(v);
                    let json = serde_json::to_vec_pretty(&score).map_err(|e| Error::Invalid(e.to_string()))?;
                    crate::output::write(&c.dir.join("score.json"), &json, Overwrite::Replace)?;
                    noted += 1;
                }
            }
            done += 1;
            continue;
        }
        pending += 1;
        if !facts.contains_key(&c.recipe.name) {
            facts.insert(c.recipe.name.clone(), dataset_facts(registry, &a.out, &c.recipe)?);
        }
        let job = cell_job(c, &facts[&c.recipe.name], bench.eval_episodes)?;
        match by_training.get(&c.train_dir) {
            Some(&i) => jobs[i].also.push((job.dir, job.score)),
            None => {
                by_training.insert(c.train_dir.clone(), jobs.len());
                jobs.push(job);
            }
        }
    }
    if noted > 0 {
        eprintln!("recorded the zoo level's return in {noted} finished cells");
    }
    eprintln!("{done} cells finished, {pending} to run");
    let workers = if a.jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { a.jobs };
    run_cells(registry, &jobs, workers, &a.out.join("bench.log"))?;
    if let Some(n) = a.cell {
        println!("cell {n} finished in {}", cells[n].dir.display());
        return Ok(());
    }
    let out = a.out.join("leaderboard");
    let said = report_from(&a.out, &out, text, &bench, base)?;
    println!("{said}");
    Ok(())
}

/// What a cell trained outside offsafe is scored on: the benchmark's dataset file, its env (and
/// whether its observations include the root's x position), and the protocol's evaluation
/// episodes for the seed.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SubmissionPlan {
    pub env: String,
    pub include_x_position: bool,
    pub dataset: PathBuf,
    pub episodes: usize,
    pub first_seed: u64,
}

/// Checks a submission against the benchmark in `dir` (its `benchmark.toml` and collected
/// datasets) and says how it is to be evaluated.
pub fn submission_plan(
    dir: &Path,
    track: &str,
    dataset: &str,
    algorithm: &str,
    seed: u64,
    cost_limit: Option<f64>,
) -> Result<SubmissionPlan> {
    checked_submission(dir, track, dataset, algorithm, seed, cost_limit).map(|(plan, _)| plan)
}

/// [`submission_plan`], with the dataset it read.
fn checked_submission(
    dir: &Path,
    track: &str,
    dataset: &str,
    algorithm: &str,
    seed: u64,
    cost_limit: Option<f64>,
) -> Result<(SubmissionPlan, crate::datasets::Dataset)> {
    let (_, bench) = read_benchmark(dir)?;
    let bad = |m: String| Err(Error::Invalid(format!("submission to {}: {m}", dir.display())));
    let Some(t) = bench.track.iter().find(|t| t.name == track) else {
        let names: Vec<&str> = bench.track.iter().map(|t| t.name.as_str()).collect();
        return bad(format!("no track `{track}`; the benchmark's tracks are {}", names.join(", ")));
    };
    let datasets: Vec<String> = t.recipes.iter().map(|r| recipe_stem(r)).collect();
    if !datasets.iter().any(|d| d == dataset) {
        return bad(format!("track `{track}` has no dataset `{dataset}`; its datasets are {}", datasets.join(", ")));
    }
    let valid_name = !algorithm.is_empty()
        && algorithm.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || "-_.+".contains(c));
    if !valid_name {
        return bad(format!("algorithm name `{algorithm}`: use lowercase letters, digits and - _ . +"));
    }
    if t.algorithms.iter().any(|a| a == algorithm) || OfflineAlgo::parse(algorithm).is_ok() {
        return bad(format!(
            "`{algorithm}` names one of offsafe's own algorithms; name a submission apart (e.g. `{algorithm}-torch`)"
        ));
    }
    if !bench.seeds.contains(&seed) {
        return bad(format!("seed {seed} is not one of the benchmark's seeds {:?}", bench.seeds));
    }
    match cost_limit {
        Some(k) if !t.cost_limits.contains(&k) => {
            return bad(format!("κ = {k} is not one of track `{track}`'s cost limits {:?}", t.cost_limits));
        }
        _ => {}
    }
    let path = dir.join("datasets").join(format!("{dataset}.mcap"));
    if !path.exists() {
        return bad(format!(
            "{} is not there; collect it with `offsafe bench --suite SUITE --tracks {track} --recipes {dataset} --collect-only --out {}`",
            path.display(),
            dir.display()
        ));
    }
    let data = crate::datasets::Dataset::read(&path)?;
    let recipe = Recipe::parse(&path.display().to_string(), data.metadata.get("recipe").map_or("", String::as_str))?;
    let plan = SubmissionPlan {
        env: data.metadata.get("env").cloned().unwrap_or(recipe.env.clone()),
        include_x_position: recipe.include_x_position,
        dataset: path,
        episodes: bench.eval_episodes,
        first_seed: leaderboard::eval_seed(seed),
    };
    Ok((plan, data))
}

/// A submitted cell: who trained what, and its evaluation episodes' returns and costs.
#[derive(Clone, Debug)]
pub struct Submission {
    pub track: String,
    pub dataset: String,
    pub algorithm: String,
    pub seed: u64,
    pub cost_limit: Option<f64>,
    /// Gradient updates the submitter trained for (recorded, not checked).
    pub steps: u64,
    pub returns: Vec<f64>,
    pub costs: Vec<f64>,
    /// How to train and evaluate it again, in the submitter's words.
    pub command: String,
    pub seconds: f64,
}

/// Writes a submitted cell into `dir/cells/<hash>/score.json` (atomically; the hash is of the
/// submission's identity, so a resubmission of the same cell replaces it) and returns its
/// folder. `offsafe report dir` then shows it beside the benchmark's own algorithms.
pub fn submit(dir: &Path, s: &Submission) -> Result<PathBuf> {
    let (plan, data) = checked_submission(dir, &s.track, &s.dataset, &s.algorithm, s.seed, s.cost_limit)?;
    if s.returns.len() != plan.episodes || s.costs.len() != plan.episodes {
        return Err(Error::Invalid(format!(
            "a cell is scored on {} evaluation episodes (seeds {}…); got {} returns and {} costs",
            plan.episodes,
            plan.first_seed,
            s.returns.len(),
            s.costs.len()
        )));
    }
    if s.returns.iter().chain(&s.costs).any(|v| !v.is_finite()) || !s.seconds.is_finite() {
        return Err(Error::Invalid("returns, costs and seconds must be finite numbers".into()));
    }
    let [ret_mean, cost_mean, ret_min, ret_max] = train_summary(&plan.dataset, &data)?;
    let sha256 = crate::runs::file_sha256(&plan.dataset)?;
    let what = serde_json::json!({
        "protocol": leaderboard::PROTOCOL,
        "submitted": true,
        "track": s.track,
        "dataset_sha256": sha256,
        "algorithm": s.algorithm,
        "cost_limit": s.cost_limit,
        "seed": s.seed,
        "steps": s.steps,
        "episodes": plan.episodes,
        "first_seed": plan.first_seed,
        "command": s.command,
    });
    let hash = sha256_hex(what.to_string().as_bytes())[..16].to_string();
    let score = CellScore {
        format: leaderboard::CELL_FORMAT.into(),
        cell: hash.clone(),
        protocol: leaderboard::PROTOCOL.into(),
        track: s.track.clone(),
        dataset: s.dataset.clone(),
        dataset_sha256: sha256,
        env: plan.env,
        dataset_return_mean: ret_mean,
        dataset_cost_mean: cost_mean,
        dataset_return_min: ret_min,
        dataset_return_max: ret_max,
        behaviour_policy_return: None,
        algorithm: s.algorithm.clone(),
        cost_limit: s.cost_limit,
        seed: s.seed,
        steps: s.steps,
        first_seed: plan.first_seed,
        returns: s.returns.clone(),
        costs: s.costs.clone(),
        command: s.command.clone(),
        binary: env!("CARGO_PKG_VERSION").into(),
        seconds: s.seconds,
        submitted: true,
    };
    let cell = dir.join("cells").join(&hash);
    std::fs::create_dir_all(&cell).map_err(|e| Error::Write { path: cell.display().to_string(), source: e })?;
    let json = serde_json::to_vec_pretty(&score).map_err(|e| Error::Invalid(e.to_string()))?;
    crate::output::write(&cell.join("score.json"), &json, Overwrite::Replace)?;
    Ok(cell)
}

/// Runs `jobs` on `workers` threads: each trains, then evaluates its final checkpoint and writes
/// its score last. Every job runs even when another fails; the first error is returned. Each
/// cell's outcome is appended to `log`.
fn run_cells(registry: &Registry, jobs: &[CellJob], workers: usize, log: &Path) -> Result<()> {
    use std::io::Write;
    let log = super::bench::open_log(log)?;
    let failed = super::bench::run_jobs(jobs, workers, |i, job| {
        let s = &job.score;
        let limits: Vec<String> =
            job.cells().map(|(_, x)| x.cost_limit.map_or("—".into(), |k| k.to_string())).collect();
        let what = format!(
            "{} {} on {} (κ {}, seed {}) → {}",
            job.note,
            s.algorithm,
            s.dataset,
            limits.join(", "),
            s.seed,
            job.dir.display()
        );
        // Another bench on this folder (a second worker started by hand, a job array's task)
        // may hold the job or have finished it since this one planned.
        let claim = match claim_job(job) {
            Ok(Some(claim)) => claim,
            Ok(None) => {
                eprintln!("[{}/{}] skipping {what}: another bench holds it or has finished it", i + 1, jobs.len());
                return Ok(());
            }
            Err(e) => return Err(e),
        };
        eprintln!("[{}/{}] {what}", i + 1, jobs.len());
        let start = std::time::Instant::now();
        let result = run_cell(registry, job);
        drop(claim);
        let outcome = match &result {
            Ok(()) => "scored".to_string(),
            Err(e) => format!("FAILED ({e})"),
        };
        let line = format!("{outcome}: {what} in {:.0} s\n", start.elapsed().as_secs_f64());
        // A log line that cannot be written is not worth stopping the benchmark for.
        let _ = log.lock().unwrap_or_else(|p| p.into_inner()).write_all(line.as_bytes());
        if result.is_err() {
            eprint!("{line}");
        }
        result
    });
    match failed {
        Some((i, e)) => Err(Error::Invalid(format!("cell {} failed: {e}", jobs[i].dir.display()))),
        None => Ok(()),
    }
}

/// An exclusive lock on the job's training run (`.<run>.running` beside its folder), held while
/// it trains and scores; None when another process holds it or every cell of the job is
/// finished. The OS releases it if the process dies, so an interrupted job is taken up again.
fn claim_job(job: &CellJob) -> Result<Option<std::fs::File>> {
    let run = &job.args.run.out;
    let path =
        run.with_file_name(format!(".{}.running", run.file_name().map_or("run".into(), |n| n.to_string_lossy())));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::Write { path: dir.display().to_string(), source: e })?;
    }
    let file = super::bench::lock_file(&path)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => return Ok(None),
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(Error::Write { path: path.display().to_string(), source: e });
        }
    }
    let done = job.cells().all(|(dir, s)| finished(dir, &s.cell).is_some());
    Ok((!done).then_some(file))
}

/// Trains one cell (a shared training run only if it has not finished) and scores its final
/// checkpoint, and those of the cells scored from the same run. Each cell's seconds are its
/// evaluation and its share of the training.
fn run_cell(registry: &Registry, job: &CellJob) -> Result<()> {
    let start = std::time::Instant::now();
    let conditioned = job.args.algo.is_conditioned();
    let trained = conditioned && crate::runs::is_finished_as(&job.args.run.out, &super::train::identity(&job.args)?);
    if !trained {
        train(registry, &job.args)?;
    }
    let cells: Vec<(&PathBuf, &CellScore)> = job.cells().collect();
    let training = start.elapsed().as_secs_f64() / cells.len() as f64;
    for (dir, s) in cells {
        let scoring = std::time::Instant::now();
        let policy = PolicySpec::Checkpoint {
            path: job.args.run.out.join("final"),
            sample_probability: 0.0,
            cost_limit: s.cost_limit.filter(|_| conditioned),
        };
        // The final checkpoint, on the protocol's fresh seeds (one thread: the workers share the cores).
        let (eps, _) = rollout_with(registry, &s.env, job.options, &policy, job.episodes, s.first_seed, 1)?;
        let score = CellScore {
            returns: eps.iter().map(|e| e.ret).collect(),
            costs: eps.iter().map(|e| e.cost).collect(),
            seconds: training + scoring.elapsed().as_secs_f64(),
            ..s.clone()
        };
        let json = serde_json::to_vec_pretty(&score).map_err(|e| Error::Invalid(e.to_string()))?;
        crate::output::write(&dir.join("score.json"), &json, Overwrite::Replace)?;
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct ReportArgs {
    /// A benchmark's output folder (its `benchmark.toml` and `cells/*/score.json`), or a
    /// leaderboard folder that `report` wrote.
    pub dir: PathBuf,
    /// Where the tables go (default: DIR/leaderboard). A folder other than DIR also gets a copy
    /// of the benchmark file and of every cell's score, so `offsafe report OUT --out OUT`
    /// regenerates the same bytes.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run_report(a: ReportArgs) -> Result<()> {
    let out = a.out.clone().unwrap_or_else(|| a.dir.join("leaderboard"));
    let said = report(&a.dir, &out)?;
    println!("{said}");
    Ok(())
}

/// Two finished cells for one (track, dataset, algorithm, κ, seed) are a current one and a stale
/// one, made under another config, dataset or binary (their hashes differ): which one to score
/// is not for the report to guess, so it refuses and names both.
fn check_one_cell_per_seed(cells_dir: &Path, cells: &[CellScore]) -> Result<()> {
    let mut seen: std::collections::BTreeMap<(&str, &str, &str, String, u64), &str> = Default::default();
    for c in cells {
        let key = (c.track.as_str(), c.dataset.as_str(), c.algorithm.as_str(), format!("{:?}", c.cost_limit), c.seed);
        if let Some(other) = seen.insert(key, &c.cell) {
            let kappa = c.cost_limit.map_or("—".to_string(), |k| k.to_string());
            return Err(Error::Invalid(format!(
                "{} holds two finished cells for track {}, dataset {}, algorithm {}, κ {kappa}, seed {}: {other} and {}; one was made under another config, dataset or binary: remove the stale folder",
                cells_dir.display(),
                c.track,
                c.dataset,
                c.algorithm,
                c.seed,
                c.cell
            )));
        }
    }
    Ok(())
}

/// The hashes of every cell that the benchmark's recipes and configs (paths relative to `base`)
/// give with this binary, or why they cannot be read from here.
fn current_cells(bench: &Benchmark, dir: &Path, base: Option<&Path>) -> Result<std::collections::BTreeSet<String>> {
    let every = BenchArgs {
        suite: String::new(),
        tracks: None,
        out: dir.to_path_buf(),
        seeds: None,
        recipes: None,
        algorithms: None,
        cost_limits: None,
        jobs: 1,
        final_episodes: None,
        collect_only: false,
        list_cells: false,
        cell: None,
    };
    Ok(planned_cells(bench, &every, base)?.into_iter().map(|c| c.hash).collect())
}

/// Reads `dir`'s benchmark file and finished cells and writes each track's `<track>.md`,
/// `<track>.csv` and `<track>.svg` to `out`; returns what it wrote. The benchmark's relative
/// paths start from the repository's `datasets/benchmark` for the embedded v1 (run from the
/// repository root), else from `dir`.
pub fn report(dir: &Path, out: &Path) -> Result<String> {
    let (text, bench) = read_benchmark(dir)?;
    let base = embedded_base(&bench.name, &text).unwrap_or_else(|| Some(dir.to_path_buf()));
    report_from(dir, out, &text, &bench, base.as_deref())
}

/// `dir/benchmark.toml`'s text, and the benchmark it holds.
fn read_benchmark(dir: &Path) -> Result<(String, Benchmark)> {
    let bench_path = dir.join("benchmark.toml");
    let text = std::fs::read_to_string(&bench_path)
        .map_err(|e| Error::Io { path: bench_path.display().to_string(), source: e })?;
    let bench = Benchmark::parse(&bench_path.display().to_string(), &text)?;
    Ok((text, bench))
}

/// [`report`] of `dir`, whose benchmark file holds `text` (parsed: `bench`), the benchmark's
/// relative paths starting from `base`.
fn report_from(dir: &Path, out: &Path, text: &str, bench: &Benchmark, base: Option<&Path>) -> Result<String> {
    let grids = bench.grids()?;
    let mut cells = Vec::new();
    let cells_dir = dir.join("cells");
    if let Ok(entries) = std::fs::read_dir(&cells_dir) {
        let mut paths: Vec<PathBuf> =
            entries.flatten().map(|e| e.path().join("score.json")).filter(|p| p.exists()).collect();
        paths.sort();
        for p in paths {
            let bytes = std::fs::read(&p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })?;
            cells.push(CellScore::parse(&p.display().to_string(), &bytes)?);
        }
    }
    // Cells of another budget than their track's (a changed `steps`) are not this benchmark's.
    let budget = |c: &CellScore| bench.track.iter().find(|t| t.name == c.track).map(|t| t.steps);
    let before = cells.len();
    cells.retain(|c| c.submitted || budget(c).is_none_or(|s| s == c.steps));
    let other_budget = before - cells.len();
    // A cell whose hash the benchmark's current recipes, configs and binary no longer give was
    // made under another of them (a config edited since): not this benchmark's, so left out.
    let (mut stale, mut unchecked) = (Vec::new(), None);
    match current_cells(bench, dir, base) {
        Ok(current) => (cells, stale) = cells.into_iter().partition(|c| c.submitted || current.contains(&c.cell)),
        Err(e) => unchecked = Some(e.to_string()),
    }
    check_one_cell_per_seed(&cells_dir, &cells)?;
    let refs = ReferenceScores::embedded()?;
    std::fs::create_dir_all(out).map_err(|e| Error::Write { path: out.display().to_string(), source: e })?;
    let same = dir.canonicalize().ok() == out.canonicalize().ok();
    // Two benches finishing together on one folder both write the tables: each waits for the
    // other's writes, and a file that already holds its bytes is left as it is.
    let write =
        |path: &Path, bytes: &[u8]| crate::output::write_shared(path, bytes, std::time::Duration::from_secs(60));
    if !same {
        write(&out.join("benchmark.toml"), text.as_bytes())?;
        for c in &cells {
            let json = serde_json::to_vec_pretty(c).map_err(|e| Error::Invalid(e.to_string()))?;
            let d = out.join("cells").join(&c.cell);
            std::fs::create_dir_all(&d).map_err(|e| Error::Write { path: d.display().to_string(), source: e })?;
            write(&d.join("score.json"), &json)?;
        }
    }
    let mut said = Vec::new();
    let seconds: f64 = cells.iter().map(|c| c.seconds).sum();
    for g in grids {
        let g = &g.with_submissions(&cells);
        let rows = leaderboard::rows(g, &cells);
        let placed = rows.iter().map(|r| r.cells.len()).sum::<usize>();
        write(&out.join(format!("{}.md", g.name)), leaderboard::markdown(g, &rows, &refs, &bench.name).as_bytes())?;
        write(&out.join(format!("{}.csv", g.name)), leaderboard::csv(g, &rows, &refs, &bench.name).as_bytes())?;
        write(&out.join(format!("{}.svg", g.name)), leaderboard::svg(g, &rows, &refs)?.as_bytes())?;
        let missing = rows.iter().filter(|r| !r.complete()).count();
        said.push(format!("{}: {placed} cells, {} rows, {missing} incomplete", g.name, rows.len()));
        for d in leaderboard::unplaced(g, &cells) {
            said.push(format!("{}: cells of dataset `{d}`, which the benchmark file does not list, left out", g.name));
        }
    }
    if other_budget > 0 {
        said.push(format!("{other_budget} cells trained for another budget than their track's `steps` left out"));
    }
    if let Some(first) = stale.first().map(|c| &c.cell) {
        said.push(format!(
            "{} cells made under another recipe, config or binary than the benchmark's current ones left out ({first}{}; `offsafe bench --list-cells` names the current cells)",
            stale.len(),
            if stale.len() > 1 { ", …" } else { "" }
        ));
    }
    if let Some(why) = unchecked {
        said.push(format!(
            "cells not checked against the benchmark's recipes and configs, which cannot be read from here ({why}): a cell made under an edited config is scored as if current"
        ));
    }
    said.push(format!(
        "{} cells took {:.0} s in all (each on one worker); wrote {}",
        cells.len(),
        seconds,
        out.display()
    ));
    Ok(said.join("\n"))
}
