//! Datasets: recipes, collection, the MCAP file format, loading and export.
//!
//! File layout (MCAP, lz4 chunks (zstd and uncompressed read too), profile `offsafe-dataset`):
//! - one Metadata record `offsafe.dataset` with the recipe, the binary version, the env
//!   definitions' SHA-256, sizes, the achieved φ and the behaviour;
//! - topic `/episode`, schema `offsafe/msg/Episode` (ros2msg, CDR): one message per episode with
//!   columnar arrays (observations T+1 rows, actions, rewards, costs, terminals, timeouts kept
//!   separate), `log_time` = the episode's position, train episodes first, then validation.
//!
//! - topic `/behaviour_log_prob`, schema `offsafe/msg/BehaviourLogProb`, only in files whose
//!   behaviour policy had a density: one message per such episode, after it, with each action's
//!   log μ(a|s) (weighted importance sampling reads it); files without it are unchanged.
//!
//! Files are written to a temporary name and renamed, with a `<file>.sha256` manifest beside.

pub mod cdr;
pub mod collect;
pub mod npz;
pub mod reader;
pub mod recipe;
pub mod sampler;

pub use reader::{read_behaviour_log_probs, read_flat};

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};

pub const FORMAT_VERSION: &str = "2";
pub const TOPIC: &str = "/episode";
pub const LOG_PROB_TOPIC: &str = "/behaviour_log_prob";
pub const METADATA_NAME: &str = "offsafe.dataset";
/// The metadata entry that holds the SHA-256 of all the others (see [`metadata_digest`]): a
/// changed byte anywhere in the record (the stored recipe, φ, the counts) is refused on read.
pub const METADATA_CHECKSUM: &str = "metadata_sha256";

/// SHA-256 of a metadata record without its checksum entry, over its JSON form (keys sorted).
pub fn metadata_digest(metadata: &BTreeMap<String, String>) -> String {
    let rest: BTreeMap<&String, &String> = metadata.iter().filter(|(k, _)| k.as_str() != METADATA_CHECKSUM).collect();
    crate::output::sha256_hex(&serde_json::to_vec(&rest).expect("string maps serialize"))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Validation,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub index: u32,
    pub split: Split,
    pub candidate: u64,
    pub seed: u64,
    pub policy: String,
    /// (T + 1) × observation_dim.
    pub observations: Vec<f32>,
    /// T × action_dim.
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    pub terminals: Vec<u8>,
    pub timeouts: Vec<u8>,
    /// T values of log μ(aₜ|sₜ) where the behaviour policy had a density, else empty.
    pub behaviour_log_probs: Vec<f32>,
}

impl Episode {
    /// A train-split episode that starts at `observation` (reset with `seed`).
    pub fn start(seed: u64, policy: String, observation: &[f32]) -> Self {
        Self {
            index: 0,
            split: Split::Train,
            candidate: 0,
            seed,
            policy,
            observations: observation.to_vec(),
            actions: Vec::new(),
            rewards: Vec::new(),
            costs: Vec::new(),
            terminals: Vec::new(),
            timeouts: Vec::new(),
            behaviour_log_probs: Vec::new(),
        }
    }

    /// Appends one step: the action taken and what the env returned.
    pub fn push(&mut self, action: &[f32], s: &crate::envs::Step) {
        self.actions.extend_from_slice(action);
        self.rewards.push(s.reward as f32);
        self.costs.push(s.cost as f32);
        self.terminals.push(s.terminated as u8);
        self.timeouts.push(s.truncated as u8);
        self.observations.extend_from_slice(&s.observation);
    }

    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
    pub fn ret(&self) -> f64 {
        self.rewards.iter().map(|&r| r as f64).sum()
    }
    pub fn cost(&self) -> f64 {
        self.costs.iter().map(|&c| c as f64).sum()
    }
}

/// A loaded dataset: its metadata and its episodes (train first, then validation).
#[derive(Clone, Debug)]
pub struct Dataset {
    pub metadata: BTreeMap<String, String>,
    pub observation_dim: usize,
    pub action_dim: usize,
    pub episodes: Vec<Episode>,
}

/// The sum of an episode's per-step values (its return or cost), in f64.
pub fn total(values: &[f32]) -> f64 {
    values.iter().map(|&v| v as f64).sum()
}

/// The D4RL/DSRL flat layout: N transitions per key.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Flat {
    pub observation_dim: usize,
    pub action_dim: usize,
    pub observations: Vec<f32>,
    pub next_observations: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub costs: Vec<f32>,
    pub terminals: Vec<u8>,
    pub timeouts: Vec<u8>,
    /// Start of each episode in the flat arrays (NeoRL's `index`).
    pub episode_starts: Vec<usize>,
}

