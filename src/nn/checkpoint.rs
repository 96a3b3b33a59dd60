//! Policy checkpoints: a folder with `policy.json` (architecture, env, observation normalizer,
//! training facts) and `actor.safetensors`, each written atomically with a SHA-256 manifest;
//! online runs add their critics (`critic.safetensors`, `cost_critic.safetensors`) so a run can
//! go on from a checkpoint with the values it learned.

use std::path::Path;

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::{Actor, BcqActor, Normalizer, TanhGaussianActor, base_device};
use crate::envs::locomotion::EnvOptions;
use crate::error::{Error, Result};

pub const FORMAT: &str = "offsafe-policy-1";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PolicyHeader {
    pub format: String,
    pub algo: String,
    pub env: String,
    #[serde(default)]
    pub options: EnvOptions,
    pub observation_dim: usize,
    pub action_dim: usize,
    pub hidden: Vec<usize>,
    pub normalizer: Normalizer,
    pub steps: u64,
    pub seed: u64,
    /// Mean return and cost of the deterministic policy at save time, if evaluated.
    pub eval_return: Option<f64>,
    pub eval_cost: Option<f64>,
    /// Which network `actor.safetensors` holds (default: a tanh-Gaussian actor).
    #[serde(default)]
    pub actor: ActorKind,
    /// Env steps each of the policy's actions is held for (SAC's `action_repeat`); absent: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_repeat: Option<usize>,
    /// The env action is this times the actor's (SAC's `action_scale`); absent: 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_scale: Option<f32>,
    /// The policy takes its remaining cost budget as a last observation entry (SAC's `budget`,
    /// Sauté RL): [`budget_left`] of this and the episode's cost so far; absent: it does not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget: Option<f64>,
    /// With `budget`: (start, steps) — the budget is released over the episode, `start` from
    /// the first step and the rest linearly over `steps` env steps (SAC's `budget_start`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget_release: Option<(f64, u64)>,
    /// Recovery RL's switch (Thananjeyan et al. 2021): once the episode's cost passes this, the
    /// policy saved in the folder's `recovery/` subfolder acts for the rest of the episode
    /// (e.g. one trained to stop spending once a budget is gone); absent: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recovery_above_cost: Option<f64>,
    /// SHA-256 of `actor.safetensors`, so damaged weights are refused even without their
    /// `.sha256` manifest (written by [`save_actor`]; absent in older checkpoints, which then
    /// need the manifest).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor_sha256: Option<String>,
}

/// The subfolder of a checkpoint with `recovery_above_cost` that holds the recovery policy.
pub const RECOVERY: &str = "recovery";

/// The cost a budget allows after `t` env steps of an episode: all of it, or with a release
/// `(start, steps)` `start` plus the rest in proportion to `t / steps`.
pub fn budget_allowed(budget: f64, release: Option<(f64, u64)>, t: u64) -> f64 {
    match release {
        None => budget,
        Some((start, steps)) => start + (budget - start) * (t as f64 / steps.max(1) as f64).min(1.0),
    }
}

/// The remaining-budget input of a policy trained with a cost budget (Sauté RL's safety state):
/// `(allowed − cost so far) / budget` after `t` env steps, 1 at an episode's start (without a
/// release) and 0 once what is allowed is spent, clipped to [−1, 1] so an overspent episode does
/// not take the input far from what training saw.
pub fn budget_left(budget: f64, release: Option<(f64, u64)>, t: u64, episode_cost: f64) -> f32 {
    ((budget_allowed(budget, release, t) - episode_cost) / budget).clamp(-1.0, 1.0) as f32
}

