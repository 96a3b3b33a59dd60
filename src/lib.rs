//! offsafe: offline and offline-safe reinforcement learning benchmarks on Rapier physics.
//!
//! Layout mirrors the architecture:
//! - [`sim`]: the physics pieces (robot dynamics laws, contacts, the Rapier world for free objects);
//! - [`envs`]: the environment API, declarative definitions, the registry and the tasks;
//! - [`policies`]: rollout policies (uniform random, privileged scripted controller);
//! - [`rollout`]: running episodes and summarizing them;
//! - [`output`]: the one path every written file takes (claims, locks, atomic renames);
//! - [`cli`]: the `offsafe` command line.

pub mod algorithms;
pub mod alloc;
pub mod cli;
pub mod datasets;
pub mod envs;
pub mod error;
pub mod evaluation;
pub mod nn;
pub mod output;
pub mod pipeline;
pub mod policies;
pub mod rollout;
pub mod runs;
pub mod sim;

pub use envs::{Env, Step, StepInfo, make, registry};
pub use error::{Error, Result};
