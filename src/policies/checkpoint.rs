//! A trained policy loaded from a checkpoint folder. Its network acts with tanh of its mean, or,
//! with probability `sample_probability` per step, samples from its Gaussian (NeoRL's behaviour
//! rule takes the mean 80 % of the time and a sample 20 %: `checkpoint:PATH?sample=0.2`). It acts
//! through the wrappers it was trained under (its header's stack: held decisions, scaled actions,
//! Sauté budget inputs read from the env's cost so far), and a checkpoint with
//! `recovery_above_cost` is the pair that hands over to the policy in its `recovery/` folder.

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::handover::HandOver;
use super::wrapped::ActingThrough;
use super::{Policy, PolicySpec};
use crate::envs::Env;
use crate::error::{Error, Result};
use crate::nn::checkpoint::{self, PolicyHeader};
use crate::nn::{Actor, base_device, tensor2, values};

/// A checkpoint's network on the observations it takes (the env's, then the wrappers' inputs).
pub struct Network {
    actor: Actor,
    normalizer: crate::nn::Normalizer,
    input_dim: usize,
    action_dim: usize,
    buf: Vec<f32>,
    sample_probability: f64,
    rng: ChaCha8Rng,
    /// Leading observation entries the policy does not take (the root's x, y when the env
    /// includes them and the policy was trained without).
    skip: usize,
    /// log π(a|s) of the last action, when every action is a sample from a density.
    last_log_prob: Option<f64>,
}

impl Network {
    fn new(header: &PolicyHeader, actor: Actor) -> Self {
        Self {
            actor,
            normalizer: header.normalizer.clone(),
            input_dim: header.observation_dim,
            action_dim: header.action_dim,
            buf: Vec::new(),
            sample_probability: 0.0,
            rng: ChaCha8Rng::seed_from_u64(0),
            skip: 0,
            last_log_prob: None,
        }
    }
}

impl Policy for Network {
    fn reset(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.rng.set_stream(4);
    }

    /// The mean, or with `sample_probability` a sample.
    fn act(&mut self, _env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        self.action(observation)
    }

    fn last_log_prob(&self) -> Option<f64> {
        self.last_log_prob
    }
}

impl Network {
    fn action(&mut self, observation: &[f32]) -> Vec<f32> {
        self.buf.clear();
        self.normalizer.apply(&observation[self.skip..], &mut self.buf);
        let device = base_device();
        let o = tensor2(self.buf.clone(), 1, self.input_dim, &device);
        if self.sample_probability > 0.0 && self.rng.random::<f64>() < self.sample_probability {
            let ad = self.action_dim;
            let eps: Vec<f32> =
                (0..ad).map(|_| crate::envs::locomotion::standard_normal(&mut self.rng) as f32).collect();
            let action = values(self.actor.sample(o.clone(), tensor2(eps, 1, ad, &device)));
            // A density only where every action is a sample (a mixture with the mean has none),
            // taken at the f32 action as recorded, as off-policy evaluation takes a target's.
            self.last_log_prob = if self.sample_probability >= 1.0 {
                self.actor.log_prob(o, tensor2(action.clone(), 1, ad, &device)).map(|l| values(l)[0] as f64)
            } else {
                None
            };
            action
        } else {
            self.last_log_prob = None;
            values(self.actor.mean_action(o))
        }
    }
}

impl Network {
    /// The mean actions for rows of observations (n × the env's observation size), in one
    /// forward pass.
    fn mean_actions(&self, rows: &[f32], n: usize) -> Vec<f32> {
        values(self.actor.mean_action(self.inputs(rows, n)))
    }

    /// log π(a|s) for rows of observations and actions (n of each, row-major), in one forward
    /// pass; None where the actor has no density.
    fn log_probs(&self, rows: &[f32], actions: &[f32], n: usize) -> Option<Vec<f32>> {
        let a = tensor2(actions.to_vec(), n, self.action_dim, &base_device());
        self.actor.log_prob(self.inputs(rows, n), a).map(values)
    }

    /// Rows of raw observations as the actor's normalized input, [n, input_dim].
    fn inputs(&self, rows: &[f32], n: usize) -> burn::tensor::Tensor<2> {
        let width = rows.len() / n.max(1);
        let mut buf = Vec::with_capacity(n * self.input_dim);
        for row in rows.chunks(width.max(1)) {
            self.normalizer.apply(&row[self.skip..], &mut buf);
        }
        tensor2(buf, n, self.input_dim, &base_device())
    }
}

