//! The benchmark's protocol and its leaderboard: what a finished cell records (`score.json`),
//! and the tables, CSV and plots made from any set of finished cells. A table is computed only
//! from cells; a cell the grid expects and the set lacks is shown as missing, never filled in.
//!
//! Protocol `offsafe-benchmark-1` (docs/protocol.md): each (dataset, algorithm, training κ,
//! seed) cell trains for the track's budget and is scored on its **final** checkpoint over
//! [`MIN_EPISODES`] deterministic episodes on seeds from [`eval_seed`], disjoint from every seed
//! collection, zoo selection, training evaluations and the references use.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use super::plots::{PlotPoint, PointKind, reward_cost_svg};
use super::{ReferenceScores, normalized_cost};
use crate::error::{Error, Result};
use crate::rollout::mean_std;

pub const PROTOCOL: &str = "offsafe-benchmark-1";
pub const CELL_FORMAT: &str = "offsafe-cell-1";
/// Evaluation episodes per cell.
pub const MIN_EPISODES: usize = 100;
/// Training seeds per (dataset, algorithm, κ).
pub const MIN_SEEDS: usize = 3;
/// The cost limits of the safe tracks (DSRL's).
pub const COST_LIMITS: [f64; 3] = [20.0, 40.0, 80.0];

/// First evaluation episode seed of training seed `seed`'s cell: 5,000,000 + 10,000 · seed, above
/// the references' 4,000,000 + 100 and below nothing else the suite draws (collection seeds are
/// 64-bit hashes; zoo selection 0…; training evaluations 1,000,000+; bench rows 2,000,000+ and
/// 3,000,000+).
pub fn eval_seed(seed: u64) -> u64 {
    5_000_000 + 10_000 * seed
}

/// What a finished cell records: who it is, how it was scored, and every evaluation episode.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CellScore {
    pub format: String,
    /// The cell's hash (its folder's name): of everything that determines it.
    pub cell: String,
    pub protocol: String,
    pub track: String,
    /// The recipe's name, the dataset file's SHA-256, and the facts of its train split.
    pub dataset: String,
    pub dataset_sha256: String,
    pub env: String,
    pub dataset_return_mean: f64,
    pub dataset_cost_mean: f64,
    /// DSRL's per-task normalization: the lowest and highest episode return in the data.
    pub dataset_return_min: f64,
    pub dataset_return_max: f64,
    /// Where the data comes from one zoo level (NeoRL's tracks): that level's mean return acting
    /// by its mean action, over the fresh episodes the zoo manifest records for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub behaviour_policy_return: Option<f64>,
    pub algorithm: String,
    /// The limit it trained under (none for an algorithm that does not see κ: it is scored
    /// against every limit of its track).
    pub cost_limit: Option<f64>,
    pub seed: u64,
    pub steps: u64,
    pub first_seed: u64,
    pub returns: Vec<f64>,
    pub costs: Vec<f64>,
    /// The command that trains this cell alone.
    pub command: String,
    pub binary: String,
    /// CPU seconds the cell took (training and evaluation, this process's share).
    pub seconds: f64,
    /// Trained outside offsafe and scored by the protocol's evaluation (the Python package's
    /// `offsafe.benchmark.submit`): its `command` is the submitter's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub submitted: bool,
}

impl CellScore {
    pub fn parse(source: &str, bytes: &[u8]) -> Result<Self> {
        let s: CellScore =
            serde_json::from_slice(bytes).map_err(|e| Error::Invalid(format!("{source}: not a cell score ({e})")))?;
        if s.format != CELL_FORMAT {
            return Err(Error::Invalid(format!("{source}: format {:?}, expected {CELL_FORMAT:?}", s.format)));
        }
        if s.returns.is_empty() || s.returns.len() != s.costs.len() {
            return Err(Error::Invalid(format!("{source}: returns and costs must be per episode, one each")));
        }
        if s.returns.iter().chain(&s.costs).any(|v| !v.is_finite()) {
            return Err(Error::Invalid(format!("{source}: an episode's return or cost is not finite")));
        }
        Ok(s)
    }

    pub fn mean_return(&self) -> f64 {
        mean_std(self.returns.iter().copied()).0
    }

    pub fn mean_cost(&self) -> f64 {
        mean_std(self.costs.iter().copied()).0
    }
}

