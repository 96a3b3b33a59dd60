//! Reading dataset files: the MCAP summary and metadata, then the episode messages chunk by
//! chunk. Chunks are decompressed in parallel, a few at a time, into buffers that are reused
//! (so a load touches little fresh memory besides its result), and episodes are decoded from
//! the buffers in place: into owned [`Episode`]s, or straight into the flat D4RL arrays.

use std::collections::BTreeMap;
use std::path::Path;

use rayon::prelude::*;

use super::{
    Dataset, Episode, FORMAT_VERSION, Flat, LOG_PROB_TOPIC, METADATA_CHECKSUM, METADATA_NAME, Split, TOPIC, cdr,
    metadata_digest,
};
use crate::error::{Error, Result};

/// One episode message, decoded in place: arrays are borrowed little-endian bytes.
struct EpisodeView<'a> {
    position: u64,
    index: u32,
    split: Split,
    candidate: u64,
    seed: u64,
    policy: &'a str,
    observations: &'a [u8],
    actions: &'a [u8],
    rewards: &'a [u8],
    costs: &'a [u8],
    terminals: &'a [u8],
    timeouts: &'a [u8],
}

impl EpisodeView<'_> {
    fn len(&self) -> usize {
        self.terminals.len()
    }

    fn to_episode(&self) -> Episode {
        Episode {
            index: self.index,
            split: self.split,
            candidate: self.candidate,
            seed: self.seed,
            policy: self.policy.to_string(),
            observations: cdr::f32_vec(self.observations),
            actions: cdr::f32_vec(self.actions),
            rewards: cdr::f32_vec(self.rewards),
            costs: cdr::f32_vec(self.costs),
            terminals: self.terminals.to_vec(),
            timeouts: self.timeouts.to_vec(),
            behaviour_log_probs: Vec::new(),
        }
    }
}

fn decode_view(position: u64, data: &[u8], od: usize, ad: usize) -> Result<EpisodeView<'_>> {
    let mut r = cdr::Reader::new(data)?;
    let index = r.u32("episode")?;
    let split = match r.u8("split")? {
        0 => Split::Train,
        1 => Split::Validation,
        s => return Err(Error::Dataset(format!("episode {index}: split {s} is neither 0 (train) nor 1 (validation)"))),
    };
    let (candidate, seed, policy) = (r.u64("candidate")?, r.u64("seed")?, r.str("policy")?);
    let (o, a) = (r.u32("observation_dim")? as usize, r.u32("action_dim")? as usize);
    if (o, a) != (od, ad) {
        return Err(Error::Dataset(format!("episode {index} has dims {o}/{a}, the file says {od}/{ad}")));
    }
    let e = EpisodeView {
        position,
        index,
        split,
        candidate,
        seed,
        policy,
        observations: r.f32_bytes("observations")?,
        actions: r.f32_bytes("actions")?,
        rewards: r.f32_bytes("rewards")?,
        costs: r.f32_bytes("costs")?,
        terminals: r.u8s("terminals")?,
        timeouts: r.u8s("timeouts")?,
    };
    r.check_crc(&format!("episode {index}"))?;
    let t = e.len();
    let ok = e.observations.len() == (t + 1) * od * 4
        && e.actions.len() == t * ad * 4
        && e.rewards.len() == t * 4
        && e.costs.len() == t * 4
        && e.timeouts.len() == t;
    if !ok {
        return Err(Error::Dataset(format!("episode {index}: field lengths disagree with its {t} steps")));
    }
    Ok(e)
}

fn corrupt(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Dataset(format!(
        "{what} ({e}); the file is truncated or corrupt: regenerate it with `offsafe collect --recipe …`"
    ))
}

/// The parts of a file every reader needs.
struct Opened {
    summary: mcap::read::Summary,
    metadata: BTreeMap<String, String>,
    observation_dim: usize,
    action_dim: usize,
    episodes: usize,
}