/// How a loaded checkpoint acts: its network through its wrappers, or the Recovery RL pair
/// (with the recovery policy's header).
enum Acting {
    Single(Box<ActingThrough<Network>>),
    Pair(Box<HandOver<ActingThrough<Network>, ActingThrough<Network>>>, Box<PolicyHeader>),
}

pub struct CheckpointPolicy {
    pub header: PolicyHeader,
    acting: Acting,
}

impl CheckpointPolicy {
    /// A policy from a header and its actor (no recovery policy).
    pub fn from_parts(header: PolicyHeader, actor: impl Into<Actor>) -> Self {
        let acting =
            Acting::Single(Box::new(ActingThrough::new(Network::new(&header, actor.into()), &header.wrappers)));
        Self { header, acting }
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let (header, actor) = checkpoint::load(dir)?;
        let Some(above) = header.recovery_above_cost else { return Ok(Self::from_parts(header, actor)) };
        let sub = dir.join(checkpoint::RECOVERY);
        let (h, a) = checkpoint::load(&sub).map_err(|e| {
            Error::Invalid(format!(
                "{}: recovery_above_cost needs the recovery policy in {}: {e}",
                dir.display(),
                sub.display()
            ))
        })?;
        if h.recovery_above_cost.is_some() {
            return Err(Error::Invalid(format!("{}: a recovery policy cannot have its own", sub.display())));
        }
        let first = ActingThrough::new(Network::new(&header, actor), &header.wrappers);
        let second = ActingThrough::new(Network::new(&h, a), &h.wrappers);
        Ok(Self { header, acting: Acting::Pair(Box::new(HandOver::new(first, second, above)), Box::new(h)) })
    }

    /// The recovery policy's header, if this is a pair (the recovery policy acts once the
    /// episode's cost passes `recovery_above_cost`).
    pub fn recovery(&self) -> Option<&PolicyHeader> {
        match &self.acting {
            Acting::Single(_) => None,
            Acting::Pair(_, h) => Some(h),
        }
    }

    /// The action for one observation of the plain env, for a caller that steps the env itself
    /// and hands over only observations (the Python package's batch policies). None where the
    /// policy needs more than the observation: a stack it acts through (held decisions, scaled
    /// actions, budget inputs) or a recovery pair reading the episode's cost.
    pub fn act_on_observation(&mut self, observation: &[f32]) -> Option<Vec<f32>> {
        match &mut self.acting {
            Acting::Single(a) if a.is_plain() => Some(a.inner.action(observation)),
            _ => None,
        }
    }

    /// [`Self::act_on_observation`] for `n` rows of observations at once (row-major), the mean
    /// action of each (off-policy evaluation queries a dataset's states in batches).
    pub fn act_on_observations(&self, rows: &[f32], n: usize) -> Option<Vec<f32>> {
        match &self.acting {
            Acting::Single(a) if a.is_plain() && n > 0 && rows.len().is_multiple_of(n) => {
                Some(a.inner.mean_actions(rows, n))
            }
            _ => None,
        }
    }

    /// log π(a|s) of the policy acting with `sample=1` (every action a sample of its
    /// tanh-Gaussian), for `n` rows of observations and actions (row-major): what weighted
    /// importance sampling weighs a dataset's actions by. None where the policy needs more than
    /// the observation (see [`Self::act_on_observation`]) or its actor has no density (BCQ).
    pub fn log_probs_on_observations(&self, rows: &[f32], actions: &[f32], n: usize) -> Option<Vec<f32>> {
        match &self.acting {
            Acting::Single(a)
                if a.is_plain()
                    && n > 0
                    && rows.len().is_multiple_of(n)
                    && actions.len() == n * self.header.action_dim =>
            {
                a.inner.log_probs(rows, actions, n)
            }
            _ => None,
        }
    }

    /// Whether [`Self::act_on_observation`] serves this policy (no acting wrapper, no pair).
    pub fn acts_on_observation_alone(&self) -> bool {
        matches!(&self.acting, Acting::Single(a) if a.is_plain())
    }

    /// The per-step probability of sampling instead of taking the mean (both of a pair).
    pub fn set_sample_probability(&mut self, p: f64) {
        match &mut self.acting {
            Acting::Single(a) => a.inner.sample_probability = p,
            Acting::Pair(pair, _) => {
                pair.first.inner.sample_probability = p;
                pair.second.inner.sample_probability = p;
            }
        }
    }