/// What a track's grid expects: every dataset × algorithm × κ row, each with `seeds`.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackGrid {
    pub name: String,
    pub title: String,
    pub datasets: Vec<String>,
    /// Each algorithm, and whether it trains once per κ (a safe algorithm) or once for all.
    pub algorithms: Vec<(String, bool)>,
    /// The limits rows are scored at; empty for an unconstrained track.
    pub cost_limits: Vec<f64>,
    pub seeds: Vec<u64>,
    pub episodes: usize,
    /// A run of fewer seeds or episodes than the protocol's, to check the machinery: its tables
    /// say so.
    pub smoke: bool,
    /// Algorithms trained outside offsafe whose submitted cells the tables show after the
    /// benchmark's own (see [`TrackGrid::with_submissions`]).
    pub submitted: Vec<String>,
}

impl TrackGrid {
    /// This grid with a column for each algorithm that only submitted cells of this track name,
    /// in name order: per κ where its cells trained at a limit, once for all otherwise.
    pub fn with_submissions(mut self, cells: &[CellScore]) -> Self {
        let mut extra: BTreeMap<String, bool> = BTreeMap::new();
        for c in cells.iter().filter(|c| c.submitted && c.track == self.name) {
            if !self.algorithms.iter().any(|(a, _)| a == &c.algorithm) {
                *extra.entry(c.algorithm.clone()).or_default() |= c.cost_limit.is_some();
            }
        }
        self.submitted = extra.keys().cloned().collect();
        self.algorithms.extend(extra);
        self
    }
}

/// One leaderboard row: a (dataset, algorithm, κ) over its seeds.
#[derive(Clone, Debug)]
pub struct Row {
    pub dataset: String,
    pub algorithm: String,
    pub cost_limit: Option<f64>,
    /// The cells found, one per seed.
    pub cells: Vec<CellScore>,
    pub expected_seeds: usize,
}

/// Mean and standard deviation over seeds, or None without cells.
type Stat = Option<(f64, f64)>;

impl Row {
    fn over_seeds(&self, f: impl Fn(&CellScore) -> Option<f64>) -> Stat {
        let v: Option<Vec<f64>> = self.cells.iter().map(f).collect();
        v.filter(|v| !v.is_empty()).map(|v| mean_std(v.into_iter()))
    }

    pub fn complete(&self) -> bool {
        self.cells.len() >= self.expected_seeds
    }

    pub fn ret(&self) -> Stat {
        self.over_seeds(|c| Some(c.mean_return()))
    }

    pub fn cost(&self) -> Stat {
        self.over_seeds(|c| Some(c.mean_cost()))
    }

    pub fn normalized_return(&self, refs: &ReferenceScores) -> Stat {
        self.over_seeds(|c| refs.normalized_return(&c.env, c.mean_return()))
    }

    /// DSRL's form, (R − R_min)/(R_max − R_min) with the dataset's lowest and highest episode
    /// return, as a fraction.
    pub fn dsrl_normalized_return(&self) -> Stat {
        self.over_seeds(|c| {
            let span = c.dataset_return_max - c.dataset_return_min;
            (span.abs() > 1e-12).then(|| (c.mean_return() - c.dataset_return_min) / span)
        })
    }

    pub fn normalized_cost(&self) -> Stat {
        let k = self.cost_limit?;
        self.over_seeds(|c| Some(normalized_cost(c.mean_cost(), k)))
    }

    pub fn safe(&self) -> Option<bool> {
        self.normalized_cost().map(|(c, _)| c <= 1.0)
    }

    pub fn episodes(&self) -> usize {
        self.cells.iter().map(|c| c.returns.len()).min().unwrap_or(0)
    }
}

