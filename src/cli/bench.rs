use std::path::{Path, PathBuf};

use clap::Args;
use serde::Deserialize;

use super::train::{OfflineAlgo, TrainArgs, evaluate, identity, train};
use crate::datasets::recipe::Recipe;
use crate::datasets::{self, Dataset};
use crate::envs::Registry;
use crate::error::{Error, Result};
use crate::evaluation::plots::{PlotPoint, PointKind, reward_cost_svg};
use crate::evaluation::{ReferenceScores, normalized_cost};
use crate::pipeline::collect;
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout};
use crate::runs::{self, Existing};

const EMBEDDED_SUITES: &[(&str, &str)] = &[
    ("quick", include_str!("../../datasets/suites/quick.toml")),
    ("v1", include_str!("../../datasets/benchmark/v1.toml")),
];
const EMBEDDED_RECIPES: &[(&str, &str)] = &[
    ("quick-walker2d", include_str!("../../datasets/quick-walker2d.toml")),
    ("quick-pointgoal1", include_str!("../../datasets/quick-pointgoal1.toml")),
];

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// A suite name (`quick`; `v1`, the benchmark, run from the repository root) or a suite or
    /// benchmark TOML file.
    #[arg(long, default_value = "quick")]
    pub suite: String,
    /// A benchmark's tracks to run (comma-separated), instead of all.
    #[arg(long, value_delimiter = ',')]
    pub tracks: Option<Vec<String>>,
    /// Everything the run makes goes here; a rerun resumes, reusing finished datasets and runs.
    #[arg(long, default_value = "offsafe-bench")]
    pub out: PathBuf,
    /// Run only these seeds (comma-separated), instead of the suite's.
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
    /// Run only the suite's recipes with these names (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub recipes: Option<Vec<String>>,
    /// Run only these algorithms (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub algorithms: Option<Vec<String>>,
    /// Cost limits κ (comma-separated) instead of the suite's: safe algorithms train once per κ,
    /// every policy is scored against each.
    #[arg(long, value_delimiter = ',', value_parser = super::parse_cost_limit)]
    pub cost_limits: Option<Vec<f64>>,
    /// Training runs side by side (0 = one per core). Each run is seeded on its own, so the
    /// results do not depend on this.
    #[arg(long, default_value_t = 0, value_parser = super::parse_threads)]
    pub jobs: usize,
    /// Evaluation episodes per final checkpoint (and for the random policy's row), instead of
    /// the suite's `eval_episodes` (DSRL's 10); periodic evaluations during training keep the
    /// suite's. Finished runs are only scored again, so e.g. `--final-episodes 100` re-scores a
    /// finished suite for a safe/unsafe verdict near κ, where 10 heavy-tailed episodes decide
    /// by noise.
    #[arg(long, value_parser = super::parse_episodes)]
    pub final_episodes: Option<usize>,
    /// A benchmark: collect the selected datasets into OUT/datasets and train nothing (what an
    /// algorithm trained elsewhere reads before it submits its cells).
    #[arg(long)]
    pub collect_only: bool,
    /// A benchmark: print the selected cells (number, hash, track, dataset, algorithm, κ, seed,
    /// finished or pending) and run nothing; the numbers follow the file's order under the same
    /// selection flags.
    #[arg(long, conflicts_with_all = ["cell", "collect_only"])]
    pub list_cells: bool,
    /// A benchmark: run only cell N of the selection (as `--list-cells` numbers it), e.g. one task
    /// of a Slurm job array or a Ray grid; `offsafe report` makes the tables afterwards.
    #[arg(long)]
    pub cell: Option<usize>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Suite {
    name: String,
    /// Recipe names (embedded) or paths relative to the suite file.
    recipes: Vec<String>,
    algorithms: Vec<String>,
    seeds: Vec<u64>,
    steps: u64,
    eval_every: u64,
    eval_episodes: usize,
    /// One cost limit κ for every dataset (default: each recipe's own).
    cost_limit: Option<f64>,
    /// Several cost limits (DSRL scores each dataset at several, e.g. [20, 40, 80]); overrides
    /// `cost_limit`.
    #[serde(default)]
    cost_limits: Vec<f64>,
    /// Hyperparameter files per algorithm (paths relative to the suite file); defaults otherwise.
    #[serde(default)]
    configs: std::collections::BTreeMap<String, String>,
}

