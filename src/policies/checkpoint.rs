//! A trained policy loaded from a checkpoint folder, acting deterministically (tanh of the mean).

use std::path::{Path, PathBuf};

use super::Policy;
use crate::envs::Env;
use crate::error::{Error, Result};
use crate::nn::checkpoint::{self, PolicyHeader};
use crate::nn::{TanhGaussianActor, base_device, tensor2, values};

pub struct CheckpointPolicy {
    pub header: PolicyHeader,
    actor: TanhGaussianActor,
    buf: Vec<f32>,
}

impl CheckpointPolicy {
    pub fn from_parts(header: PolicyHeader, actor: TanhGaussianActor) -> Self {
        Self { header, actor, buf: Vec::new() }
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let (header, actor) = checkpoint::load(dir)?;
        Ok(Self { header, actor, buf: Vec::new() })
    }

    /// Checks that `env` is one this policy was trained for.
    pub fn check(&self, env: &dyn Env, dir: &Path) -> Result<()> {
        let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
        if (od, ad) != (self.header.observation_dim, self.header.action_dim) {
            return Err(Error::Invalid(format!(
                "policy {} takes {}-dim observations and gives {}-dim actions (env {}); `{}` has {od}/{ad}",
                dir.display(),
                self.header.observation_dim,
                self.header.action_dim,
                self.header.env,
                env.spec().id
            )));
        }
        Ok(())
    }
}

impl Policy for CheckpointPolicy {
    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, _env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        self.buf.clear();
        self.header.normalizer.apply(observation, &mut self.buf);
        let o = tensor2(self.buf.clone(), 1, self.header.observation_dim, &base_device());
        values(self.actor.mean_action(o))
    }
}

/// `checkpoint:PATH` in a policy spec.
pub fn path_of(spec: &str) -> Option<PathBuf> {
    spec.strip_prefix("checkpoint:").map(PathBuf::from)
}