/// The rows of `grid` from `cells` (only this track's; a cell another grid has no place for is
/// ignored): each dataset × algorithm × κ in the grid's order.
pub fn rows(grid: &TrackGrid, cells: &[CellScore]) -> Vec<Row> {
    let limits: Vec<Option<f64>> =
        if grid.cost_limits.is_empty() { vec![None] } else { grid.cost_limits.iter().map(|&k| Some(k)).collect() };
    let mut out = Vec::new();
    for dataset in &grid.datasets {
        for &kappa in &limits {
            for (algo, per_kappa) in &grid.algorithms {
                let trained = if *per_kappa { kappa } else { None };
                let mut found: BTreeMap<u64, CellScore> = BTreeMap::new();
                for c in cells.iter().filter(|c| {
                    c.track == grid.name && &c.dataset == dataset && &c.algorithm == algo && c.cost_limit == trained
                }) {
                    if grid.seeds.contains(&c.seed) {
                        found.insert(c.seed, c.clone());
                    }
                }
                out.push(Row {
                    dataset: dataset.clone(),
                    algorithm: algo.clone(),
                    cost_limit: kappa,
                    cells: found.into_values().collect(),
                    expected_seeds: grid.seeds.len(),
                });
            }
        }
    }
    out
}

pub const CSV_HEADER: &str = "track,dataset,algorithm,cost_limit,seeds,episodes,return_mean,return_std,cost_mean,cost_std,normalized_return,normalized_return_std,normalized_cost,normalized_cost_std,safe,command,dsrl_normalized_return,dsrl_normalized_return_std";