/// What a policy with `budget` (None: none) takes after `t` env steps and `episode_cost`: the
/// env's observation, followed by [`budget_left`] where there is a budget.
pub fn with_budget_input<'a>(
    env_obs: &'a [f32],
    budget: Option<f64>,
    release: Option<(f64, u64)>,
    t: u64,
    episode_cost: f64,
) -> std::borrow::Cow<'a, [f32]> {
    match budget {
        None => std::borrow::Cow::Borrowed(env_obs),
        Some(b) => {
            let mut o = env_obs.to_vec();
            o.push(budget_left(b, release, t, episode_cost));
            std::borrow::Cow::Owned(o)
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Default)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ActorKind {
    #[default]
    TanhGaussian,
    /// BCQ's decoder + perturbation (`hidden` is the perturbation network's).
    Bcq { vae_hidden: Vec<usize>, phi: f32 },
}

pub fn save(dir: &Path, header: &PolicyHeader, actor: &TanhGaussianActor) -> Result<()> {
    save_actor(dir, header, &Actor::Gaussian(actor.clone()))
}

/// Writes the actor's weights, then `policy.json` with their SHA-256 in it.
pub fn save_actor(dir: &Path, header: &PolicyHeader, actor: &Actor) -> Result<()> {
    let weights = dir.join("actor.safetensors");
    let digest = match (actor, &header.actor) {
        (Actor::Gaussian(a), ActorKind::TanhGaussian) => save_module(&weights, a)?,
        (Actor::Bcq { net, .. }, ActorKind::Bcq { .. }) => save_module(&weights, net)?,
        _ => return Err(Error::Invalid("the header's actor kind does not match the network".into())),
    };
    let header = PolicyHeader { actor_sha256: Some(digest), ..header.clone() };
    let json = serde_json::to_vec_pretty(&header).map_err(|e| Error::Invalid(e.to_string()))?;
    crate::output::write_with_manifest(&dir.join("policy.json"), &json, crate::output::Overwrite::Replace)?;
    Ok(())
}

/// Writes `module`'s parameters to `path` as canonical safetensors (with its SHA-256 manifest);
/// returns the digest.
pub fn save_module<M: ModuleSnapshot>(path: &Path, module: &M) -> Result<String> {
    let mut store = SafetensorsStore::from_bytes(None);
    let what = |e: &dyn std::fmt::Display| Error::Invalid(format!("cannot serialize {}: {e}", path.display()));
    module.save_into(&mut store).map_err(|e| what(&e))?;
    let bytes = store.get_bytes().map_err(|e| what(&e))?;
    crate::output::write_with_manifest(path, &canonical_safetensors(&bytes)?, crate::output::Overwrite::Replace)
}

/// Loads the parameters at `path` (written by [`save_module`], checked against its manifest)
/// into `module`, which must have the same architecture.
pub fn load_module<M: ModuleSnapshot>(path: &Path, module: &mut M) -> Result<()> {
    let mut store = SafetensorsStore::from_bytes(Some(read_verified(path, None)?));
    module
        .load_from(&mut store)
        .map_err(|e| Error::Invalid(format!("{}: cannot load it into this network ({e})", path.display())))?;
    Ok(())
}

/// The bytes of `path`, refused unless they match the SHA-256 `expected` (a header's record) or,
/// without one, the SHA-256 in the file's `.sha256` manifest: weights nothing vouches for are
/// not loaded.
fn read_verified(path: &Path, expected: Option<&str>) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io { path: path.display().to_string(), source: e })?;
    let actual = crate::output::sha256_hex(&bytes);
    let (what, recorded) = match expected {
        Some(e) => ("the SHA-256 its policy.json records", Some(e.to_string())),
        None => {
            let manifest = crate::output::manifest_path(path);
            let text = std::fs::read_to_string(&manifest).ok();
            ("its .sha256 manifest", text.and_then(|t| t.split_whitespace().next().map(str::to_string)))
        }
    };
    match recorded {
        Some(r) if r == actual => Ok(bytes),
        Some(_) => Err(Error::Invalid(format!("{} differs from {what}: the file is damaged", path.display()))),
        None => Err(Error::Invalid(format!(
            "{}: nothing to check it against (no actor_sha256 in policy.json and no .sha256 manifest); refusing unverified weights",
            path.display()
        ))),
    }
}