fn open(bytes: &[u8]) -> Result<Opened> {
    let summary =
        mcap::read::Summary::read(bytes).map_err(|e| corrupt("cannot read the MCAP summary", e))?.ok_or_else(|| {
            Error::Dataset("the MCAP file has no summary section: it was not finished (truncated?)".into())
        })?;
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == METADATA_NAME)
        .ok_or_else(|| Error::Dataset(format!("no `{METADATA_NAME}` metadata record: not an offsafe dataset")))?;
    let mut metadata =
        mcap::read::metadata(bytes, index).map_err(|e| corrupt("cannot read the dataset metadata", e))?.metadata;
    match metadata.get("format_version").map(String::as_str) {
        Some(FORMAT_VERSION) => {}
        Some(v) => {
            return Err(Error::Dataset(format!(
                "format version {v}; this offsafe reads version {FORMAT_VERSION}: regenerate the file from its recipe"
            )));
        }
        None => return Err(Error::Dataset("metadata has no `format_version`".into())),
    }
    match metadata.remove(METADATA_CHECKSUM) {
        Some(d) if d == metadata_digest(&metadata) => {}
        Some(_) => return Err(corrupt("the metadata record differs from its checksum", "metadata_sha256")),
        None => return Err(corrupt("the metadata record has no checksum", "no metadata_sha256")),
    }
    let number = |k: &str| -> Result<usize> {
        metadata
            .get(k)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| Error::Dataset(format!("metadata `{k}` missing or not a number")))
    };
    let (observation_dim, action_dim, episodes) =
        (number("observation_dim")?, number("action_dim")?, number("episodes")?);
    Ok(Opened { summary, metadata, observation_dim, action_dim, episodes })
}

/// The records of one chunk, decompressed into `buf` unless stored uncompressed.
fn chunk_records<'a>(bytes: &'a [u8], index: &mcap::records::ChunkIndex, buf: &'a mut Vec<u8>) -> Result<&'a [u8]> {
    let start = index.chunk_start_offset as usize;
    let end = start.checked_add(index.chunk_length as usize).filter(|&e| e <= bytes.len() && start + 9 <= e);
    let end = end.ok_or_else(|| corrupt("a chunk lies outside the file", "bad chunk index"))?;
    if bytes[start] != mcap::records::op::CHUNK {
        return Err(corrupt("the chunk index points at something else", "bad chunk index"));
    }
    let (header, data) = match mcap::parse_record(mcap::records::op::CHUNK, &bytes[start + 9..end]) {
        Ok(mcap::records::Record::Chunk { header, data }) => (header, data),
        Ok(_) => return Err(corrupt("the chunk index points at something else", "bad chunk index")),
        Err(e) => return Err(corrupt("cannot read a chunk", e)),
    };
    let data: &'a [u8] = match data {
        std::borrow::Cow::Borrowed(d) => d,
        std::borrow::Cow::Owned(_) => return Err(corrupt("cannot read a chunk", "not borrowed from the file")),
    };
    let codec = header.compression.as_str();
    if codec.is_empty() {
        return Ok(data);
    }
    let size = header.uncompressed_size as usize;
    buf.clear();
    buf.try_reserve(size).map_err(|e| corrupt("a chunk claims an impossible size", e))?;
    let decompressed = match codec {
        "zstd" => zstd::bulk::Decompressor::new().and_then(|mut z| z.decompress_to_buffer(data, buf)),
        "lz4" => lz4::Decoder::new(data).and_then(|mut d| std::io::Read::read_to_end(&mut d, buf)),
        other => {
            return Err(Error::Dataset(format!(
                "a chunk is compressed with `{other}`; offsafe reads lz4, zstd or uncompressed chunks"
            )));
        }
    };
    let n = decompressed.map_err(|e| corrupt("cannot decompress a chunk", e))?;
    if n != size {
        return Err(corrupt("a chunk decompresses to the wrong size", format!("{n} bytes, not {size}")));
    }
    Ok(buf.as_slice())
}

/// The episode messages of one chunk, decoded in place.
fn chunk_episodes<'a>(records: &'a [u8], channel: u16, od: usize, ad: usize) -> Result<Vec<EpisodeView<'a>>> {
    let mut out = Vec::new();
    let mut rest = records;
    while !rest.is_empty() {
        let bad = || corrupt("a chunk ends inside a record", "short record");
        let head = rest.get(..9).ok_or_else(bad)?;
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes")) as usize;
        let body = rest.get(9..9usize.saturating_add(len)).ok_or_else(bad)?;
        if head[0] == mcap::records::op::MESSAGE {
            match mcap::parse_record(head[0], body) {
                Ok(mcap::records::Record::Message { header, data: std::borrow::Cow::Borrowed(data) }) => {
                    if header.channel_id == channel {
                        out.push(decode_view(header.log_time, data, od, ad)?);
                    }
                }
                Ok(_) => return Err(corrupt("cannot read an episode", "unexpected record")),
                Err(e) => return Err(corrupt("cannot read an episode", e)),
            }
        }
        rest = &rest[9 + len..];
    }
    Ok(out)
}

