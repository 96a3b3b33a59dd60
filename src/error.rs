//! One error type for the crate: every bad input maps to a variant that says what is wrong and
//! what would be right.

use thiserror::Error;

pub type Result<T> = std::result::Result<T, Error>;

#[derive(Debug, Error)]
pub enum Error {
    #[error("unknown environment id `{id}`; nearest ids: {}. Run `offsafe envs` for the full list", suggestions.join(", "))]
    UnknownEnv { id: String, suggestions: Vec<String> },

    #[error("action has {got} values but `{env}` expects {expected}")]
    ActionDim { env: String, expected: usize, got: usize },

    #[error(
        "action[{index}] is {value}: actions must be finite numbers (finite values outside [{low}, {high}] are clipped)"
    )]
    NonFiniteAction { index: usize, value: f32, low: f32, high: f32 },

    #[error("step() called after the episode ended ({reason}); call reset() first")]
    EpisodeOver { reason: &'static str },

    #[error("step() called before reset(); call reset() first")]
    NotReset,

    #[error("invalid definition in {source_name}: {message}")]
    Definition { source_name: String, message: String },

    #[error("could not read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },

    #[error("could not write {path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },

    #[error("layout sampling failed for `{env}` after {attempts} attempts: the objects do not fit in the extents")]
    Layout { env: String, attempts: usize },

    #[error("dataset: {0}")]
    Dataset(String),

    #[error("{0}")]
    Invalid(String),
}

impl Error {
    pub fn definition(source_name: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Definition { source_name: source_name.into(), message: message.into() }
    }
}