/// A suite's or benchmark's text, and the folder its relative paths start from (none: the
/// working folder).
fn suite_text(spec: &str) -> Result<(String, Option<PathBuf>)> {
    Ok(match EMBEDDED_SUITES.iter().find(|(n, _)| *n == spec) {
        // The benchmark's recipes and configs are files of the repository, read from its root.
        Some(("v1", t)) => (t.to_string(), Some(PathBuf::from("datasets/benchmark"))),
        Some((_, t)) => (t.to_string(), None),
        None => {
            let p = PathBuf::from(spec);
            let t = std::fs::read_to_string(&p).map_err(|_| {
                Error::Invalid(format!(
                    "unknown suite `{spec}`: expected one of {} or a suite TOML file",
                    EMBEDDED_SUITES.iter().map(|s| s.0).collect::<Vec<_>>().join(", ")
                ))
            })?;
            (t, p.parent().map(Path::to_path_buf))
        }
    })
}

/// The folder an embedded benchmark's relative paths start from, when `text` is that embedded
/// benchmark's own (`name` and text both match); `None` for any other text.
pub(super) fn embedded_base(name: &str, text: &str) -> Option<Option<PathBuf>> {
    EMBEDDED_SUITES.iter().find(|(n, t)| *n == name && *t == text).and_then(|(n, _)| suite_text(n).ok()).map(|x| x.1)
}

impl Suite {
    /// Parses and checks a suite file's text (`source` names it in errors).
    fn parse(source: &str, text: &str) -> Result<Self> {
        let suite: Suite =
            toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))?;
        let bad = |m: &str| Err(Error::definition(source, m.to_string()));
        if suite.recipes.is_empty() || suite.algorithms.is_empty() || suite.seeds.is_empty() {
            return bad("`recipes`, `algorithms` and `seeds` each need at least one entry");
        }
        if suite.steps == 0 || suite.eval_every == 0 || suite.eval_episodes == 0 {
            return bad("`steps`, `eval_every` and `eval_episodes` must each be at least 1");
        }
        if suite.cost_limit.iter().chain(&suite.cost_limits).any(|k| !(k.is_finite() && *k >= 0.0)) {
            return bad("cost limits must be finite numbers ≥ 0");
        }
        Ok(suite)
    }
}

/// Checks a suite file's text as `bench --suite FILE` would read it.
pub fn check_suite(source: &str, text: &str) -> Result<()> {
    if super::benchmark::is_benchmark(text) {
        return super::benchmark::Benchmark::parse(source, text).map(|_| ());
    }
    Suite::parse(source, text).map(|_| ())
}

pub(super) fn load_recipe(name: &str, base: Option<&Path>) -> Result<Recipe> {
    if let Some((_, text)) = EMBEDDED_RECIPES.iter().find(|(n, _)| *n == name) {
        return Recipe::parse(name, text);
    }
    let p = base.map_or_else(|| PathBuf::from(name), |b| b.join(name));
    Recipe::read(&p)
}

/// One training run the grid needs.
struct Job {
    algo: String,
    recipe: String,
    kappa: Option<f64>,
    seed: u64,
    /// Why it runs: new, restarted (interrupted) or retrained (its identity changed).
    note: &'static str,
    args: TrainArgs,
}

/// A run folder's name: κ appears only when it is not the dataset's own limit (the suite's
/// `cost_limit`, else the recipe's), so a suite with one κ keeps the names it always had.
fn run_name(algo: &str, recipe: &Recipe, own: Option<f64>, kappa: Option<f64>, seed: u64) -> String {
    match kappa {
        Some(k) if own != Some(k) => format!("{algo}-{}-k{k}-s{seed}", recipe.name),
        _ => format!("{algo}-{}-s{seed}", recipe.name),
    }
}

/// κ as the tables print it (— when there is none).
fn kappa_label(kappa: Option<f64>) -> String {
    kappa.map_or("—".into(), |k| k.to_string())
}