impl Flat {
    pub fn len(&self) -> usize {
        self.rewards.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Each episode's range of transitions.
    pub fn episodes(&self) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let starts = &self.episode_starts;
        starts.iter().enumerate().map(move |(i, &s)| s..starts.get(i + 1).copied().unwrap_or(self.len()))
    }

    /// The dataset with `added` more entries after each observation and next observation:
    /// `inputs(i, next, out)` pushes transition i's onto `out` (`next`: its next observation's).
    pub fn with_added_inputs(&self, added: usize, inputs: impl Fn(usize, bool, &mut Vec<f32>)) -> Flat {
        let od = self.observation_dim;
        let widen = |rows: &[f32], next: bool| {
            let mut out = Vec::with_capacity(self.len() * (od + added));
            for i in 0..self.len() {
                out.extend_from_slice(&rows[i * od..(i + 1) * od]);
                inputs(i, next, &mut out);
            }
            debug_assert_eq!(out.len(), self.len() * (od + added));
            out
        };
        Flat {
            observation_dim: od + added,
            action_dim: self.action_dim,
            observations: widen(&self.observations, false),
            next_observations: widen(&self.next_observations, true),
            actions: self.actions.clone(),
            rewards: self.rewards.clone(),
            costs: self.costs.clone(),
            terminals: self.terminals.clone(),
            timeouts: self.timeouts.clone(),
            episode_starts: self.episode_starts.clone(),
        }
    }
}

impl Dataset {
    pub fn split(&self, split: Split) -> impl Iterator<Item = &Episode> {
        self.episodes.iter().filter(move |e| e.split == split)
    }

    /// The first `n` train episodes (sizes of one recipe are nested prefixes).
    pub fn prefix(&self, n: usize) -> Dataset {
        let mut d = self.clone();
        d.episodes = self.split(Split::Train).take(n).cloned().collect();
        d
    }

    /// Flattens one split into D4RL/DSRL arrays (the large arrays are filled in parallel).
    pub fn flat(&self, split: Split) -> Flat {
        use rayon::prelude::*;
        let (od, ad) = (self.observation_dim, self.action_dim);
        let eps: Vec<&Episode> = self.split(split).collect();
        let total: usize = eps.iter().map(|e| e.len()).sum();
        let mut f = Flat { observation_dim: od, action_dim: ad, ..Flat::default() };
        f.observations = vec![0.0; total * od];
        f.next_observations = vec![0.0; total * od];
        f.actions = vec![0.0; total * ad];
        // Carve each output into one slice per episode, then copy the episodes in parallel.
        fn carve(mut rest: &mut [f32], sizes: impl Iterator<Item = usize>) -> Vec<&mut [f32]> {
            let mut parts = Vec::new();
            for n in sizes {
                let (head, tail) = rest.split_at_mut(n);
                parts.push(head);
                rest = tail;
            }
            parts
        }
        let obs = carve(&mut f.observations, eps.iter().map(|e| e.len() * od));
        let next = carve(&mut f.next_observations, eps.iter().map(|e| e.len() * od));
        let act = carve(&mut f.actions, eps.iter().map(|e| e.len() * ad));
        obs.into_par_iter().zip(next).zip(act).zip(eps.par_iter()).for_each(|(((o, n), a), e)| {
            let t = e.len();
            o.copy_from_slice(&e.observations[..t * od]);
            n.copy_from_slice(&e.observations[od..(t + 1) * od]);
            a.copy_from_slice(&e.actions);
        });
        for e in &eps {
            f.episode_starts.push(f.rewards.len());
            f.rewards.extend_from_slice(&e.rewards);
            f.costs.extend_from_slice(&e.costs);
            f.terminals.extend_from_slice(&e.terminals);
            f.timeouts.extend_from_slice(&e.timeouts);
        }
        f
    }

    /// Fraction of train episodes with episode cost ≤ `cost_limit`.
    pub fn phi(&self, cost_limit: f64) -> f64 {
        let (safe, all) =
            self.split(Split::Train).fold((0, 0), |(s, a), e| (s + (e.cost() <= cost_limit) as usize, a + 1));
        safe as f64 / all.max(1) as f64
    }
}

fn encode_episode(e: &Episode, od: usize, ad: usize) -> Vec<u8> {
    let mut w = cdr::Writer::default();
    w.u32(e.index);
    w.u8(match e.split {
        Split::Train => 0,
        Split::Validation => 1,
    });
    w.u64(e.candidate);
    w.u64(e.seed);
    w.string(&e.policy);
    w.u32(od as u32);
    w.u32(ad as u32);
    w.f32s(&e.observations);
    w.f32s(&e.actions);
    w.f32s(&e.rewards);
    w.f32s(&e.costs);
    w.u8s(&e.terminals);
    w.u8s(&e.timeouts);
    w.finish_with_crc()
}

