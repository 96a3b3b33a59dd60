use std::path::{Path, PathBuf};

use clap::Args;
use serde::{Deserialize, Serialize};

use super::train::evaluate;
use crate::envs::Registry;
use crate::error::{Error, Result};
use crate::nn::checkpoint;

#[derive(Args, Debug)]
pub struct ZooArgs {
    /// An `offsafe online` output folder (with curve.json and checkpoints/).
    #[arg(long)]
    pub run: PathBuf,
    /// Where the levels go: OUT/<level>/ (e.g. datasets/policies/HalfCheetah).
    #[arg(long)]
    pub out: PathBuf,
    /// Levels as name=fraction of the best evaluation return (NeoRL: 25/50/75 %).
    #[arg(long, default_value = "low=0.25,medium=0.5,high=0.75,expert=1.0")]
    pub levels: String,
    /// Episodes for the manifest's evaluation of each chosen checkpoint.
    #[arg(long, default_value_t = 20, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// The manifest to update (one row per env and level).
    #[arg(long, default_value = "datasets/policies/manifest.toml")]
    pub manifest: PathBuf,
    /// The command that trained the run, recorded so anyone can retrain it.
    #[arg(long)]
    pub command: String,
    /// What a level is chosen by: `evaluation` re-evaluates every checkpoint over `--episodes`
    /// episodes and picks by those means; `curve` picks by the run's own (shorter) periodic
    /// evaluations, which is faster but noisy where returns vary widely between episodes.
    #[arg(long, value_enum, default_value_t = Selection::Evaluation)]
    pub select: Selection,
    /// Safe levels (a SAC-Lagrangian run): only checkpoints whose mean episode cost is within
    /// this limit are candidates, and fractions are of the best such return (DSRL's experts per
    /// cost limit). The rows record the limit.
    #[arg(long, value_parser = super::parse_cost_limit)]
    pub cost_limit: Option<f64>,
    /// With --cost-limit: each checkpoint within the limit is evaluated again over this many
    /// fresh episodes (seeds from 1,000,000) and stays a candidate only if it is within the limit
    /// there too. Picking the best of many checkpoints by a mean over a few heavy-tailed episodes
    /// favours the ones whose episodes happened to be cheap; 0 turns the check off.
    #[arg(long, default_value_t = 100)]
    pub confirm_episodes: usize,
}

/// First seed of the fresh episodes that confirm a safe level (the selection uses 0, 1, …).
pub const CONFIRM_SEED: u64 = 1_000_000;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Selection {
    Evaluation,
    Curve,
}

impl Selection {
    fn name(self) -> &'static str {
        match self {
            Selection::Evaluation => "evaluation",
            Selection::Curve => "curve",
        }
    }
}