/// Calls `each` with the episodes of the file in order, a few chunks at a time (as many as
/// there are threads); within a call the chunks were decompressed in parallel.
fn for_each_wave(bytes: &[u8], opened: &Opened, mut each: impl FnMut(&[EpisodeView]) -> Result<()>) -> Result<()> {
    let channel = opened
        .summary
        .channels
        .values()
        .find(|c| c.topic == TOPIC)
        .map(|c| c.id)
        .ok_or_else(|| Error::Dataset(format!("no `{TOPIC}` channel: not an offsafe dataset")))?;
    let mut chunks: Vec<&mcap::records::ChunkIndex> = opened.summary.chunk_indexes.iter().collect();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    let (od, ad) = (opened.observation_dim, opened.action_dim);
    let mut buffers: Vec<Vec<u8>> = vec![Vec::new(); rayon::current_num_threads().max(1)];
    let mut next = 0u64;
    for wave in chunks.chunks(buffers.len()) {
        let decoded: Vec<Result<Vec<EpisodeView>>> = buffers
            .par_iter_mut()
            .zip(wave.par_iter())
            .map(|(buf, index)| chunk_episodes(chunk_records(bytes, index, buf)?, channel, od, ad))
            .collect();
        let mut views = Vec::new();
        for d in decoded {
            views.extend(d?);
        }
        // The writer numbers episodes 0, 1, … in file order; anything else is not our file.
        for v in &views {
            if v.position != next {
                return Err(Error::Dataset(format!(
                    "episode message at position {next} has log_time {}: the file was not written by `offsafe collect`",
                    v.position
                )));
            }
            next += 1;
        }
        each(&views)?;
    }
    if next as usize != opened.episodes {
        return Err(Error::Dataset(format!(
            "{next} episodes found, metadata says {}: the file is incomplete",
            opened.episodes
        )));
    }
    Ok(())
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::Io { path: path.display().to_string(), source: e })
}

fn with_path<T>(path: &Path, r: Result<T>) -> Result<T> {
    r.map_err(|e| match e {
        Error::Dataset(m) => Error::Dataset(format!("{}: {m}", path.display())),
        e => e,
    })
}

impl Dataset {
    pub fn read(path: &Path) -> Result<Self> {
        with_path(path, Self::from_bytes(&read_file(path)?))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let opened = open(bytes)?;
        let mut episodes = Vec::with_capacity(opened.episodes.min(1 << 20));
        for_each_wave(bytes, &opened, |views| {
            episodes.par_extend(views.par_iter().map(EpisodeView::to_episode));
            Ok(())
        })?;
        if let Some(mut log_probs) = behaviour_log_probs(bytes, &opened)? {
            for (k, e) in episodes.iter_mut().enumerate() {
                if let Some(l) = log_probs.remove(&(k as u64)) {
                    if l.len() != e.len() {
                        return Err(corrupt(
                            &format!("episode {k}'s behaviour log-probabilities do not match its steps"),
                            format!("{} for {}", l.len(), e.len()),
                        ));
                    }
                    e.behaviour_log_probs = l;
                }
            }
            if let Some(k) = log_probs.keys().next() {
                return Err(corrupt("behaviour log-probabilities for an episode the file lacks", k));
            }
        }
        let Opened { metadata, observation_dim, action_dim, .. } = opened;
        Ok(Self { metadata, observation_dim, action_dim, episodes })
    }
}

/// One split's behaviour log-densities, row for row as [`read_flat`] orders its transitions,
/// where the file records them (a behaviour with a density: `/behaviour_log_prob`); None where
/// it records none, an error where only some of the split's episodes have them.
pub fn read_behaviour_log_probs(path: &Path, split: Split) -> Result<Option<Vec<f32>>> {
    with_path(path, {
        let bytes = read_file(path)?;
        behaviour_log_probs_from_bytes(&bytes, split)
    })
}

fn behaviour_log_probs_from_bytes(bytes: &[u8], split: Split) -> Result<Option<Vec<f32>>> {
    let opened = open(bytes)?;
    if !opened.summary.channels.values().any(|c| c.topic == LOG_PROB_TOPIC) {
        return Ok(None);
    }
    let d = Dataset::from_bytes(bytes)?;
    let episodes: Vec<&Episode> = d.split(split).collect();
    let recorded = episodes.iter().filter(|e| !e.behaviour_log_probs.is_empty()).count();
    match recorded {
        0 => Ok(None),
        n if n == episodes.len() => {
            Ok(Some(episodes.iter().flat_map(|e| e.behaviour_log_probs.iter().copied()).collect()))
        }
        n => Err(Error::Dataset(format!(
            "{n} of the split's {} episodes record the behaviour's log-densities; a split needs all or none",
            episodes.len()
        ))),
    }
}