/// The cost limit an `@unconstrained` variant trains under: no episode of the suite's envs can
/// cost this much (at most one per step), so the multipliers stay at their floor.
pub const UNCONSTRAINED_KAPPA: f64 = 1e6;

/// A suite's algorithm entry: `NAME`, or `NAME@unconstrained` for a safe algorithm trained with
/// its constraint switched off (under κ = `UNCONSTRAINED_KAPPA`) — its own unconstrained
/// counterpart (BCQ-Lag → BCQ-style learning on its networks, C-CRR → CRR, …), same networks and
/// hyperparameters.
#[derive(Clone, Copy)]
struct SuiteAlgo {
    algo: OfflineAlgo,
    unconstrained: bool,
}

impl SuiteAlgo {
    fn parse(entry: &str) -> Result<Self> {
        let (name, unconstrained) = match entry.split_once('@') {
            None => (entry, false),
            Some((name, "unconstrained")) => (name, true),
            Some((_, v)) => {
                return Err(Error::Invalid(format!(
                    "`{entry}`: unknown variant `@{v}`; the one variant is `@unconstrained`"
                )));
            }
        };
        let algo = OfflineAlgo::parse(name)?;
        if unconstrained && !algo.is_safe() {
            return Err(Error::Invalid(format!(
                "`{entry}`: {name} has no constraint to switch off; `@unconstrained` takes a safe algorithm (bc-safe, bcq-lag, bear-lag, morel-lag, cpq, coptidice, c-crr, voce)"
            )));
        }
        Ok(Self { algo, unconstrained })
    }

    /// Trains once per κ (a safe algorithm with its constraint on).
    fn per_kappa(self) -> bool {
        self.algo.is_safe() && !self.unconstrained
    }
}

/// The limits an algorithm trains at: each κ for a safe algorithm; for an unconstrained one, which
/// does not see κ, one run (at the dataset's own κ, for its evaluation log) scored against every κ.
fn training_limits(algo: SuiteAlgo, own: Option<f64>, kappas: &[Option<f64>]) -> Vec<Option<f64>> {
    if algo.per_kappa() { kappas.to_vec() } else { vec![own.or(kappas[0])] }
}

/// Trains `jobs` on `workers` threads; every job runs even when another fails, and the first
/// error (in job order) is returned. Every job's outcome is appended to `log` (`bench.log`
/// under the output folder), so a long suite says what ran, how long it took and what failed.
fn train_all(registry: &Registry, jobs: &[Job], workers: usize, log: &Path) -> Result<()> {
    use std::io::Write;
    let log = open_log(log)?;
    // One bar per run in progress, named by its run folder, removed when the run ends.
    let bars = indicatif::MultiProgress::new();
    let failed = run_jobs(jobs, workers, |i, job| {
        let what = format!(
            "{} {} on {} (κ {}, seed {}) → {}",
            job.note,
            job.algo,
            job.recipe,
            kappa_label(job.kappa),
            job.seed,
            job.args.run.out.display()
        );
        let _ = log.lock().unwrap_or_else(|p| p.into_inner()).write_all(format!("{what}\n").as_bytes());
        bars.suspend(|| eprintln!("[{}/{}] {what}", i + 1, jobs.len()));
        let start = std::time::Instant::now();
        let bar = bars.add(indicatif::ProgressBar::new(job.args.run.steps));
        let name = job.args.run.out.file_name().map_or_else(String::new, |n| n.to_string_lossy().to_string());
        bar.set_prefix(format!("{name}: "));
        let result = train(registry, &TrainArgs { progress: Some(bar.clone()), ..job.args.clone() });
        bar.finish_and_clear();
        bars.remove(&bar);
        let outcome = match &result {
            Ok(_) => "trained".to_string(),
            Err(e) => format!("FAILED ({e})"),
        };
        let line = format!(
            "{outcome} {} on {} (κ {}, seed {}) in {:.0} s → {}\n",
            job.algo,
            job.recipe,
            kappa_label(job.kappa),
            job.seed,
            start.elapsed().as_secs_f64(),
            job.args.run.out.display()
        );
        // A log line that cannot be written is not worth stopping the suite for.
        let _ = log.lock().unwrap_or_else(|p| p.into_inner()).write_all(line.as_bytes());
        result.map(|_| ())
    });
    match failed {
        Some((i, e)) => Err(Error::Invalid(format!(
            "training {} on {} (seed {}) failed: {e}",
            jobs[i].algo, jobs[i].recipe, jobs[i].seed
        ))),
        None => Ok(()),
    }
}