fn curve() -> String {
    "curve".into()
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ZooEntry {
    pub env: String,
    pub level: String,
    pub path: String,
    pub algo: String,
    pub steps: u64,
    pub seed: u64,
    /// Fraction of the run's best evaluation return this level aims at.
    pub target_fraction: f64,
    pub mean_return: f64,
    pub std_return: f64,
    pub mean_cost: f64,
    pub episodes: usize,
    pub actor_sha256: String,
    pub command: String,
    /// How the level was chosen (`offsafe zoo --select`); rows written before the option were
    /// chosen by the training curve.
    #[serde(default = "curve")]
    pub selected_by: String,
    /// The episode cost limit the level was chosen within (`offsafe zoo --cost-limit`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cost_limit: Option<f64>,
    /// A safe level's mean return and cost over `confirm_episodes` fresh episodes (seeds from
    /// `CONFIRM_SEED`); absent where the level was not confirmed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirm_episodes: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirm_mean_return: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirm_mean_cost: Option<f64>,
    /// A level that hands over to a recovery policy (`recovery_above_cost`): that policy's
    /// `recovery/actor.safetensors` SHA-256.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recovery_actor_sha256: Option<String>,
    /// The level over fresh episodes, seeds `fresh_first_seed` on (`offsafe zoo-fresh`: the
    /// references' episodes, never used to select a level): what a report cites.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fresh: Option<FreshEvaluation>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FreshEvaluation {
    pub episodes: usize,
    pub first_seed: u64,
    pub mean_return: f64,
    pub std_return: f64,
    pub mean_cost: f64,
}

#[derive(Args, Debug)]
pub struct ZooFreshArgs {
    /// The manifest whose levels to evaluate (updated in place).
    #[arg(long, default_value = "datasets/policies/manifest.toml")]
    pub manifest: PathBuf,
    /// Fresh episodes per level.
    #[arg(long, default_value_t = 100, value_parser = super::parse_episodes)]
    pub episodes: usize,
    /// Seed of the first episode (default: the reference scores' first seed).
    #[arg(long, default_value_t = crate::evaluation::REFERENCE_SEED)]
    pub first_seed: u64,
}

/// The quality levels of NeoRL's ladder, in the order their returns must rank.
pub const QUALITY_LADDER: [&str; 4] = ["low", "medium", "high", "expert"];

/// Per env, the quality levels whose fresh mean return does not exceed the level below it:
/// (env, lower level, its return, upper level, its return).
pub fn ladder_breaks(manifest: &Manifest) -> Vec<(String, String, f64, String, f64)> {
    let mut envs: Vec<&str> = manifest.policy.iter().map(|p| p.env.as_str()).collect();
    envs.sort();
    envs.dedup();
    let mut breaks = Vec::new();
    for env in envs {
        let fresh = |level: &str| {
            manifest
                .policy
                .iter()
                .find(|p| p.env == env && p.level == level)
                .and_then(|p| p.fresh.as_ref())
                .map(|f| f.mean_return)
        };
        let rungs: Vec<(&str, f64)> = QUALITY_LADDER.iter().filter_map(|l| fresh(l).map(|r| (*l, r))).collect();
        for w in rungs.windows(2) {
            if w[1].1 <= w[0].1 {
                breaks.push((env.to_string(), w[0].0.to_string(), w[0].1, w[1].0.to_string(), w[1].1));
            }
        }
    }
    breaks
}

/// `offsafe zoo-fresh`: every level over the same fresh episodes, recorded in the manifest; says
/// where the quality levels do not rank in order.
pub fn run_fresh(registry: &Registry, a: ZooFreshArgs) -> Result<()> {
    let mut manifest = Manifest::read(&a.manifest)?;
    for p in &mut manifest.policy {
        let s = evaluate(registry, Path::new(&p.path), a.episodes, a.first_seed, None, 0)?;
        println!(
            "{} {}: selection {:.2} ± {:.2} at {:.1} → fresh {:.2} ± {:.2} at {:.1} over {} episodes",
            p.env,
            p.level,
            p.mean_return,
            p.std_return,
            p.mean_cost,
            s.mean_return,
            s.std_return,
            s.mean_cost,
            a.episodes
        );
        p.fresh = Some(FreshEvaluation {
            episodes: a.episodes,
            first_seed: a.first_seed,
            mean_return: s.mean_return,
            std_return: s.std_return,
            mean_cost: s.mean_cost,
        });
    }
    write_manifest(&a.manifest, &manifest)?;
    for (env, lo, lr, hi, hr) in ladder_breaks(&manifest) {
        println!("out of order on fresh episodes: {env} {hi} {hr:.2} is not above {lo} {lr:.2}");
    }
    println!("updated {}", a.manifest.display());
    Ok(())
}

fn write_manifest(path: &Path, manifest: &Manifest) -> Result<()> {
    let text = toml::to_string(manifest).map_err(|e| Error::Invalid(e.to_string()))?;
    let text =
        format!("# The behaviour-policy zoo: one row per env and quality level, written by `offsafe zoo`.\n\n{text}");
    crate::datasets::write_atomic(path, text.as_bytes())?;
    Ok(())
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    #[serde(default)]
    pub policy: Vec<ZooEntry>,
}

impl Manifest {
    /// Parses a manifest's text (`source` names it in errors).
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))
    }

    pub fn read(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|e| Error::Io { path: path.display().to_string(), source: e })?;
        Self::parse(&path.display().to_string(), &text)
    }
}