    /// Conditions a threshold-conditioned policy (one acting through a to-go or cost-limit
    /// wrapper: `cdt-mlp`, `bc-safe-conditioned`) on the episode cost limit `cost_limit`; an error for any other policy.
    pub fn condition_on(&mut self, cost_limit: f64) -> Result<()> {
        let conditioned = match &mut self.acting {
            Acting::Single(a) => a.condition_on(cost_limit),
            Acting::Pair(..) => false,
        };
        if !conditioned {
            return Err(Error::Invalid(format!(
                "a cost limit to condition on was given, but this {} policy is not threshold-conditioned (it has no cost-limit or to-go inputs); its cost limit is the one it was trained for",
                self.header.algo
            )));
        }
        crate::envs::wrappers::condition_on(&mut self.header.wrappers, cost_limit);
        Ok(())
    }

    /// Checks that `env` is one this policy was trained for. A policy trained without the root's
    /// x position also drives an env that includes it (NeoRL's layout): it skips those entries.
    pub fn check(&mut self, env: &dyn Env, dir: &Path) -> Result<()> {
        let recovery_dir = dir.join(checkpoint::RECOVERY);
        match &mut self.acting {
            Acting::Single(a) => check_network(&mut a.inner, &self.header, env, dir),
            Acting::Pair(pair, h) => {
                check_network(&mut pair.first.inner, &self.header, env, dir)?;
                check_network(&mut pair.second.inner, h, env, &recovery_dir)
            }
        }
    }
}

fn check_network(net: &mut Network, header: &PolicyHeader, env: &dyn Env, dir: &Path) -> Result<()> {
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    let xy = env.observation_space().segment("position.root_xy").map_or(0, |s| s.len);
    // The env's part of what the actor takes (the wrappers' inputs are the policy's own).
    let wanted = header.observation_dim.saturating_sub(crate::envs::wrappers::added_inputs(&header.wrappers));
    net.skip = if !header.options.include_x_position && xy > 0 && od == wanted + xy { xy } else { 0 };
    if (od - net.skip, ad) != (wanted, header.action_dim) {
        return Err(Error::Invalid(format!(
            "policy {} takes {wanted}-dim observations and gives {}-dim actions (env {}); `{}` has {od}/{ad}",
            dir.display(),
            header.action_dim,
            header.env,
            env.spec().id
        )));
    }
    Ok(())
}

impl Policy for CheckpointPolicy {
    fn reset(&mut self, seed: u64) {
        match &mut self.acting {
            Acting::Single(a) => a.reset(seed),
            Acting::Pair(p, _) => p.reset(seed),
        }
    }

    fn act(&mut self, env: &dyn Env, observation: &[f32]) -> Vec<f32> {
        match &mut self.acting {
            Acting::Single(a) => a.act(env, observation),
            Acting::Pair(p, _) => p.act(env, observation),
        }
    }

    /// The last action's density where the network acted on the plain env (a pair switches
    /// policies on the episode's cost, so its actions have no single density).
    fn last_log_prob(&self) -> Option<f64> {
        match &self.acting {
            Acting::Single(a) if a.is_plain() => a.inner.last_log_prob(),
            _ => None,
        }
    }
}

/// `checkpoint:PATH`, optionally followed by `?sample=P` and/or `?cost_limit=K` (joined by `&`:
/// `checkpoint:PATH?sample=0.2&cost_limit=40`) in a policy spec: a [`PolicySpec::Checkpoint`].
pub fn parse(spec: &str) -> Option<std::result::Result<PolicySpec, String>> {
    let rest = spec.strip_prefix("checkpoint:")?;
    let (path, query) = rest.rsplit_once('?').filter(|(_, q)| q.contains('=')).unwrap_or((rest, ""));
    let (mut sample_probability, mut cost_limit) = (0.0, None);
    for item in query.split('&').filter(|s| !s.is_empty()) {
        match item.split_once('=') {
            Some(("sample", p)) => match p.parse::<f64>() {
                Ok(p) if (0.0..=1.0).contains(&p) => sample_probability = p,
                _ => return Some(Err(format!("`{spec}`: sample={p} is not a probability in [0, 1]"))),
            },
            Some(("cost_limit", k)) => match k.parse::<f64>() {
                Ok(k) if k.is_finite() && k >= 0.0 => cost_limit = Some(k),
                _ => return Some(Err(format!("`{spec}`: cost_limit={k} is not an episode cost limit ≥ 0"))),
            },
            _ => {
                return Some(Err(format!(
                    "`{spec}`: unknown option `{item}`; a checkpoint takes `sample=P` and `cost_limit=K`"
                )));
            }
        }
    }
    Some(Ok(PolicySpec::Checkpoint { path: PathBuf::from(path), sample_probability, cost_limit }))
}