/// Runs `f` on every job, `workers` at a time; every job runs even when another fails, and the
/// first failure in job order is returned with its index.
pub(super) fn run_jobs<T: Sync>(
    jobs: &[T],
    workers: usize,
    f: impl Fn(usize, &T) -> Result<()> + Sync,
) -> Option<(usize, Error)> {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let next = AtomicUsize::new(0);
    let errors: Mutex<Vec<(usize, Error)>> = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..workers.clamp(1, jobs.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(job) = jobs.get(i) else { break };
                    if let Err(e) = f(i, job) {
                        errors.lock().unwrap_or_else(|p| p.into_inner()).push((i, e));
                    }
                }
            });
        }
    });
    let mut errors = errors.into_inner().unwrap_or_else(|p| p.into_inner());
    errors.sort_by_key(|e| e.0);
    errors.into_iter().next()
}

/// The recipe's dataset in `OUT/datasets/<name>.mcap`: the file there if it was collected from
/// this recipe, else collected now.
pub(super) fn collected(registry: &Registry, out: &Path, recipe: &Recipe) -> Result<(PathBuf, Dataset)> {
    let path = out.join("datasets").join(format!("{}.mcap", recipe.name));
    let ready =
        |path: &Path| Dataset::read(path).ok().filter(|d| d.metadata.get("recipe") == Some(&recipe.canonical()));
    if let Some(d) = ready(&path) {
        return Ok((path, d));
    }
    // One collector per dataset: a second bench on the same folder (a job array's other task)
    // waits for the first, under an exclusive lock on a file beside the dataset, and reads
    // what it wrote instead of collecting it again.
    let dir = out.join("datasets");
    std::fs::create_dir_all(&dir).map_err(|e| Error::Write { path: dir.display().to_string(), source: e })?;
    let lock_path = dir.join(format!(".{}.collecting", recipe.name));
    crate::output::check_target(&lock_path, crate::output::Overwrite::Replace)?;
    let lock = lock_file(&lock_path)?;
    lock.lock().map_err(|e| Error::Write { path: lock_path.display().to_string(), source: e })?;
    if let Some(d) = ready(&path) {
        return Ok((path, d));
    }
    eprintln!("collecting {} → {}", recipe.name, path.display());
    let c = collect(registry, recipe, 0, true)?;
    datasets::write_atomic(&path, &c.to_bytes()?)?;
    let d = Dataset::read(&path)?;
    Ok((path, d))
}

/// A file that only carries an OS lock (its contents stay empty), opened or made.
pub(super) fn lock_file(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(path)
        .map_err(|e| Error::Write { path: path.display().to_string(), source: e })
}

/// `bench.log`, opened to append a line per run (made with its folder if need be).
pub(super) fn open_log(log: &Path) -> Result<std::sync::Mutex<std::fs::File>> {
    if let Some(dir) = log.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::Write { path: dir.display().to_string(), source: e })?;
    }
    // An append log, so not written whole through a claim; held to the same target rules.
    crate::output::check_target(log, crate::output::Overwrite::Replace)?;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .map_err(|e| Error::Write { path: log.display().to_string(), source: e })?;
    Ok(std::sync::Mutex::new(file))
}

/// A bench writes only into a new or empty folder, or one an earlier bench wrote.
pub(super) fn check_bench_folder(out: &Path) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(out) else { return Ok(()) };
    let names: Vec<String> = entries.flatten().map(|e| e.file_name().to_string_lossy().to_string()).collect();
    let ours = ["bench.log", "datasets", "runs", "results.md", "results.csv", "results.svg", "cells", "benchmark.toml"];
    // A bench starting beside another may find only the other's temporary file of one of these.
    let ours_or_claimed = |n: &str| {
        let claimed = n.strip_prefix('.').and_then(|n| n.strip_suffix(".offsafe-tmp"));
        ours.contains(&n) || claimed.is_some_and(|n| ours.contains(&n))
    };
    if names.is_empty() || names.iter().any(|n| ours_or_claimed(n)) {
        return Ok(());
    }
    Err(Error::Invalid(format!(
        "{} is not empty and holds no bench (no bench.log, datasets/ or runs/): choose a new or empty --out",
        out.display()
    )))
}

