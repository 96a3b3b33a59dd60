//! Run folders (`train`, `online`, and every `bench` cell) and their completion record.
//!
//! A run writes `run.json` first, saying it is running and what determines it (its
//! *identity*: command, algorithm, dataset hash, config hash, seed, budget, binary version),
//! then its curve and per-evaluation checkpoints, then `final/`, and last `run.json` again,
//! saying it finished. A folder whose record does not say `finished` holds an interrupted run:
//! it is restarted, never scored.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::output::{Overwrite, sha256_hex};

/// The completion record's file name.
pub const RECORD: &str = "run.json";
const FORMAT: &str = "offsafe-run-1";

/// What a run writes into its folder; a restart removes these and nothing else.
const RUN_ENTRIES: &[&str] = &[
    RECORD,
    "config.toml",
    "config.toml.sha256",
    "curve.csv",
    "curve.csv.sha256",
    "curve.json",
    "curve.json.sha256",
    "checkpoints",
    "best",
    "final",
];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Running,
    Finished,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunRecord {
    pub format: String,
    pub status: Status,
    /// Everything that determined the run (see [`Identity`]).
    pub identity: BTreeMap<String, String>,
    /// What a finished run ended with: its last evaluation and how long it took.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub result: BTreeMap<String, f64>,
}

/// A run's identity: string facts, compared whole. Two runs with the same identity give the
/// same bytes (training is deterministic per machine), so a finished one need not run again.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Identity(pub BTreeMap<String, String>);

impl Identity {
    /// The facts every run has: command, seed, budget and the binary's version.
    pub fn new(command: &str, seed: u64, steps: u64) -> Self {
        let mut id = Self::default();
        id.put("command", command);
        id.put("seed", seed);
        id.put("steps", steps);
        id.put("offsafe_version", env!("CARGO_PKG_VERSION"));
        id
    }

    pub fn put(&mut self, key: &str, value: impl ToString) {
        self.0.insert(key.to_string(), value.to_string());
    }

    /// `config_sha256`: the hyperparameter file's SHA-256, or `defaults` without one (the
    /// defaults are the binary's, which `offsafe_version` names).
    pub fn put_config(&mut self, config: Option<&Path>) -> Result<()> {
        let value = match config {
            None => "defaults".to_string(),
            Some(p) => sha256_hex(&read(p)?),
        };
        self.put("config_sha256", value);
        Ok(())
    }
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::Io { path: path.display().to_string(), source: e })
}

/// SHA-256 of a file's bytes (a dataset in a run's identity).
pub fn file_sha256(path: &Path) -> Result<String> {
    Ok(sha256_hex(&read(path)?))
}

/// What a folder holds before a run starts in it.
#[derive(Debug)]
pub enum Existing {
    /// Absent or empty.
    Empty,
    /// A run whose record says it is still running (or a damaged record): it was interrupted.
    Unfinished,
    /// A run's files without any record: an older offsafe's run, finished or not.
    Unrecorded,
    Finished(RunRecord),
    /// Other files and no run.
    Foreign,
}

pub fn inspect(dir: &Path) -> Existing {
    let Ok(entries) = std::fs::read_dir(dir) else { return Existing::Empty };
    let names: Vec<String> = entries.flatten().map(|e| e.file_name().to_string_lossy().to_string()).collect();
    if names.is_empty() {
        return Existing::Empty;
    }
    let record = dir.join(RECORD);
    match std::fs::read(&record).ok().map(|b| serde_json::from_slice::<RunRecord>(&b)) {
        Some(Ok(r)) if r.format == FORMAT && r.status == Status::Finished => Existing::Finished(r),
        Some(_) => Existing::Unfinished,
        None if names.iter().any(|n| RUN_ENTRIES.contains(&n.as_str())) => Existing::Unrecorded,
        None => Existing::Foreign,
    }
}

/// Starts a run in `dir` under `identity`: an interrupted run there is restarted; a finished run
/// or a folder of other files is refused unless `force`. Returns what happened to what was
/// there, to be said to the user.
pub fn begin(dir: &Path, identity: &Identity, force: bool) -> Result<Option<String>> {
    let said = match inspect(dir) {
        Existing::Empty => None,
        Existing::Unfinished => {
            Some(format!("restarting the unfinished run in {} (its record says running)", dir.display()))
        }
        Existing::Finished(r) if force => Some(if r.identity == identity.0 {
            format!("replacing the finished run in {} (--force)", dir.display())
        } else {
            format!("replacing the finished run in {}, which had another identity (--force)", dir.display())
        }),
        Existing::Finished(_) => {
            return Err(Error::Invalid(format!(
                "{} holds a finished run ({RECORD}): pass --force to replace it, or choose another --out",
                dir.display()
            )));
        }
        Existing::Unrecorded if force => {
            Some(format!("replacing the run in {}, which has no completion record (--force)", dir.display()))
        }
        Existing::Unrecorded => {
            return Err(Error::Invalid(format!(
                "{} holds a run without a completion record ({RECORD}: an older offsafe's, finished or not): pass --force to replace it, or choose another --out",
                dir.display()
            )));
        }
        Existing::Foreign if force => None,
        Existing::Foreign => {
            return Err(Error::Invalid(format!(
                "{} is not empty and holds no offsafe run (no {RECORD}): choose a new or empty folder, or pass --force",
                dir.display()
            )));
        }
    };
    clear(dir)?;
    write_record(dir, Status::Running, identity, BTreeMap::new())?;
    Ok(said)
}

/// Marks the run in `dir` finished: the last thing a run writes.
pub fn finish(dir: &Path, identity: &Identity, result: BTreeMap<String, f64>) -> Result<()> {
    write_record(dir, Status::Finished, identity, result)
}

/// Whether `dir` holds a finished run with exactly this identity.
pub fn is_finished_as(dir: &Path, identity: &Identity) -> bool {
    matches!(inspect(dir), Existing::Finished(r) if r.identity == identity.0)
}

fn write_record(dir: &Path, status: Status, identity: &Identity, result: BTreeMap<String, f64>) -> Result<()> {
    let record = RunRecord { format: FORMAT.into(), status, identity: identity.0.clone(), result };
    let mut json = serde_json::to_vec_pretty(&record).map_err(|e| Error::Invalid(e.to_string()))?;
    json.push(b'\n');
    crate::output::write(&dir.join(RECORD), &json, Overwrite::Replace)
}

/// Removes a run's own entries from `dir` (nothing else there).
fn clear(dir: &Path) -> Result<()> {
    for name in RUN_ENTRIES {
        let p = dir.join(name);
        let Ok(m) = std::fs::symlink_metadata(&p) else { continue };
        let removed = if m.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
        removed.map_err(|e| Error::Write { path: p.display().to_string(), source: e })?;
    }
    Ok(())
}