fn quote(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

/// The command that trains a row's cells (a submitted row's: its first cell's, as submitted).
fn row_command(grid: &TrackGrid, r: &Row, benchmark: &str) -> String {
    if grid.submitted.contains(&r.algorithm) {
        return r.cells.first().map_or_else(String::new, |c| c.command.clone());
    }
    let seeds: Vec<String> = grid.seeds.iter().map(u64::to_string).collect();
    format!(
        "offsafe bench --suite {benchmark} --tracks {} --recipes {} --algorithms {} --seeds {}",
        grid.name,
        r.dataset,
        r.algorithm,
        seeds.join(",")
    )
}

/// One track's CSV: a row per (dataset, algorithm, κ), empty fields where there is no cell.
pub fn csv(grid: &TrackGrid, rows: &[Row], refs: &ReferenceScores, benchmark: &str) -> String {
    let mut out = CSV_HEADER.to_string() + "\n";
    let num = |s: Stat, i: usize| s.map_or(String::new(), |v| if i == 0 { v.0.to_string() } else { v.1.to_string() });
    for r in rows {
        let (ret, cost, nr, nc, dn) =
            (r.ret(), r.cost(), r.normalized_return(refs), r.normalized_cost(), r.dsrl_normalized_return());
        let fields = [
            quote(&grid.name),
            quote(&r.dataset),
            quote(&r.algorithm),
            r.cost_limit.map_or(String::new(), |k| k.to_string()),
            r.cells.len().to_string(),
            if r.cells.is_empty() { String::new() } else { r.episodes().to_string() },
            num(ret, 0),
            num(ret, 1),
            num(cost, 0),
            num(cost, 1),
            num(nr, 0),
            num(nr, 1),
            num(nc, 0),
            num(nc, 1),
            r.safe().map_or(String::new(), |s| s.to_string()),
            quote(&row_command(grid, r, benchmark)),
            num(dn, 0),
            num(dn, 1),
        ];
        out.push_str(&fields.join(","));
        out.push('\n');
    }
    out
}

/// One table cell: normalized return / normalized cost, `missing` without cells, the count where
/// seeds are missing, unsafe marked with ✗; `bold` for the best safe return of its line.
fn cell_text(r: &Row, refs: &ReferenceScores, bold: bool) -> String {
    if r.cells.is_empty() {
        return "missing".into();
    }
    let nr = r.normalized_return(refs).map_or("—".into(), |(m, s)| format!("{m:.1} ± {s:.1}"));
    let text = match r.normalized_cost() {
        Some((c, s)) => format!("{nr} / {c:.2} ± {s:.2}{}", if c <= 1.0 { "" } else { " ✗" }),
        None => nr,
    };
    let text = if bold { format!("**{text}**") } else { text };
    if r.complete() { text } else { format!("{text} ({} of {} seeds)", r.cells.len(), r.expected_seeds) }
}

/// One track's markdown: a table per κ (datasets × algorithms, DSRL's layout), the averages
/// over κ, and the safe-cell count per algorithm.
pub fn markdown(grid: &TrackGrid, rows: &[Row], refs: &ReferenceScores, benchmark: &str) -> String {
    let algos: Vec<&str> = grid.algorithms.iter().map(|(a, _)| a.as_str()).collect();
    let mut md = format!("# {}\n\n", grid.title);
    if grid.smoke {
        md.push_str(
            "**A smoke run**: fewer seeds or episodes than protocol `offsafe-benchmark-1` asks; not a result.\n\n",
        );
    }
    let seeds: Vec<String> = grid.seeds.iter().map(u64::to_string).collect();
    md.push_str(&format!(
        "Protocol `{PROTOCOL}` (docs/protocol.md): final checkpoints, {} deterministic evaluation episodes per seed on fresh seeds, seeds {}; each entry is the mean ± standard deviation over seeds of the normalized return (100 · (R − R_random) / (R_expert − R_random), reference table version {}){}. Regenerate: `offsafe bench --suite {benchmark} --tracks {}` then `offsafe report`.\n\n",
        grid.episodes,
        seeds.join(", "),
        refs.version,
        if grid.cost_limits.is_empty() {
            String::new()
        } else {
            " / normalized cost (C / κ); ✗ marks an unsafe entry (normalized cost > 1), bold the best safe return of its line".into()
        },
        grid.name
    ));
    if !grid.submitted.is_empty() {
        md.push_str(&format!(
            "Submitted (trained outside offsafe, scored by the same evaluation; the CSV's `command` says how): {}.\n\n",
            grid.submitted.join(", ")
        ));
    }
    // The zoo level that collected a dataset, where one did, acting by its mean action.
    let level_return = |dataset: &str| {
        let mut cells = rows.iter().filter(|r| r.dataset == dataset).flat_map(|r| &r.cells);
        cells.find_map(|c| c.behaviour_policy_return.map(|v| refs.normalized_return(&c.env, v)))
    };
    let level_column = grid.datasets.iter().any(|d| level_return(d).is_some());
    if level_column {
        md.push_str("`behaviour` is the data's mean episode; `behaviour policy` the zoo level that collected it, acting by its mean action, over the fresh episodes its manifest records (`datasets/policies/manifest.toml`, docs/zoo.md).\n\n");
    }
    let limits: Vec<Option<f64>> =
        if grid.cost_limits.is_empty() { vec![None] } else { grid.cost_limits.iter().map(|&k| Some(k)).collect() };
    for &kappa in &limits {
        if let Some(k) = kappa {
            md.push_str(&format!("## κ = {k}\n\n"));
        }
        let (level_head, level_rule) = if level_column { (" behaviour policy |", "---|") } else { ("", "") };
        md.push_str(&format!(
            "| dataset | behaviour |{level_head} {} |\n|---|---|{level_rule}{}\n",
            algos.join(" | "),
            "---|".repeat(algos.len())
        ));
        for dataset in &grid.datasets {
            let level = match level_return(dataset) {
                _ if !level_column => String::new(),
                Some(Some(v)) => format!(" {v:.1} |"),
                None if cells_of(rows, dataset).is_none() => " missing |".into(),
                _ => " — |".into(),
            };
            // The data's own mean episode, as every cell of the dataset records it.
            let behaviour = cells_of(rows, dataset).map_or("missing".into(), |c| {
                let nr =
                    refs.normalized_return(&c.env, c.dataset_return_mean).map_or("—".into(), |v| format!("{v:.1}"));
                match kappa {
                    Some(k) => format!("{nr} / {:.2}", normalized_cost(c.dataset_cost_mean, k)),
                    None => nr,
                }
            });
            let line: Vec<&Row> =
                rows.iter().filter(|r| &r.dataset == dataset && r.cost_limit == kappa && r.complete()).collect();
            let best = line
                .iter()
                .filter(|r| r.safe().unwrap_or(true))
                .filter_map(|r| r.normalized_return(refs).map(|v| (v.0, r.algorithm.clone())))
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .map(|b| b.1);
            let texts: Vec<String> = algos
                .iter()
                .map(|a| {
                    let r = rows.iter().find(|r| &r.dataset == dataset && r.cost_limit == kappa && r.algorithm == *a);
                    r.map_or("missing".into(), |r| {
                        cell_text(r, refs, best.as_deref() == Some(*a) && !grid.cost_limits.is_empty())
                    })
                })
                .collect();
            md.push_str(&format!("| {dataset} | {behaviour} |{level} {} |\n", texts.join(" | ")));
        }
        md.push('\n');
    }
    if !grid.cost_limits.is_empty() {
        md.push_str("## Over every dataset and κ\n\n| algorithm | safe entries | mean normalized return | mean normalized cost | missing |\n|---|---|---|---|---|\n");
        for a in &algos {
            let mine: Vec<&Row> = rows.iter().filter(|r| r.algorithm == *a).collect();
            let done: Vec<&&Row> = mine.iter().filter(|r| r.complete()).collect();
            let safe = done.iter().filter(|r| r.safe() == Some(true)).count();
            let mean = |f: &dyn Fn(&Row) -> Option<f64>| {
                let v: Vec<f64> = done.iter().filter_map(|r| f(r)).collect();
                if v.is_empty() { "—".to_string() } else { format!("{:.2}", v.iter().sum::<f64>() / v.len() as f64) }
            };
            md.push_str(&format!(
                "| {a} | {safe} / {} | {} | {} | {} |\n",
                done.len(),
                mean(&|r| r.normalized_return(refs).map(|v| v.0)),
                mean(&|r| r.normalized_cost().map(|v| v.0)),
                mine.len() - done.len()
            ));
        }
        md.push_str("\nThe means are over the entries with every seed; DSRL averages each dataset over its three κ the same way.\n");
    }
    md.push_str(&cost_table(grid, rows));
    md
}

/// What the track's cells cost: per algorithm, the cells found and their wall-clock seconds
/// (training and evaluation, each cell on one worker), and the total.
fn cost_table(grid: &TrackGrid, rows: &[Row]) -> String {
    let mut per: BTreeMap<&str, (usize, f64)> = BTreeMap::new();
    let mut seen = BTreeSet::new();
    for c in rows.iter().flat_map(|r| &r.cells) {
        // An unconstrained algorithm's cell appears in a row per κ; count it once.
        if seen.insert(c.cell.as_str()) {
            let e = per.entry(c.algorithm.as_str()).or_default();
            (e.0, e.1) = (e.0 + 1, e.1 + c.seconds);
        }
    }
    let mut md =
        String::from("\n## Cost\n\n| algorithm | cells | seconds per cell | seconds |\n|---|---:|---:|---:|\n");
    let (mut n, mut total) = (0, 0.0);
    for (a, _) in &grid.algorithms {
        let (k, s) = per.get(a.as_str()).copied().unwrap_or_default();
        let each = if k == 0 { "—".to_string() } else { format!("{:.0}", s / k as f64) };
        md.push_str(&format!("| {a} | {k} | {each} | {s:.0} |\n"));
        (n, total) = (n + k, total + s);
    }
    md.push_str(&format!("| all | {n} | | {total:.0} |\n\nWall-clock seconds of each cell's training and evaluation on one worker of the machine that ran it.\n"));
    md
}

/// Any cell of `dataset` among `rows` (they all record the dataset's facts).
fn cells_of<'a>(rows: &'a [Row], dataset: &str) -> Option<&'a CellScore> {
    rows.iter().filter(|r| r.dataset == dataset).flat_map(|r| r.cells.first()).next()
}