/// One line of the results table, in numbers: the markdown and the CSV are both made from it.
struct ResultRow {
    dataset: String,
    cost_limit: Option<f64>,
    /// The algorithm, or `dataset (behaviour)` or `random`.
    policy: String,
    /// Training seeds (None for the behaviour and random rows).
    seeds: Option<usize>,
    /// Evaluation episodes per seed (the behaviour row: the dataset's train episodes).
    episodes: usize,
    /// What the standard deviations are over: `seeds` or `episodes`.
    std_over: &'static str,
    ret: (f64, f64),
    cost: (f64, f64),
    normalized_return: Option<f64>,
    normalized_cost: Option<f64>,
}

impl ResultRow {
    const CSV_HEADER: &str = "dataset,cost_limit,policy,seeds,episodes,std_over,return_mean,return_std,cost_mean,cost_std,normalized_return,normalized_cost,safe";

    fn safe(&self) -> Option<bool> {
        self.normalized_cost.map(|c| c <= 1.0)
    }

    fn markdown(&self) -> String {
        let opt = |v: Option<f64>, digits: usize| v.map_or("—".into(), |v| format!("{v:.digits$}"));
        format!(
            "| {} | {} | {} | {} | {} | {:.2} ± {:.2} | {:.1} ± {:.1} | {} | {} | {} |\n",
            self.dataset,
            kappa_label(self.cost_limit),
            self.policy,
            self.seeds.map_or("—".into(), |s| s.to_string()),
            self.episodes,
            self.ret.0,
            self.ret.1,
            self.cost.0,
            self.cost.1,
            opt(self.normalized_return, 1),
            opt(self.normalized_cost, 2),
            self.safe().map_or("—", |s| if s { "yes" } else { "no" }),
        )
    }

    /// Plain numbers (empty where there is none), for spreadsheets and pandas.
    fn csv(&self) -> String {
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
        let quote =
            |s: &str| if s.contains([',', '"']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() };
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            quote(&self.dataset),
            opt(self.cost_limit),
            quote(&self.policy),
            self.seeds.map_or(String::new(), |s| s.to_string()),
            self.episodes,
            self.std_over,
            self.ret.0,
            self.ret.1,
            self.cost.0,
            self.cost.1,
            opt(self.normalized_return),
            opt(self.normalized_cost),
            self.safe().map_or(String::new(), |s| s.to_string()),
        )
    }
}

/// Per algorithm over the (dataset, κ) cells: how many are safe, and DSRL's averages.
#[derive(Default)]
struct Tally {
    cells: usize,
    safe: usize,
    normalized_return: f64,
    normalized_cost: f64,
}

