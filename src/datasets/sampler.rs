//! Sampling contiguous windows of n steps for multi-step methods (CPQL's Peng's Q(λ) targets).
//! A window never crosses an episode boundary; near an episode's end it is shorter than n, and
//! its `end_kind` says whether the episode ended there by termination or by time limit.

use rand::Rng;

use super::Flat;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// First transition in the flat arrays.
    pub start: usize,
    /// Number of transitions (1..=n).
    pub len: usize,
}

pub struct SegmentSampler {
    windows: Vec<Window>,
    pub n: usize,
}

impl SegmentSampler {
    /// Every window start of every episode: `len = min(n, steps left in the episode)`.
    pub fn new(flat: &Flat, n: usize) -> Self {
        let n = n.max(1);
        let mut windows = Vec::with_capacity(flat.len());
        let mut ends = flat.episode_starts.iter().skip(1).copied().chain(std::iter::once(flat.len()));
        for &s in &flat.episode_starts {
            let e = ends.next().unwrap_or(flat.len());
            for t in s..e {
                windows.push(Window { start: t, len: n.min(e - t) });
            }
        }
        Self { windows, n }
    }

    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    pub fn windows(&self) -> &[Window] {
        &self.windows
    }

    /// `batch` windows drawn uniformly with replacement.
    pub fn sample(&self, rng: &mut impl Rng, batch: usize) -> Vec<Window> {
        if self.windows.is_empty() {
            return Vec::new();
        }
        (0..batch).map(|_| self.windows[rng.random_range(0..self.windows.len())]).collect()
    }
}