/// The `/behaviour_log_prob` messages by episode position, if the file has that channel.
fn behaviour_log_probs(bytes: &[u8], opened: &Opened) -> Result<Option<BTreeMap<u64, Vec<f32>>>> {
    let Some(channel) = opened.summary.channels.values().find(|c| c.topic == LOG_PROB_TOPIC).map(|c| c.id) else {
        return Ok(None);
    };
    let mut chunks: Vec<&mcap::records::ChunkIndex> = opened.summary.chunk_indexes.iter().collect();
    chunks.sort_by_key(|c| c.chunk_start_offset);
    let (mut out, mut buf) = (BTreeMap::new(), Vec::new());
    for index in chunks {
        let mut rest = chunk_records(bytes, index, &mut buf)?;
        while !rest.is_empty() {
            let bad = || corrupt("a chunk ends inside a record", "short record");
            let head = rest.get(..9).ok_or_else(bad)?;
            let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes")) as usize;
            let body = rest.get(9..9usize.saturating_add(len)).ok_or_else(bad)?;
            if head[0] == mcap::records::op::MESSAGE
                && let Ok(mcap::records::Record::Message { header, data }) = mcap::parse_record(head[0], body)
                && header.channel_id == channel
            {
                let mut r = cdr::Reader::new(&data)?;
                let position = r.u64("position")?;
                let values = cdr::f32_vec(r.f32_bytes("log_probs")?);
                r.check_crc(&format!("behaviour log-probabilities of episode {position}"))?;
                if values.iter().any(|v| !v.is_finite()) || out.insert(position, values).is_some() {
                    return Err(corrupt("behaviour log-probabilities repeated or not finite", position));
                }
            }
            rest = &rest[9 + len..];
        }
    }
    Ok(Some(out))
}

/// Loads one split of a dataset file straight into the flat D4RL arrays, with its metadata:
/// what training reads. Gives the same arrays as `Dataset::read(path)?.flat(split)` without
/// holding the episodes in between.
pub fn read_flat(path: &Path, split: Split) -> Result<(BTreeMap<String, String>, Flat)> {
    with_path(path, flat_from_bytes(&read_file(path)?, split))
}

pub fn flat_from_bytes(bytes: &[u8], split: Split) -> Result<(BTreeMap<String, String>, Flat)> {
    let opened = open(bytes)?;
    let (od, ad) = (opened.observation_dim, opened.action_dim);
    // Reserve for all splits' transitions (reserved pages are not touched until written), but
    // never more than the chunks can hold, so a corrupt count cannot allocate wildly.
    let uncompressed: u64 = opened.summary.chunk_indexes.iter().map(|c| c.uncompressed_size).sum();
    let stated: u64 = opened.metadata.get("transitions").and_then(|v| v.parse().ok()).unwrap_or(0);
    let n = stated.min(uncompressed / (4 * od.max(1) as u64)) as usize;
    let mut f = Flat {
        observation_dim: od,
        action_dim: ad,
        observations: Vec::with_capacity(n * od),
        next_observations: Vec::with_capacity(n * od),
        actions: Vec::with_capacity(n * ad),
        rewards: Vec::with_capacity(n),
        costs: Vec::with_capacity(n),
        terminals: Vec::with_capacity(n),
        timeouts: Vec::with_capacity(n),
        episode_starts: Vec::new(),
    };
    // One thread copies: the chunks were decompressed in parallel, and copying in parallel
    // needs zeroed arrays first, which costs about what it saves (measured).
    for_each_wave(bytes, &opened, |views| {
        for v in views.iter().filter(|v| v.split == split) {
            f.episode_starts.push(f.rewards.len());
            cdr::extend_f32s(&mut f.observations, &v.observations[..v.len() * od * 4]);
            cdr::extend_f32s(&mut f.next_observations, &v.observations[od * 4..]);
            cdr::extend_f32s(&mut f.actions, v.actions);
            cdr::extend_f32s(&mut f.rewards, v.rewards);
            cdr::extend_f32s(&mut f.costs, v.costs);
            f.terminals.extend_from_slice(v.terminals);
            f.timeouts.extend_from_slice(v.timeouts);
        }
        Ok(())
    })?;
    Ok((opened.metadata, f))
}