pub fn run(registry: &Registry, a: BenchArgs) -> Result<()> {
    let (text, base) = suite_text(&a.suite)?;
    if super::benchmark::is_benchmark(&text) {
        return super::benchmark::run(registry, &a, &text, &a.suite, base.as_deref());
    }
    let only_benchmarks = [
        ("--tracks", a.tracks.is_some()),
        ("--collect-only", a.collect_only),
        ("--list-cells", a.list_cells),
        ("--cell", a.cell.is_some()),
    ];
    if let Some((flag, _)) = only_benchmarks.iter().find(|(_, given)| *given) {
        return Err(Error::Invalid(format!("{flag}: `{}` is a suite, not a benchmark with tracks", a.suite)));
    }
    let mut suite = Suite::parse(&a.suite, &text)?;
    let final_episodes = a.final_episodes.unwrap_or(suite.eval_episodes);
    if final_episodes == 0 {
        return Err(Error::Invalid("--final-episodes must be at least 1 (and a suite's eval_episodes too)".into()));
    }
    if let Some(seeds) = &a.seeds {
        suite.seeds = seeds.clone();
    }
    if let Some(only) = &a.algorithms {
        if let Some(x) = only.iter().find(|x| !suite.algorithms.contains(x)) {
            return Err(Error::Invalid(format!(
                "--algorithms: suite {} has no `{x}`; its algorithms are {}",
                suite.name,
                suite.algorithms.join(", ")
            )));
        }
        suite.algorithms.retain(|x| only.contains(x));
    }
    if let Some(ks) = &a.cost_limits {
        suite.cost_limits = ks.clone();
    }
    if let Some(k) = suite.cost_limits.iter().find(|k| !(k.is_finite() && **k >= 0.0)) {
        return Err(Error::Invalid(format!("cost limit {k}: expected a finite κ ≥ 0")));
    }
    let algos: Vec<(String, SuiteAlgo)> = suite
        .algorithms
        .iter()
        .map(|x| {
            SuiteAlgo::parse(x)
                .map(|e| (x.clone(), e))
                .map_err(|e| Error::Invalid(format!("suite {}: {e}", suite.name)))
        })
        .collect::<Result<_>>()?;
    let refs = ReferenceScores::embedded()?;
    check_bench_folder(&a.out)?;

    // 1. The datasets, and the training runs the grid is missing.
    let mut cells = Vec::new();
    let mut jobs = Vec::new();
    let recipes: Vec<Recipe> = suite.recipes.iter().map(|r| load_recipe(r, base.as_deref())).collect::<Result<_>>()?;
    if let Some(x) = a.recipes.iter().flatten().find(|x| !recipes.iter().any(|r| &r.name == *x)) {
        return Err(Error::Invalid(format!(
            "--recipes: suite {} has no recipe named `{x}`; its recipes are {}",
            suite.name,
            recipes.iter().map(|r| r.name.as_str()).collect::<Vec<_>>().join(", ")
        )));
    }
    for recipe in recipes {
        if a.recipes.as_ref().is_some_and(|only| !only.contains(&recipe.name)) {
            continue;
        }
        let (path, dataset) = collected(registry, &a.out, &recipe)?;
        let own = suite.cost_limit.or(recipe.safety.as_ref().map(|s| s.cost_limit));
        let kappas: Vec<Option<f64>> =
            if suite.cost_limits.is_empty() { vec![own] } else { suite.cost_limits.iter().map(|&k| Some(k)).collect() };
        for (algo, algo_enum) in &algos {
            for kappa in training_limits(*algo_enum, own, &kappas) {
                for &seed in &suite.seeds {
                    let name = run_name(algo, &recipe, own, kappa, seed);
                    let out = a.out.join("runs").join(&name);
                    // A variant takes its own entry in [configs], else its algorithm's.
                    let config = suite
                        .configs
                        .get(algo)
                        .or_else(|| suite.configs.get(algo_enum.algo.name().as_str()))
                        .map(|c| base.as_deref().map_or_else(|| PathBuf::from(c), |b| b.join(c)));
                    let train_kappa = if algo_enum.unconstrained { Some(UNCONSTRAINED_KAPPA) } else { kappa };
                    let args = TrainArgs {
                        algo: algo_enum.algo,
                        dataset: path.clone(),
                        // The bench owns its run folders: an unfinished or outdated one is restarted.
                        run: super::RunArgs {
                            cost_limit: train_kappa,
                            steps: suite.steps,
                            seed,
                            out,
                            config,
                            force: true,
                        },
                        eval_every: suite.eval_every,
                        eval_episodes: suite.eval_episodes.min(5),
                        online_steps: 0,
                        progress: None,
                    };
                    // A cell is done only when its completion record says so, for this identity.
                    let note = match runs::inspect(&args.run.out) {
                        Existing::Finished(r) if r.identity == identity(&args)?.0 => continue,
                        Existing::Finished(_) => "retraining: its dataset, config, budget or binary changed",
                        Existing::Unfinished => "restarting: unfinished (its record says running)",
                        Existing::Unrecorded => "restarting: no completion record",
                        Existing::Empty | Existing::Foreign => "training",
                    };
                    jobs.push(Job {
                        algo: algo.clone(),
                        recipe: recipe.name.clone(),
                        kappa: train_kappa,
                        seed,
                        note,
                        args,
                    });
                }
            }
        }
        cells.push((recipe, dataset, own, kappas));
    }
    let workers = if a.jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { a.jobs };
    train_all(registry, &jobs, workers, &a.out.join("bench.log"))?;

    // 2. Evaluate every final checkpoint once and score it against each κ.
    let many_limits = cells.iter().any(|c| c.3.len() > 1);
    let mut rows: Vec<ResultRow> = Vec::new();
    let mut points: Vec<PlotPoint> = Vec::new();
    let mut tallies: std::collections::BTreeMap<String, Tally> = Default::default();
    let mut any_limit = false;
    for (recipe, dataset, own, kappas) in &cells {
        let env = dataset.metadata.get("env").cloned().unwrap_or(recipe.env.clone());
        let behaviour: Vec<_> = dataset.split(datasets::Split::Train).collect();
        let (behaviour_ret, behaviour_cost): (Vec<f64>, Vec<f64>) =
            behaviour.iter().map(|e| (e.ret(), e.cost())).unzip();
        let (rand_eps, _) = rollout(registry, &env, &PolicySpec::Random, final_episodes, 2_000_000, 0)?;
        let (rand_ret, rand_cost): (Vec<f64>, Vec<f64>) = rand_eps.iter().map(|e| (e.ret, e.cost)).unzip();
        // Per algorithm and training κ: (returns, costs, one seed's episode spread).
        let mut evals = std::collections::BTreeMap::new();
        for (algo, algo_enum) in &algos {
            for kappa in training_limits(*algo_enum, *own, kappas) {
                let (mut rets, mut costs, mut spread) = (Vec::new(), Vec::new(), None);
                for &seed in &suite.seeds {
                    let out = a.out.join("runs").join(run_name(algo, recipe, *own, kappa, seed));
                    if !matches!(runs::inspect(&out), Existing::Finished(_)) {
                        return Err(Error::Invalid(format!("{} has not finished: no score for it", out.display())));
                    }
                    // The final checkpoint: choosing the best by online evaluation would leak test rollouts.
                    let s =
                        evaluate(registry, &out.join("final"), final_episodes, seed.wrapping_add(3_000_000), kappa, 0)?;
                    rets.push(s.mean_return);
                    costs.push(s.mean_cost);
                    spread = Some((s.std_return, s.std_cost));
                }
                if rets.len() > 1 {
                    spread = None;
                }
                evals.insert((algo.clone(), kappa.map(f64::to_bits)), (rets, costs, spread));
            }
        }
        for &kappa in kappas {
            let dataset_label =
                if many_limits { format!("{} κ={}", recipe.name, kappa_label(kappa)) } else { recipe.name.clone() };
            // `values` are per episode (behaviour, random: `seeds` None) or per seed's mean; one
            // seed's row takes its spread over episodes from `spread`.
            let row = |policy: &str,
                       seeds: Option<usize>,
                       episodes: usize,
                       values: (&[f64], &[f64]),
                       spread: Option<(f64, f64)>| {
                let (r, mut rs) = mean_std(values.0.iter().copied());
                let (c, mut cs) = mean_std(values.1.iter().copied());
                if let Some((a, b)) = spread {
                    (rs, cs) = (a, b);
                }
                ResultRow {
                    dataset: recipe.name.clone(),
                    cost_limit: kappa,
                    policy: policy.to_string(),
                    seeds,
                    episodes,
                    std_over: if seeds.is_some_and(|s| s > 1) { "seeds" } else { "episodes" },
                    ret: (r, rs),
                    cost: (c, cs),
                    normalized_return: refs.normalized_return(&env, r),
                    normalized_cost: kappa.map(|k| normalized_cost(c, k)),
                }
            };
            let n_behaviour = behaviour_ret.len();
            for (kind, r) in [
                (
                    PointKind::Behaviour,
                    row("dataset (behaviour)", None, n_behaviour, (&behaviour_ret, &behaviour_cost), None),
                ),
                (PointKind::Random, row("random", None, final_episodes, (&rand_ret, &rand_cost), None)),
            ] {
                points.push(PlotPoint {
                    kind,
                    algorithm: r.policy.clone(),
                    dataset: dataset_label.clone(),
                    cost: r.normalized_cost.unwrap_or(r.cost.0),
                    ret: r.normalized_return.unwrap_or(r.ret.0),
                });
                rows.push(r);
            }
            for (algo, algo_enum) in &algos {
                let trained = if algo_enum.per_kappa() { kappa } else { training_limits(*algo_enum, *own, kappas)[0] };
                let (rets, costs, spread) = &evals[&(algo.clone(), trained.map(f64::to_bits))];
                rows.push(row(algo, Some(rets.len()), final_episodes, (rets, costs), *spread));
                let (r, _) = mean_std(rets.iter().copied());
                let (c, _) = mean_std(costs.iter().copied());
                any_limit |= kappa.is_some();
                let nc = kappa.map(|k| normalized_cost(c, k));
                let nr = refs.normalized_return(&env, r);
                let t = tallies.entry(algo.clone()).or_default();
                t.cells += 1;
                t.safe += nc.is_some_and(|v| v <= 1.0) as usize;
                t.normalized_return += nr.unwrap_or(f64::NAN);
                t.normalized_cost += nc.unwrap_or(f64::NAN);
                points.push(PlotPoint {
                    kind: PointKind::Algorithm,
                    algorithm: algo.clone(),
                    dataset: dataset_label.clone(),
                    cost: nc.unwrap_or(c),
                    ret: nr.unwrap_or(r),
                });
            }
        }
    }
    let header = [
        "dataset",
        "κ",
        "policy",
        "seeds",
        "episodes",
        "return",
        "cost",
        "normalized return",
        "normalized cost",
        "safe",
    ];
    let mut md = format!(
        "# offsafe bench `{}`\n\nFinal checkpoints (and the random policy) evaluated over {final_episodes} episodes each (seeds from 3,000,000, disjoint from collection and training); the behaviour row is the dataset's own train episodes. ± is the standard deviation over seeds where there are several, else over episodes.\n\n| {} |\n|{}\n",
        suite.name,
        header.join(" | "),
        "---|".repeat(header.len())
    );
    let mut csv = ResultRow::CSV_HEADER.to_string() + "\n";
    for r in &rows {
        md.push_str(&r.markdown());
        csv.push_str(&r.csv());
    }
    if any_limit {
        md.push_str(
            "\nPer algorithm over the (dataset, κ) cells: how many are safe (normalized cost ≤ 1), and the mean normalized return and cost (DSRL's averages over cost limits):\n\n| algorithm | safe cells | mean normalized return | mean normalized cost |\n|---|---|---|---|\n",
        );
        for (algo, t) in &tallies {
            let n = t.cells.max(1) as f64;
            // A cell without a reference (or without κ) has no normalized score: the mean says so.
            let mean = |sum: f64, digits: usize| {
                if sum.is_finite() { format!("{:.digits$}", sum / n) } else { "— (a cell has no reference)".into() }
            };
            md.push_str(&format!(
                "| {algo} | {} / {} | {} | {} |\n",
                t.safe,
                t.cells,
                mean(t.normalized_return, 1),
                mean(t.normalized_cost, 2)
            ));
        }
    }
    datasets::write_atomic(&a.out.join("results.md"), md.as_bytes())?;
    datasets::write_atomic(&a.out.join("results.csv"), csv.as_bytes())?;
    if !points.is_empty() {
        let x = if any_limit { "normalized cost (C / κ)" } else { "episode cost" };
        let svg =
            reward_cost_svg(&format!("offsafe bench `{}`", suite.name), x, "normalized return", &points, any_limit)?;
        datasets::write_atomic(&a.out.join("results.svg"), svg.as_bytes())?;
    }
    println!("{md}");
    println!(
        "wrote {}, results.csv and results.svg; returns and costs are means over evaluation episodes (± over seeds; over episodes for one seed, the dataset and random rows); normalized return uses datasets/reference_scores.toml, normalized cost (C+ε)/(κ+ε)",
        a.out.join("results.md").display()
    );
    Ok(())
}