/// Rewrites a safetensors file's JSON header with sorted keys (burn writes its metadata from a
/// hash map, in a different order each process), so the same weights give the same bytes.
/// The header stays padded to 8 bytes; tensor offsets are relative to the data and unchanged.
fn canonical_safetensors(bytes: &[u8]) -> Result<Vec<u8>> {
    let bad = || Error::Invalid("burn wrote a malformed safetensors buffer".into());
    let n = u64::from_le_bytes(bytes.get(..8).ok_or_else(bad)?.try_into().map_err(|_| bad())?) as usize;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(8..8 + n).ok_or_else(bad)?).map_err(|_| bad())?;
    let mut text = serde_json::to_vec(&header).map_err(|_| bad())?;
    while text.len() % 8 != 0 {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

/// The largest network width a header may name (far above any real one), so a damaged header
/// cannot ask for an impossible allocation.
const MAX_WIDTH: usize = 1 << 16;

impl PolicyHeader {
    /// Parses and checks `policy.json`'s bytes (of the checkpoint in `dir`, for messages).
    pub fn parse(bytes: &[u8], dir: &Path) -> Result<Self> {
        let header: PolicyHeader = serde_json::from_slice(bytes)
            .map_err(|e| Error::Invalid(format!("{}: not a policy header ({e})", dir.join("policy.json").display())))?;
        if header.format != FORMAT {
            return Err(Error::Invalid(format!("{}: format {:?}, expected {FORMAT:?}", dir.display(), header.format)));
        }
        if let Some(k) = header.action_scale.filter(|k| !(k.is_finite() && *k > 0.0 && *k <= 1.0)) {
            return Err(Error::Invalid(format!("{}: action_scale {k} is not a factor in (0, 1]", dir.display())));
        }
        if let Some(b) = header.budget.filter(|b| !(b.is_finite() && *b > 0.0)) {
            return Err(Error::Invalid(format!("{}: budget {b} is not a cost budget > 0", dir.display())));
        }
        if let Some((start, steps)) = header.budget_release
            && !(header.budget.is_some() && start.is_finite() && start >= 0.0 && steps > 0)
        {
            return Err(Error::Invalid(format!(
                "{}: budget_release ({start}, {steps}) needs a budget, a start ≥ 0 and steps > 0",
                dir.display()
            )));
        }
        if header.budget.is_some() && header.observation_dim == 0 {
            return Err(Error::Invalid(format!(
                "{}: a policy with a budget input takes at least that one observation entry",
                dir.display()
            )));
        }
        if let Some(c) = header.recovery_above_cost.filter(|c| !(c.is_finite() && *c >= 0.0)) {
            return Err(Error::Invalid(format!("{}: recovery_above_cost {c} is not a cost ≥ 0", dir.display())));
        }
        if header.action_repeat == Some(0) {
            return Err(Error::Invalid(format!(
                "{}: action_repeat 0 (a policy holds each action ≥ 1 step)",
                dir.display()
            )));
        }
        let vae_zero = matches!(&header.actor, ActorKind::Bcq { vae_hidden, .. } if vae_hidden.contains(&0) || vae_hidden.is_empty());
        let widths = [header.observation_dim, header.action_dim].into_iter().chain(header.hidden.iter().copied());
        if vae_zero || widths.clone().any(|w| w == 0) || widths.clone().any(|w| w > MAX_WIDTH) {
            return Err(Error::Invalid(format!(
                "{}: observation_dim, action_dim and every hidden width must be in 1..={MAX_WIDTH}",
                dir.display()
            )));
        }
        let n = &header.normalizer;
        if n.enabled && !(n.mean.len() == header.observation_dim && n.var.len() == header.observation_dim) {
            return Err(Error::Invalid(format!(
                "{}: the observation normalizer's mean and var must have observation_dim ({}) entries each",
                dir.display(),
                header.observation_dim
            )));
        }
        Ok(header)
    }
}

pub fn load(dir: &Path) -> Result<(PolicyHeader, Actor)> {
    load_on(dir, &base_device())
}

/// [`load`] onto `device` (the training device, to go on training a saved actor).
pub fn load_on(dir: &Path, device: &Device) -> Result<(PolicyHeader, Actor)> {
    let read = |name: &str| {
        let p = dir.join(name);
        std::fs::read(&p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })
    };
    let header = PolicyHeader::parse(&read("policy.json")?, dir)?;
    let bytes = read_verified(&dir.join("actor.safetensors"), header.actor_sha256.as_deref())?;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let mut store = SafetensorsStore::from_bytes(Some(bytes));
    let bad = |e: burn::store::SafetensorsStoreError| {
        Error::Invalid(format!("{}: cannot load the actor ({e})", dir.display()))
    };
    let (od, ad) = (header.observation_dim, header.action_dim);
    let actor = match &header.actor {
        ActorKind::TanhGaussian => {
            let mut a = TanhGaussianActor::new(od, ad, &header.hidden, &mut rng, device);
            a.load_from(&mut store).map_err(bad)?;
            Actor::Gaussian(a)
        }
        ActorKind::Bcq { vae_hidden, phi } => {
            let mut net = BcqActor::new(od, ad, vae_hidden, &header.hidden, &mut rng, device);
            net.load_from(&mut store).map_err(bad)?;
            Actor::Bcq { net, phi: *phi }
        }
    };
    Ok((header, actor))
}
