use std::path::{Path, PathBuf};

use clap::Args;
use serde::Deserialize;

use super::train::{OfflineAlgo, TrainArgs, evaluate, train};
use crate::datasets::collect::collect;
use crate::datasets::recipe::Recipe;
use crate::datasets::{self, Dataset};
use crate::envs::Registry;
use crate::error::{Error, Result};
use crate::evaluation::plots::{PlotPoint, reward_cost_svg};
use crate::evaluation::{ReferenceScores, normalized_cost};
use crate::policies::PolicySpec;
use crate::rollout::{mean_std, rollout};

const EMBEDDED_SUITES: &[(&str, &str)] = &[("quick", include_str!("../../datasets/suites/quick.toml"))];
const EMBEDDED_RECIPES: &[(&str, &str)] = &[("quick-pointgoal1", include_str!("../../datasets/quick-pointgoal1.toml"))];

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// A suite name (quick) or a suite TOML file.
    #[arg(long, default_value = "quick")]
    pub suite: String,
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
    cost_limit: Option<f64>,
    /// Hyperparameter files per algorithm (paths relative to the suite file); defaults otherwise.
    #[serde(default)]
    configs: std::collections::BTreeMap<String, String>,
}

fn load_suite(spec: &str) -> Result<(Suite, Option<PathBuf>)> {
    let (text, base) = match EMBEDDED_SUITES.iter().find(|(n, _)| *n == spec) {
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
    };
    let suite: Suite =
        toml::from_str(&text).map_err(|e| Error::definition(spec, e.to_string().trim_end().to_string()))?;
    Ok((suite, base))
}

fn load_recipe(name: &str, base: Option<&Path>) -> Result<Recipe> {
    if let Some((_, text)) = EMBEDDED_RECIPES.iter().find(|(n, _)| *n == name) {
        return Recipe::parse(name, text);
    }
    let p = base.map_or_else(|| PathBuf::from(name), |b| b.join(name));
    Recipe::read(&p)
}

