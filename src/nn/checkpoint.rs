//! Policy checkpoints: a folder with `policy.json` (architecture, env, observation normalizer,
//! training facts) and `actor.safetensors`, each written atomically with a SHA-256 manifest;
//! online runs add their critics (`critic.safetensors`, `cost_critic.safetensors`) so a run can
//! go on from a checkpoint with the values it learned.

use std::path::Path;

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::{Actor, BcqActor, BcqSelectActor, Normalizer, SwitchActor, TanhGaussianActor, base_device};
use crate::envs::locomotion::EnvOptions;
use crate::envs::wrappers::{BudgetRelease, WrapperSpec};
use crate::error::{Error, Result};

pub const FORMAT: &str = "offsafe-policy-1";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(from = "StoredHeader")]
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
    /// The wrapper stack the policy was trained under, innermost first; it acts through the
    /// part of it that [`WrapperSpec::acts_through`] (`observation_dim` counts the inputs those
    /// add). Empty: the plain env.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub wrappers: Vec<WrapperSpec>,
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

/// `policy.json` as stored: the header, and in checkpoints written before wrapper stacks the
/// fields that said the same (`action_scale`, `budget`, `budget_release`, `action_repeat`),
/// which reading turns into the stack they stood for.
#[derive(Deserialize)]
struct StoredHeader {
    format: String,
    algo: String,
    env: String,
    #[serde(default)]
    options: EnvOptions,
    observation_dim: usize,
    action_dim: usize,
    hidden: Vec<usize>,
    normalizer: Normalizer,
    steps: u64,
    seed: u64,
    eval_return: Option<f64>,
    eval_cost: Option<f64>,
    #[serde(default)]
    actor: ActorKind,
    #[serde(default)]
    wrappers: Vec<WrapperSpec>,
    #[serde(default)]
    recovery_above_cost: Option<f64>,
    #[serde(default)]
    actor_sha256: Option<String>,
    #[serde(default)]
    action_repeat: Option<usize>,
    #[serde(default)]
    action_scale: Option<f32>,
    #[serde(default)]
    budget: Option<f64>,
    #[serde(default)]
    budget_release: Option<(f64, u64)>,
}

impl From<StoredHeader> for PolicyHeader {
    fn from(h: StoredHeader) -> Self {
        // The order the older trainer applied them in: scaled actions, the budget input, the
        // decision held outermost.
        let mut wrappers = Vec::new();
        if let Some(k) = h.action_scale {
            wrappers.push(WrapperSpec::ScaleAction { scale: k as f64 });
        }
        if let Some(budget) = h.budget {
            let release = h.budget_release.map(|(start, steps)| BudgetRelease { start, steps });
            wrappers.push(WrapperSpec::Saute {
                budget,
                release,
                cost_penalty: 0.0,
                reward_weight: 0.0,
                keeps_losses: false,
            });
        }
        if let Some(repeat) = h.action_repeat {
            wrappers.push(WrapperSpec::ActionRepeat { repeat });
        }
        wrappers.extend(h.wrappers);
        PolicyHeader {
            format: h.format,
            algo: h.algo,
            env: h.env,
            options: h.options,
            observation_dim: h.observation_dim,
            action_dim: h.action_dim,
            hidden: h.hidden,
            normalizer: h.normalizer,
            steps: h.steps,
            seed: h.seed,
            eval_return: h.eval_return,
            eval_cost: h.eval_cost,
            actor: h.actor,
            wrappers,
            recovery_above_cost: h.recovery_above_cost,
            actor_sha256: h.actor_sha256,
        }
    }
}