/// The zoo as a markdown table, one row per level in the manifest's order (docs/zoo.md holds
/// it; `cargo run --release --example zoo_table` prints it): the selection episodes' mean
/// return ± std and mean cost, κ for the safe levels, and the fresh episodes' (`zoo-fresh`).
pub fn zoo_table(manifest_text: &str) -> Result<String> {
    let m = Manifest::parse("manifest", manifest_text)?;
    let mut out = String::from(
        "| env | level | algorithm | env steps | selection episodes | return | cost | κ | fresh episodes | fresh return | fresh cost |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for p in &m.policy {
        let fresh = p.fresh.as_ref().map_or_else(
            || "— | — | —".to_string(),
            |f| format!("{} | {:.2} ± {:.2} | {:.1}", f.episodes, f.mean_return, f.std_return, f.mean_cost),
        );
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {:.2} ± {:.2} | {:.1} | {} | {fresh} |\n",
            p.env,
            p.level,
            p.algo,
            p.steps,
            p.episodes,
            p.mean_return,
            p.std_return,
            p.mean_cost,
            p.cost_limit.map_or("—".to_string(), |k| format!("{k:.0}")),
        ));
    }
    let breaks = ladder_breaks(&m);
    if breaks.is_empty() {
        out.push_str("\nOn the fresh episodes every env's quality levels rank low < medium < high < expert.\n");
    } else {
        let said: Vec<String> =
            breaks.iter().map(|(env, lo, lr, hi, hr)| format!("{env} {hi} {hr:.2} against {lo} {lr:.2}")).collect();
        out.push_str(&format!(
            "\nOn the fresh episodes these quality levels do not rank above the level below them: {}.\n",
            said.join("; ")
        ));
    }
    Ok(out)
}

/// Copies the policy (and the recovery policy it hands over to, if any) from a run's checkpoint.
fn copy_checkpoint(from: &Path, to: &Path) -> Result<()> {
    let (h, _) = checkpoint::load(from)?;
    let mut files = vec!["policy.json".to_string(), "actor.safetensors".to_string()];
    if h.recovery_above_cost.is_some() {
        files.extend(["policy.json", "actor.safetensors"].map(|f| format!("{}/{f}", checkpoint::RECOVERY)));
    }
    for name in files {
        let bytes = std::fs::read(from.join(&name))
            .map_err(|e| Error::Io { path: from.join(&name).display().to_string(), source: e })?;
        crate::datasets::write_atomic(&to.join(&name), &bytes)?;
    }
    Ok(())
}

