//! Little-endian CDR (the `cdr` MCAP message encoding) for the episode message: a 4-byte
//! encapsulation header, then fields aligned to their size, sequences as a u32 count followed
//! by packed elements. Standard MCAP tools (Foxglove, mcap-ros2-support) decode it with the
//! `ros2msg` schema in `EPISODE_SCHEMA`.

use crate::error::{Error, Result};

pub const EPISODE_SCHEMA_NAME: &str = "offsafe/msg/Episode";
pub const EPISODE_SCHEMA: &str = "\
# One episode, columnar. T = number of steps.
uint32 episode          # position in the dataset (per split)
uint8 split             # 0 = train, 1 = validation
uint64 candidate        # index in the collection's candidate stream
uint64 seed             # the env's reset seed; replaying the actions from it reproduces the observations
string policy           # behaviour policy of this episode
uint32 observation_dim
uint32 action_dim
float32[] observations  # (T + 1) x observation_dim, row-major; the last row follows the last action
float32[] actions       # T x action_dim
float32[] rewards       # T
float32[] costs         # T
uint8[] terminals       # T, 1 where the episode ended inside the MDP
uint8[] timeouts        # T, 1 where the time limit cut it
uint32 crc32            # CRC-32 of every byte of the message before this field
";

pub const LOG_PROB_SCHEMA_NAME: &str = "offsafe/msg/BehaviourLogProb";
pub const LOG_PROB_SCHEMA: &str = "\
# The behaviour policy's log-density of each action of one episode, log mu(a_t | s_t), where
# every action was a sample from a known density (a checkpoint acting with sample=1).
uint64 position         # the episode message's position (its log_time)
float32[] log_probs     # T
uint32 crc32            # CRC-32 of every byte of the message before this field
";

pub struct Writer {
    pub buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Self { buf: vec![0x00, 0x01, 0x00, 0x00] }
    }
}

impl Writer {
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    pub fn f32s(&mut self, v: &[f32]) {
        self.u32(v.len() as u32);
        self.buf.reserve(v.len() * 4);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub fn u8s(&mut self, v: &[u8]) {
        self.u32(v.len() as u32);
        self.buf.extend_from_slice(v);
    }
    /// Appends the CRC-32 of everything written so far (aligned like any u32).
    pub fn finish_with_crc(mut self) -> Vec<u8> {
        self.align(4);
        let crc = crc32fast::hash(&self.buf);
        self.buf.extend_from_slice(&crc.to_le_bytes());
        self.buf
    }
}

pub struct Reader<'a> {
    buf: &'a [u8],
    at: usize,
}

fn short(what: &str) -> Error {
    Error::Dataset(format!("episode message ends inside `{what}`: the file is corrupt"))
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Result<Self> {
        if buf.len() < 4 || buf[..2] != [0x00, 0x01] {
            return Err(Error::Dataset("episode message is not little-endian CDR".into()));
        }
        Ok(Self { buf, at: 4 })
    }
    fn align(&mut self, n: usize) {
        while !(self.at - 4).is_multiple_of(n) {
            self.at += 1;
        }
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.buf.len()).ok_or_else(|| short(what))?;
        let s = &self.buf[self.at..end];
        self.at = end;
        Ok(s)
    }
    pub fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    pub fn u32(&mut self, what: &str) -> Result<u32> {
        self.align(4);
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    pub fn u64(&mut self, what: &str) -> Result<u64> {
        self.align(8);
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    /// A string, borrowed from the message.
    pub fn str(&mut self, what: &str) -> Result<&'a str> {
        let n = self.u32(what)? as usize;
        let bytes = self.take(n, what)?;
        let text = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        std::str::from_utf8(text).map_err(|_| Error::Dataset(format!("`{what}` is not UTF-8: the file is corrupt")))
    }
    /// A float32 sequence, borrowed as its little-endian bytes (the message need not be aligned
    /// in memory, so the floats are decoded where they are copied: see [`extend_f32s`]).
    pub fn f32_bytes(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.u32(what)? as usize;
        self.take(n.checked_mul(4).ok_or_else(|| short(what))?, what)
    }
    /// A uint8 sequence, borrowed.
    pub fn u8s(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }
    /// Reads the trailing CRC-32 and checks it against the bytes before it.
    pub fn check_crc(&mut self, what: &str) -> Result<()> {
        self.align(4);
        let covered = self.at;
        let stored = u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes"));
        if crc32fast::hash(&self.buf[..covered]) != stored {
            return Err(Error::Dataset(format!("{what} fails its CRC-32 check: the file is corrupt")));
        }
        Ok(())
    }
}

/// Appends little-endian float32 bytes to `out`.
pub fn extend_f32s(out: &mut Vec<f32>, bytes: &[u8]) {
    out.extend(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])));
}

/// Little-endian float32 bytes as a vector.
pub fn f32_vec(bytes: &[u8]) -> Vec<f32> {
    let mut v = Vec::with_capacity(bytes.len() / 4);
    extend_f32s(&mut v, bytes);
    v
}