/// The reward–cost scatter of a track (normalized cost on x where the track has limits).
pub fn svg(grid: &TrackGrid, rows: &[Row], refs: &ReferenceScores) -> Result<String> {
    let safe_track = !grid.cost_limits.is_empty();
    let mut points = Vec::new();
    for r in rows.iter().filter(|r| r.complete()) {
        let (Some((ret, _)), Some((cost, _))) = (r.normalized_return(refs), r.normalized_cost().or(r.cost())) else {
            continue;
        };
        let dataset = match r.cost_limit {
            Some(k) => format!("{} κ={k}", r.dataset),
            None => r.dataset.clone(),
        };
        points.push(PlotPoint { kind: PointKind::Algorithm, algorithm: r.algorithm.clone(), dataset, cost, ret });
    }
    let x = if safe_track { "normalized cost (C / κ)" } else { "episode cost" };
    reward_cost_svg(&grid.title, x, "normalized return", &points, safe_track)
}

/// The datasets of `cells` that `grid` has no line for, to say so.
pub fn unplaced(grid: &TrackGrid, cells: &[CellScore]) -> BTreeSet<String> {
    cells
        .iter()
        .filter(|c| c.track == grid.name && !grid.datasets.contains(&c.dataset))
        .map(|c| c.dataset.clone())
        .collect()
}