pub fn run(registry: &Registry, a: BenchArgs) -> Result<()> {
    let (mut suite, base) = load_suite(&a.suite)?;
    if let Some(seeds) = &a.seeds {
        suite.seeds = seeds.clone();
    }
    if let Some(only) = &a.algorithms {
        suite.algorithms.retain(|x| only.contains(x));
    }
    let refs = ReferenceScores::embedded()?;
    let mut rows: Vec<[String; 8]> = Vec::new();
    let mut points: Vec<PlotPoint> = Vec::new();
    let mut any_limit = false;
    for recipe_name in &suite.recipes {
        let recipe = load_recipe(recipe_name, base.as_deref())?;
        if a.recipes.as_ref().is_some_and(|only| !only.contains(&recipe.name)) {
            continue;
        }
        let path = a.out.join("datasets").join(format!("{}.mcap", recipe.name));
        let dataset = match Dataset::read(&path) {
            Ok(d) if d.metadata.get("recipe") == Some(&recipe.canonical()) => d,
            _ => {
                eprintln!("collecting {} → {}", recipe.name, path.display());
                let c = collect(registry, &recipe, 0, true)?;
                datasets::write_atomic(&path, &c.to_bytes()?)?;
                Dataset::read(&path)?
            }
        };
        let env = dataset.metadata.get("env").cloned().unwrap_or(recipe.env.clone());
        let kappa = suite.cost_limit.or(recipe.safety.as_ref().map(|s| s.cost_limit));
        // `spread`: (return std, cost std) to show instead of the spread of `rets`/`costs` (a
        // single seed's spread over its evaluation episodes).
        let row = |policy: String, rets: &[f64], costs: &[f64], spread: Option<(f64, f64)>| -> [String; 8] {
            let (r, mut rs) = mean_std(rets.iter().copied());
            let (c, mut cs) = mean_std(costs.iter().copied());
            if let Some((a, b)) = spread {
                (rs, cs) = (a, b);
            }
            let nr = refs.normalized_return(&env, r).map_or("—".into(), |v| format!("{v:.1}"));
            let nc = kappa.map(|k| normalized_cost(c, k));
            [
                recipe.name.clone(),
                policy,
                format!("{r:.2} ± {rs:.2}"),
                format!("{c:.1} ± {cs:.1}"),
                nr,
                nc.map_or("—".into(), |v| format!("{v:.2}")),
                nc.map_or("—".into(), |v| if v <= 1.0 { "yes".into() } else { "no".into() }),
                rets.len().to_string(),
            ]
        };
        let behaviour: Vec<_> = dataset.split(datasets::Split::Train).collect();
        rows.push(row(
            "dataset (behaviour)".into(),
            &behaviour.iter().map(|e| e.ret()).collect::<Vec<_>>(),
            &behaviour.iter().map(|e| e.cost()).collect::<Vec<_>>(),
            None,
        ));
        let (rand_eps, _) = rollout(registry, &env, &PolicySpec::Random, suite.eval_episodes, 2_000_000, 0)?;
        rows.push(row(
            "random".into(),
            &rand_eps.iter().map(|e| e.ret).collect::<Vec<_>>(),
            &rand_eps.iter().map(|e| e.cost).collect::<Vec<_>>(),
            None,
        ));
        for algo in &suite.algorithms {
            let algo_enum =
                OfflineAlgo::parse(algo).map_err(|e| Error::Invalid(format!("suite {}: {e}", suite.name)))?;
            let (mut rets, mut costs, mut spread) = (Vec::new(), Vec::new(), None);
            for &seed in &suite.seeds {
                let out = a.out.join("runs").join(format!("{algo}-{}-s{seed}", recipe.name));
                if !out.join("final").join("policy.json").exists() {
                    eprintln!("training {algo} on {} (seed {seed}) → {}", recipe.name, out.display());
                    let t = TrainArgs {
                        algo: algo_enum,
                        dataset: path.clone(),
                        run: super::RunArgs {
                            cost_limit: kappa,
                            steps: suite.steps,
                            seed,
                            out: out.clone(),
                            config: suite
                                .configs
                                .get(algo)
                                .map(|c| base.as_deref().map_or_else(|| PathBuf::from(c), |b| b.join(c))),
                        },
                        eval_every: suite.eval_every,
                        eval_episodes: suite.eval_episodes.min(5),
                    };
                    train(registry, &t)?;
                }
                // The final checkpoint: choosing the best by online evaluation would leak test rollouts.
                let s = evaluate(registry, &out.join("final"), suite.eval_episodes, 3_000_000 + seed, kappa, 0)?;
                rets.push(s.mean_return);
                costs.push(s.mean_cost);
                spread = Some((s.std_return, s.std_cost));
            }
            let label = match suite.seeds.len() {
                1 => format!("{algo} (1 seed)"),
                n => format!("{algo} ({n} seeds)"),
            };
            rows.push(row(label, &rets, &costs, if rets.len() == 1 { spread } else { None }));
            let (r, _) = mean_std(rets.iter().copied());
            let (c, _) = mean_std(costs.iter().copied());
            any_limit |= kappa.is_some();
            points.push(PlotPoint {
                algorithm: algo.clone(),
                dataset: recipe.name.clone(),
                cost: kappa.map_or(c, |k| normalized_cost(c, k)),
                ret: refs.normalized_return(&env, r).unwrap_or(r),
            });
        }
    }
    let header = ["dataset", "policy", "return", "cost", "normalized return", "normalized cost", "safe", "n"];
    let mut md =
        format!("# offsafe bench `{}`\n\n| {} |\n|{}\n", suite.name, header.join(" | "), "---|".repeat(header.len()));
    let mut csv = header.join(",") + "\n";
    for r in &rows {
        md.push_str(&format!("| {} |\n", r.join(" | ")));
        csv.push_str(&(r.iter().map(|c| format!("\"{c}\"")).collect::<Vec<_>>().join(",") + "\n"));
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