/// The subfolder of a checkpoint with `recovery_above_cost` that holds the recovery policy.
pub const RECOVERY: &str = "recovery";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Default)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ActorKind {
    #[default]
    TanhGaussian,
    /// BCQ's decoder + perturbation (`hidden` is the perturbation network's).
    Bcq { vae_hidden: Vec<usize>, phi: f32 },
    /// BCQ acting by argmax of its first critic over `candidates` decoded, perturbed actions.
    BcqSelect { vae_hidden: Vec<usize>, phi: f32, critic_hidden: Vec<usize>, candidates: usize },
    /// CAPS's heads and critics switched by a cost threshold (`hidden` is the heads' trunk);
    /// `normalizer` is the env observation's (the header's passes the raw input through).
    Switch { heads: usize, critic_hidden: Vec<usize>, normalizer: Normalizer },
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
        (Actor::BcqSelect { net, .. }, ActorKind::BcqSelect { .. }) => save_module(&weights, net)?,
        (Actor::Switch { net, .. }, ActorKind::Switch { .. }) => save_module(&weights, net)?,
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
/// The most candidates BCQ's selection may name (its paper: 100).
const MAX_CANDIDATES: usize = 1 << 12;

impl PolicyHeader {
    /// Parses and checks `policy.json`'s bytes (of the checkpoint in `dir`, for messages).
    pub fn parse(bytes: &[u8], dir: &Path) -> Result<Self> {
        let header: PolicyHeader = serde_json::from_slice(bytes)
            .map_err(|e| Error::Invalid(format!("{}: not a policy header ({e})", dir.join("policy.json").display())))?;
        if header.format != FORMAT {
            return Err(Error::Invalid(format!("{}: format {:?}, expected {FORMAT:?}", dir.display(), header.format)));
        }
        for w in &header.wrappers {
            w.check().map_err(|e| Error::Invalid(format!("{}: {e}", dir.display())))?;
        }
        if header.observation_dim <= crate::envs::wrappers::added_inputs(&header.wrappers) {
            return Err(Error::Invalid(format!(
                "{}: observation_dim {} leaves no entry of the env's beside the wrappers' inputs",
                dir.display(),
                header.observation_dim
            )));
        }
        if let Some(c) = header.recovery_above_cost.filter(|c| !(c.is_finite() && *c >= 0.0)) {
            return Err(Error::Invalid(format!("{}: recovery_above_cost {c} is not a cost ≥ 0", dir.display())));
        }
        let empty: &[usize] = &[];
        let (vae, critic) = match &header.actor {
            ActorKind::TanhGaussian => (empty, empty),
            ActorKind::Bcq { vae_hidden, .. } => (vae_hidden.as_slice(), empty),
            ActorKind::BcqSelect { vae_hidden, critic_hidden, candidates, .. } => {
                if !(1..=MAX_CANDIDATES).contains(candidates) {
                    return Err(Error::Invalid(format!(
                        "{}: BCQ's candidates = {candidates}, expected 1..={MAX_CANDIDATES}",
                        dir.display()
                    )));
                }
                if critic_hidden.is_empty() {
                    return Err(Error::Invalid(format!("{}: BCQ's critic_hidden is empty", dir.display())));
                }
                (vae_hidden.as_slice(), critic_hidden.as_slice())
            }
            ActorKind::Switch { heads, critic_hidden, normalizer } => {
                let od = header.observation_dim.saturating_sub(1);
                let matches = !normalizer.enabled || (normalizer.mean.len() == od && normalizer.var.len() == od);
                if !(1..=MAX_CANDIDATES).contains(heads) || critic_hidden.is_empty() || !matches {
                    return Err(Error::Invalid(format!(
                        "{}: a switch needs 1..={MAX_CANDIDATES} heads, critic widths and an observation normalizer of observation_dim − 1 entries",
                        dir.display()
                    )));
                }
                (empty, critic_hidden.as_slice())
            }
        };
        let vae_zero = matches!(header.actor, ActorKind::Bcq { .. } | ActorKind::BcqSelect { .. }) && vae.is_empty();
        let widths = [header.observation_dim, header.action_dim]
            .into_iter()
            .chain(header.hidden.iter().copied())
            .chain(vae.iter().copied())
            .chain(critic.iter().copied());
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
        ActorKind::BcqSelect { vae_hidden, phi, critic_hidden, candidates } => {
            let mut net =
                BcqSelectActor::new(od, ad, vae_hidden, &header.hidden, critic_hidden, *candidates, &mut rng, device);
            net.load_from(&mut store).map_err(bad)?;
            Actor::BcqSelect { net, phi: *phi }
        }
        ActorKind::Switch { heads, critic_hidden, normalizer } => {
            let mut net = SwitchActor::new(od - 1, ad, *heads, &header.hidden, critic_hidden, &mut rng, device);
            net.load_from(&mut store).map_err(bad)?;
            Actor::Switch { net, normalizer: normalizer.clone() }
        }
    };
    Ok((header, actor))
}