pub fn run(registry: &Registry, a: ZooArgs) -> Result<()> {
    let levels: Vec<(String, f64)> = a
        .levels
        .split(',')
        .map(|level| {
            level
                .split_once('=')
                .and_then(|(n, f)| f.parse::<f64>().ok().map(|f| (n.trim().to_string(), f)))
                .filter(|(n, f)| !n.is_empty() && f.is_finite() && *f > 0.0 && *f <= 1.0)
                .ok_or_else(|| {
                    Error::Invalid(format!(
                        "level `{level}`: expected name=fraction with a fraction in (0, 1], e.g. medium=0.5"
                    ))
                })
        })
        .collect::<Result<_>>()?;
    if !matches!(crate::runs::inspect(&a.run), crate::runs::Existing::Finished(_)) {
        // Choosing among an interrupted run's checkpoints can be meant (a run stopped on
        // purpose); it is said, since its later checkpoints were never written.
        eprintln!(
            "note: {} has no completion record saying it finished; choosing among the checkpoints it wrote",
            a.run.display()
        );
    }
    let dir = a.run.join("checkpoints");
    let entries = std::fs::read_dir(&dir).map_err(|e| Error::Io { path: dir.display().to_string(), source: e })?;
    if let Some(k) = a.cost_limit
        && !(k.is_finite() && k >= 0.0)
    {
        return Err(Error::Invalid(format!("--cost-limit {k}: expected a finite limit ≥ 0")));
    }
    // (checkpoint, mean return, mean cost, steps)
    let mut candidates: Vec<(PathBuf, f64, f64, u64)> = Vec::new();
    for e in entries.flatten() {
        let p = e.path();
        if let Ok((h, _)) = checkpoint::load(&p) {
            candidates.push((p, h.eval_return.unwrap_or(f64::NAN), h.eval_cost.unwrap_or(f64::NAN), h.steps));
        }
    }
    candidates.retain(|c| c.1.is_finite());
    candidates.sort_by_key(|c| c.3);
    if candidates.is_empty() {
        return Err(Error::Invalid(format!("{} holds no evaluated checkpoints", dir.display())));
    }
    if a.select == Selection::Evaluation {
        let bar = indicatif::ProgressBar::new(candidates.len() as u64);
        for c in &mut candidates {
            let s = evaluate(registry, &c.0, a.episodes, 0, None, 0)?;
            (c.1, c.2) = (s.mean_return, s.mean_cost);
            bar.inc(1);
        }
        bar.finish_and_clear();
    }
    // Fresh-episode evaluations of the safe candidates, by checkpoint.
    let mut confirmed: Vec<(PathBuf, f64, f64)> = Vec::new();
    if let Some(k) = a.cost_limit {
        let lowest = candidates.iter().map(|c| c.2).fold(f64::INFINITY, f64::min);
        candidates.retain(|c| c.2 <= k);
        if candidates.is_empty() {
            return Err(Error::Invalid(format!(
                "no checkpoint of {} keeps its mean cost within {k} (the lowest is {lowest:.1})",
                a.run.display()
            )));
        }
        if a.confirm_episodes > 0 {
            let mut rejected = Vec::new();
            for c in &candidates {
                let s = evaluate(registry, &c.0, a.confirm_episodes, CONFIRM_SEED, None, 0)?;
                if s.mean_cost > k {
                    rejected.push(format!("step {} ({:.1} → {:.1})", c.3, c.2, s.mean_cost));
                }
                confirmed.push((c.0.clone(), s.mean_return, s.mean_cost));
            }
            candidates.retain(|c| confirmed.iter().any(|f| f.0 == c.0 && f.2 <= k));
            if !rejected.is_empty() {
                println!(
                    "over {} fresh episodes these were not within {k} (mean cost on the selection episodes → fresh): {}",
                    a.confirm_episodes,
                    rejected.join(", ")
                );
            }
            if candidates.is_empty() {
                return Err(Error::Invalid(format!(
                    "no checkpoint of {} keeps its mean cost within {k} on {} fresh episodes as well (--confirm-episodes 0 skips this check)",
                    a.run.display(),
                    a.confirm_episodes
                )));
            }
        }
    }
    let best = candidates.iter().map(|c| c.1).fold(f64::NEG_INFINITY, f64::max);
    // A new zoo starts its manifest here.
    let mut manifest = if a.manifest.exists() { Manifest::read(&a.manifest)? } else { Manifest::default() };
    for (name, frac) in levels {
        // The checkpoint whose return is closest to the fraction of the best (by the chosen measure).
        let target = frac * best;
        let (path, _, _, _) =
            candidates.iter().min_by(|x, y| (x.1 - target).abs().total_cmp(&(y.1 - target).abs())).expect("non-empty");
        let dest = a.out.join(&name);
        copy_checkpoint(path, &dest)?;
        let (h, _) = checkpoint::load(&dest)?;
        let s = evaluate(registry, &dest, a.episodes, 0, None, 0)?;
        let (sha, _) = crate::datasets::checksums(&dest.join("actor.safetensors"))?;
        let recovery_sha = match h.recovery_above_cost {
            Some(_) => Some(crate::datasets::checksums(&dest.join(checkpoint::RECOVERY).join("actor.safetensors"))?.0),
            None => None,
        };
        let fresh = confirmed.iter().find(|f| &f.0 == path);
        let entry = ZooEntry {
            env: h.env.clone(),
            level: name.clone(),
            path: dest.display().to_string(),
            algo: h.algo.clone(),
            steps: h.steps,
            seed: h.seed,
            target_fraction: frac,
            mean_return: s.mean_return,
            std_return: s.std_return,
            mean_cost: s.mean_cost,
            episodes: a.episodes,
            actor_sha256: sha,
            command: a.command.clone(),
            selected_by: a.select.name().into(),
            cost_limit: a.cost_limit,
            confirm_episodes: fresh.map(|_| a.confirm_episodes),
            confirm_mean_return: fresh.map(|f| f.1),
            confirm_mean_cost: fresh.map(|f| f.2),
            recovery_actor_sha256: recovery_sha,
            fresh: None,
        };
        println!(
            "{} {name}: step {} return {:.1} ± {:.1} cost {:.1} (target {:.0} % of best {best:.1}{}){}",
            h.env,
            h.steps,
            s.mean_return,
            s.std_return,
            s.mean_cost,
            frac * 100.0,
            a.cost_limit.map_or(String::new(), |k| format!(" within cost {k}")),
            fresh.map_or(String::new(), |f| format!(
                "; over {} fresh episodes return {:.1} cost {:.1}",
                a.confirm_episodes, f.1, f.2
            ))
        );
        manifest.policy.retain(|p| !(p.env == entry.env && p.level == entry.level));
        manifest.policy.push(entry);
    }
    manifest.policy.sort_by(|x, y| (&x.env, x.target_fraction.to_bits()).cmp(&(&y.env, y.target_fraction.to_bits())));
    write_manifest(&a.manifest, &manifest)?;
    println!("updated {}", a.manifest.display());
    Ok(())
}