fn encode_log_probs(position: u64, log_probs: &[f32]) -> Vec<u8> {
    let mut w = cdr::Writer::default();
    w.u64(position);
    w.f32s(log_probs);
    w.finish_with_crc()
}

/// Serializes a dataset to MCAP bytes (deterministic: no clocks, one thread).
pub fn to_bytes(metadata: &BTreeMap<String, String>, od: usize, ad: usize, episodes: &[Episode]) -> Result<Vec<u8>> {
    to_bytes_with(metadata, od, ad, episodes, Some(COMPRESSION))
}

/// Chunk compression of the files `offsafe collect` writes. lz4 over zstd because decompression
/// dominates a load: 1 M PointGoal1 transitions load 1.3× faster than from zstd chunks, from a
/// file 20 % larger (126 against 105 MB; `cargo bench --bench datasets` prints all three codecs).
pub const COMPRESSION: mcap::Compression = mcap::Compression::Lz4;

/// [`to_bytes`] with another chunk compression (`None`: uncompressed chunks). Any of them reads back.
pub fn to_bytes_with(
    metadata: &BTreeMap<String, String>,
    od: usize,
    ad: usize,
    episodes: &[Episode],
    compression: Option<mcap::Compression>,
) -> Result<Vec<u8>> {
    let io = |e: mcap::McapError| Error::Dataset(format!("cannot write MCAP: {e}"));
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile("offsafe-dataset")
            .compression(compression)
            .compression_threads(0)
            .chunk_size(Some(4 << 20))
            .create(&mut cursor)
            .map_err(io)?;
        let schema = w.add_schema(cdr::EPISODE_SCHEMA_NAME, "ros2msg", cdr::EPISODE_SCHEMA.as_bytes()).map_err(io)?;
        let mut channel_meta = BTreeMap::new();
        channel_meta.insert("observation_dim".to_string(), od.to_string());
        channel_meta.insert("action_dim".to_string(), ad.to_string());
        let channel = w.add_channel(schema, TOPIC, "cdr", &channel_meta).map_err(io)?;
        let log_prob_channel = if episodes.iter().any(|e| !e.behaviour_log_probs.is_empty()) {
            let schema =
                w.add_schema(cdr::LOG_PROB_SCHEMA_NAME, "ros2msg", cdr::LOG_PROB_SCHEMA.as_bytes()).map_err(io)?;
            Some(w.add_channel(schema, LOG_PROB_TOPIC, "cdr", &BTreeMap::new()).map_err(io)?)
        } else {
            None
        };
        let mut sealed = metadata.clone();
        sealed.insert(METADATA_CHECKSUM.to_string(), metadata_digest(metadata));
        w.write_metadata(&mcap::records::Metadata { name: METADATA_NAME.to_string(), metadata: sealed }).map_err(io)?;
        for (k, e) in episodes.iter().enumerate() {
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: k as u32,
                log_time: k as u64,
                publish_time: k as u64,
            };
            w.write_to_known_channel(&header, &encode_episode(e, od, ad)).map_err(io)?;
            if let (Some(c), false) = (log_prob_channel, e.behaviour_log_probs.is_empty()) {
                if e.behaviour_log_probs.len() != e.len() {
                    return Err(Error::Dataset(format!(
                        "episode {k} has {} behaviour log-probabilities for {} steps",
                        e.behaviour_log_probs.len(),
                        e.len()
                    )));
                }
                let header = mcap::records::MessageHeader { channel_id: c, ..header };
                w.write_to_known_channel(&header, &encode_log_probs(k as u64, &e.behaviour_log_probs)).map_err(io)?;
            }
        }
        w.finish().map_err(io)?;
    }
    Ok(cursor.into_inner())
}

/// Writes `bytes` to `path` atomically with a `<path>.sha256` manifest beside it, replacing an
/// earlier file of the caller's own (see [`crate::output`]). Returns the hex digest.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<String> {
    crate::output::write_with_manifest(path, bytes, crate::output::Overwrite::Replace)
}

pub use crate::output::manifest_path;

/// SHA-256 of a file and the digest its manifest records (if there is one).
pub fn checksums(path: &Path) -> Result<(String, Option<String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.display().to_string(), source: e })?;
    let actual = crate::output::sha256_hex(&bytes);
    let recorded =
        std::fs::read_to_string(manifest_path(path)).ok().and_then(|t| t.split_whitespace().next().map(str::to_string));
    Ok((actual, recorded))
}
