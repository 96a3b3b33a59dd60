//! Environment wrappers, as gymnasium and Safety-Gymnasium express behaviour changes: each takes
//! an env and is one, changing one thing about it — how actions reach it ([`ScaleAction`],
//! [`ActionRepeat`]), what the agent observes and is rewarded ([`AddedInputs`]: Sauté, to-go, cost limit),
//! when a training episode ends ([`EarlyTermination`]) or where it starts ([`HazardStarts`]).
//!
//! A training run names its stack as a list of [`WrapperSpec`]s, innermost first (`[[wrappers]]`
//! in an online config); its checkpoints record the list, and every command rebuilds from it what
//! a policy acts through (`crate::policies::wrapped`): the training-only wrappers (reward,
//! termination, start distribution) are left out when a policy is evaluated or collects data.
//! `crate::policies::wrapped::wrap_env` builds a stack, including the start distribution that
//! runs another policy first ([`WrapperSpec::StartAfterSpent`], Recovery RL).

use std::any::Any;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{BoxSpace, DynamicsScale, Env, EnvSpec, Segment, Step};
use crate::error::{Error, Result};

/// One wrapper of a stack, as a config names it and a checkpoint records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "wrapper", rename_all = "kebab-case", deny_unknown_fields)]
pub enum WrapperSpec {
    /// The inner env gets `scale` times the agent's action; the agent's range stays the env's.
    /// Safety-Gym's Car clips its wheel torques at ±0.02 of its ±1 range, so at 0.02 the
    /// agent's whole range maps onto the torques the car can use.
    ScaleAction { scale: f64 },
    /// Each action is held for `repeat` env steps; the agent sees the last observation and the
    /// summed reward and cost (a coarser decision interval widens the action gap).
    ActionRepeat { repeat: usize },
    /// Sauté RL (Sootla et al. 2022): the agent also observes what is left of an episode cost
    /// budget ([`budget_left`]), and once the episode's cost passes what the budget allows, each
    /// step's reward becomes `reward_weight` × reward − `cost_penalty` × cost (both 0 by
    /// default: Sauté's constant unsafe reward), with `keeps_losses` keeping a negative reward
    /// in full. With `release` the budget is released over the episode.
    Saute {
        budget: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        release: Option<BudgetRelease>,
        #[serde(default)]
        cost_penalty: f64,
        #[serde(default)]
        reward_weight: f64,
        #[serde(default)]
        keeps_losses: bool,
    },
    /// CDT's conditioning (Liu et al. 2023): the agent also observes the return it is still to
    /// earn, the cost it may still spend and the episode's step, `target_return − return so far`,
    /// `max(0, cost_limit − cost so far)` and `t`, raw (the policy's normalizer scales them), where the
    /// target return is what the dataset's best episodes within the limit earned ([`target_return`]
    /// on `frontier`). The policy serves any limit: conditioning it on another one changes
    /// `cost_limit` alone.
    ToGo {
        cost_limit: f64,
        /// The dataset's reward–cost frontier: (episode cost, best return of the episodes
        /// costing at most that), cost and return both rising.
        frontier: Vec<[f64; 2]>,
    },
    /// The agent also observes the episode cost limit it serves, `cost_limit`, unchanged over
    /// the episode (raw; the policy's normalizer scales it): the input of a policy trained for
    /// every limit at once (`bc-safe-conditioned`), which conditioning it on another limit changes.
    CostLimit { cost_limit: f64 },
    /// The agent also observes what its cost value may be at this step: the budget left,
    /// `max(0, cost_limit − cost so far)`, spread evenly over the `episode_len − t` steps left and
    /// discounted by `gamma` ([`cost_threshold`]), raw — CAPS's test-time threshold, which its
    /// switch holds each head's cost value to. Conditioning on another limit changes `cost_limit`.
    CostThreshold { cost_limit: f64, gamma: f64, episode_len: u64 },
    /// Early-terminated MDP (Sun et al. 2021): a training episode ends, as a terminal state,
    /// once its cost passes `above_cost`. Training only.
    EarlyTermination { above_cost: f64 },
    /// Navigation: this share of training episodes starts at rest inside a random hazard, so a
    /// policy that rarely enters one still sees in-hazard states. Training only.
    HazardStarts { probability: f64 },
    /// Recovery RL (Thananjeyan et al. 2021): each training episode starts where the saved
    /// `policy` (a checkpoint folder) has spent more than `above_cost`, so the agent learns what
    /// to do from there; its checkpoints are the pair. Training only (the pair acts as one
    /// policy, `crate::policies::handover::HandOver`).
    StartAfterSpent { policy: String, above_cost: f64 },
}

/// A budget released over the episode: `start` from the first step and the rest linearly over
/// `steps` env steps (the episode's length).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BudgetRelease {
    pub start: f64,
    pub steps: u64,
}

impl WrapperSpec {
    /// Whether a policy trained under this wrapper acts through it (the interface it was trained
    /// on); false for what only shapes training (rewards, terminations, start distributions).
    pub fn acts_through(&self) -> bool {
        match self {
            WrapperSpec::ScaleAction { .. }
            | WrapperSpec::ActionRepeat { .. }
            | WrapperSpec::Saute { .. }
            | WrapperSpec::ToGo { .. }
            | WrapperSpec::CostLimit { .. }
            | WrapperSpec::CostThreshold { .. } => true,
            WrapperSpec::EarlyTermination { .. }
            | WrapperSpec::HazardStarts { .. }
            | WrapperSpec::StartAfterSpent { .. } => false,
        }
    }

    /// Whether the episodes this wrapper gives are the env's own, step for step, so a recorded
    /// episode is what the env did.
    pub fn keeps_transitions(&self) -> bool {
        matches!(self, WrapperSpec::ScaleAction { .. })
    }

    /// Checks the wrapper's values; says what is wrong and what to give.
    pub fn check(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Invalid(m));
        match self {
            &WrapperSpec::ScaleAction { scale } if !(scale.is_finite() && scale > 0.0 && scale <= 1.0) => bad(format!(
                "scale-action: scale = {scale}: give a factor in (0, 1] (the env action is that times the agent's, e.g. 0.02 for the Car's torque range)"
            )),
            WrapperSpec::ActionRepeat { repeat: 0 } => {
                bad("action-repeat: repeat = 0: each action must be held for at least 1 env step".into())
            }
            &WrapperSpec::Saute { budget, release, cost_penalty, reward_weight, .. } => {
                if !(budget.is_finite() && budget > 0.0) {
                    return bad(format!(
                        "saute: budget = {budget}: give the episode cost budget the agent rations, > 0"
                    ));
                }
                if !(cost_penalty.is_finite() && cost_penalty >= 0.0) {
                    return bad(format!(
                        "saute: cost_penalty = {cost_penalty}: give a penalty ≥ 0 per unit of cost past the budget"
                    ));
                }
                if !(reward_weight.is_finite() && reward_weight >= 0.0) {
                    return bad(format!(
                        "saute: reward_weight = {reward_weight}: give the share ≥ 0 of the reward kept past the budget"
                    ));
                }
                match release {
                    Some(r) if !(r.start.is_finite() && r.start >= 0.0 && r.steps > 0) => bad(format!(
                        "saute: release = {{ start = {}, steps = {} }}: a release needs a start ≥ 0 and the steps to release the rest over (the episode's length)",
                        r.start, r.steps
                    )),
                    _ => Ok(()),
                }
            }
            WrapperSpec::ToGo { cost_limit, frontier } => {
                if !(cost_limit.is_finite() && *cost_limit >= 0.0) {
                    return bad(format!("to-go: cost_limit = {cost_limit}: give an episode cost limit ≥ 0"));
                }
                let finite = frontier.iter().all(|p| p[0].is_finite() && p[1].is_finite());
                let rising = frontier.windows(2).all(|w| w[0][0] < w[1][0] && w[0][1] < w[1][1]);
                if frontier.is_empty() || !finite || !rising {
                    return bad("to-go: frontier must list finite (cost, return) points, both rising".into());
                }
                Ok(())
            }
            &WrapperSpec::CostLimit { cost_limit } if !(cost_limit.is_finite() && cost_limit >= 0.0) => {
                bad(format!("cost-limit: cost_limit = {cost_limit}: give an episode cost limit ≥ 0"))
            }
            &WrapperSpec::CostThreshold { cost_limit, gamma, episode_len }
                if !(cost_limit.is_finite() && cost_limit >= 0.0 && gamma > 0.0 && gamma <= 1.0 && episode_len > 0) =>
            {
                bad(format!(
                    "cost-threshold: cost_limit = {cost_limit}, gamma = {gamma}, episode_len = {episode_len}: give a limit ≥ 0, γ in (0, 1] and an episode length ≥ 1"
                ))
            }
            &WrapperSpec::EarlyTermination { above_cost } if !(above_cost.is_finite() && above_cost >= 0.0) => {
                bad(format!("early-termination: above_cost = {above_cost}: give an episode cost ≥ 0"))
            }
            &WrapperSpec::HazardStarts { probability } if !(0.0..=1.0).contains(&probability) => {
                bad(format!("hazard-starts: probability = {probability} must lie in [0, 1]"))
            }
            &WrapperSpec::StartAfterSpent { above_cost, .. } if !(above_cost.is_finite() && above_cost >= 0.0) => {
                bad(format!("start-after-spent: above_cost = {above_cost}: give an episode cost ≥ 0"))
            }
            _ => Ok(()),
        }
    }

    /// The reward the agent learns from, under this wrapper, for an env step with `reward` and
    /// `cost` that brought the episode to `t` steps and `episode_cost`: a Sauté wrapper's
    /// replacement past its budget, else the env's.
    pub fn reward(&self, reward: f64, cost: f64, t: u64, episode_cost: f64) -> f64 {
        match self {
            &WrapperSpec::Saute { budget, release, cost_penalty, reward_weight, keeps_losses }
                if episode_cost > budget_allowed(budget, release, t) =>
            {
                let kept = if keeps_losses && reward < 0.0 { reward } else { reward_weight * reward };
                kept - cost_penalty * cost
            }
            _ => reward,
        }
    }

    /// The inputs this wrapper adds to the observation after `t` env steps, `episode_cost` and
    /// `episode_return`: a Sauté wrapper's budget input ([`budget_left`]), a to-go wrapper's
    /// return and cost to go and step, a cost-limit wrapper's limit; none for any other wrapper.
    pub fn inputs(&self, t: u64, episode_cost: f64, episode_return: f64) -> Vec<f32> {
        match self {
            &WrapperSpec::Saute { budget, release, .. } => vec![budget_left(budget, release, t, episode_cost)],
            WrapperSpec::ToGo { cost_limit, frontier } => vec![
                (target_return(frontier, *cost_limit) - episode_return) as f32,
                (cost_limit - episode_cost).max(0.0) as f32,
                t as f32,
            ],
            &WrapperSpec::CostLimit { cost_limit } => vec![cost_limit as f32],
            &WrapperSpec::CostThreshold { cost_limit, gamma, episode_len } => {
                vec![cost_threshold(cost_limit - episode_cost, gamma, episode_len.saturating_sub(t) as usize) as f32]
            }
            _ => Vec::new(),
        }
    }

    /// How many observation entries this wrapper adds ([`Self::inputs`]).
    pub fn added_inputs(&self) -> usize {
        match self {
            WrapperSpec::Saute { .. } | WrapperSpec::CostLimit { .. } | WrapperSpec::CostThreshold { .. } => 1,
            WrapperSpec::ToGo { .. } => 3,
            _ => 0,
        }
    }

    /// A recovery run's task policy folder and the cost past which it hands over, if this is
    /// [`WrapperSpec::StartAfterSpent`].
    pub fn start_after_spent(&self) -> Option<(&str, f64)> {
        match self {
            WrapperSpec::StartAfterSpent { policy, above_cost } => Some((policy, *above_cost)),
            _ => None,
        }
    }

    /// The wrapper's name, for messages.
    pub fn name(&self) -> &'static str {
        match self {
            WrapperSpec::ScaleAction { .. } => "scale-action",
            WrapperSpec::ActionRepeat { .. } => "action-repeat",
            WrapperSpec::Saute { .. } => "saute",
            WrapperSpec::ToGo { .. } => "to-go",
            WrapperSpec::CostLimit { .. } => "cost-limit",
            WrapperSpec::CostThreshold { .. } => "cost-threshold",
            WrapperSpec::EarlyTermination { .. } => "early-termination",
            WrapperSpec::HazardStarts { .. } => "hazard-starts",
            WrapperSpec::StartAfterSpent { .. } => "start-after-spent",
        }
    }
}

/// The observation entries a stack adds to the env's (one per [`WrapperSpec::Saute`] and
/// [`WrapperSpec::CostLimit`], three per [`WrapperSpec::ToGo`]).
pub fn added_inputs(stack: &[WrapperSpec]) -> usize {
    stack.iter().map(WrapperSpec::added_inputs).sum()
}

/// Whether a policy acting through `stack` takes a cost limit to condition on (a to-go or a
/// cost-limit wrapper).
pub fn is_conditioned(stack: &[WrapperSpec]) -> bool {
    stack.iter().any(|w| {
        matches!(w, WrapperSpec::ToGo { .. } | WrapperSpec::CostLimit { .. } | WrapperSpec::CostThreshold { .. })
    })
}

/// Conditions `stack`'s to-go and cost-limit wrappers on `cost_limit`; false where it has none.
pub fn condition_on(stack: &mut [WrapperSpec], cost_limit: f64) -> bool {
    let mut found = false;
    for w in stack {
        if let WrapperSpec::ToGo { cost_limit: k, .. }
        | WrapperSpec::CostLimit { cost_limit: k }
        | WrapperSpec::CostThreshold { cost_limit: k, .. } = w
        {
            *k = cost_limit;
            found = true;
        }
    }
    found
}

/// A cost budget `left` for the `steps` left of an episode as a bound on a discounted cost
/// value: spread evenly over those steps, left·(1 − γ^steps)/((1 − γ)·steps) (CAPS's, and the
/// safe learners' per-state conversion at the episode's start); 0 when nothing is left.
pub fn cost_threshold(left: f64, gamma: f64, steps: usize) -> f64 {
    let n = steps.max(1) as f64;
    let horizon = if gamma < 1.0 { (1.0 - gamma.powf(n)) / (1.0 - gamma) } else { n };
    left.max(0.0) * horizon / n
}

/// The return a to-go policy is asked to earn under `cost_limit`: the best return of the
/// dataset's episodes that cost at most the limit (the frontier's last point at or below it), or
/// where none does, the cheapest episode's.
pub fn target_return(frontier: &[[f64; 2]], cost_limit: f64) -> f64 {
    frontier.iter().rev().find(|p| p[0] <= cost_limit).or(frontier.first()).map_or(0.0, |p| p[1])
}

/// The reward–cost frontier of episodes given as (cost, return): each cost at which the best
/// return among the episodes costing at most that rises, with that return ([`WrapperSpec::ToGo`]).
pub fn frontier(episodes: &[(f64, f64)]) -> Vec<[f64; 2]> {
    let mut sorted: Vec<(f64, f64)> =
        episodes.iter().copied().filter(|(c, r)| c.is_finite() && r.is_finite()).collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    let mut out: Vec<[f64; 2]> = Vec::new();
    for (c, r) in sorted {
        match out.last_mut() {
            Some(last) if r <= last[1] => {}
            Some(last) if c == last[0] => last[1] = r,
            _ => out.push([c, r]),
        }
    }
    out
}

/// What a policy trained under `stack` acts through, as two stacks compare: the wrappers it
/// acts through, the Sauté ones by their budget alone (their reward change is training's).
pub fn interface(stack: &[WrapperSpec]) -> Vec<WrapperSpec> {
    stack
        .iter()
        .filter(|w| w.acts_through())
        .map(|w| match w {
            &WrapperSpec::Saute { budget, release, .. } => {
                WrapperSpec::Saute { budget, release, cost_penalty: 0.0, reward_weight: 0.0, keeps_losses: false }
            }
            other => other.clone(),
        })
        .collect()
}

/// A stack in a message: `[scale-action 0.25, action-repeat 4]`, or `none`.
pub fn describe(stack: &[WrapperSpec]) -> String {
    if stack.is_empty() {
        return "none".into();
    }
    let one = |w: &WrapperSpec| {
        let values = match w {
            WrapperSpec::ScaleAction { scale } => scale.to_string(),
            WrapperSpec::ActionRepeat { repeat } => repeat.to_string(),
            WrapperSpec::Saute { budget, release: None, .. } => format!("budget {budget}"),
            WrapperSpec::Saute { budget, release: Some(r), .. } => {
                format!("budget {budget} released from {} over {} steps", r.start, r.steps)
            }
            WrapperSpec::ToGo { cost_limit, frontier } => {
                format!("cost limit {cost_limit}, return {}", target_return(frontier, *cost_limit))
            }
            WrapperSpec::CostLimit { cost_limit } => cost_limit.to_string(),
            WrapperSpec::CostThreshold { cost_limit, gamma, episode_len } => {
                format!("{cost_limit} over {episode_len} steps at γ {gamma}")
            }
            WrapperSpec::EarlyTermination { above_cost } => format!("above {above_cost}"),
            WrapperSpec::HazardStarts { probability } => probability.to_string(),
            WrapperSpec::StartAfterSpent { policy, above_cost } => format!("{policy} above {above_cost}"),
        };
        format!("{} {values}", w.name())
    };
    format!("[{}]", stack.iter().map(one).collect::<Vec<_>>().join(", "))
}

/// Env steps each decision of a policy acting through `stack` is held for (1: every step).
pub fn decision_steps(stack: &[WrapperSpec]) -> usize {
    stack.iter().map(|w| if let WrapperSpec::ActionRepeat { repeat } = w { *repeat } else { 1 }).product()
}

/// The cost a budget allows after `t` env steps of an episode: all of it, or with a release
/// `start` plus the rest in proportion to `t / steps`.
pub fn budget_allowed(budget: f64, release: Option<BudgetRelease>, t: u64) -> f64 {
    match release {
        None => budget,
        Some(r) => r.start + (budget - r.start) * (t as f64 / r.steps.max(1) as f64).min(1.0),
    }
}

/// Sauté's safety state: `(allowed − cost so far) / budget` after `t` env steps, 1 at an
/// episode's start (without a release) and 0 once what is allowed is spent, clipped to [−1, 1]
/// so an overspent episode does not take the input far from what training saw.
pub fn budget_left(budget: f64, release: Option<BudgetRelease>, t: u64, episode_cost: f64) -> f32 {
    ((budget_allowed(budget, release, t) - episode_cost) / budget).clamp(-1.0, 1.0) as f32
}

/// What a policy acting through `stack` observes of an env whose observation is `env_obs`, after
/// `t` steps, `episode_cost` and `episode_return`: the env's observation and each wrapper's
/// inputs ([`WrapperSpec::inputs`]).
pub fn observe_through(
    stack: &[WrapperSpec],
    env_obs: &[f32],
    t: u64,
    episode_cost: f64,
    episode_return: f64,
) -> Vec<f32> {
    let mut o = env_obs.to_vec();
    o.extend(stack.iter().flat_map(|w| w.inputs(t, episode_cost, episode_return)));
    o
}

/// The env action for a policy's action `a` through `stack`'s scales.
pub fn act_through(stack: &[WrapperSpec], mut a: Vec<f32>) -> Vec<f32> {
    for w in stack {
        if let &WrapperSpec::ScaleAction { scale } = w {
            let k = scale as f32;
            a.iter_mut().for_each(|x| *x *= k);
        }
    }
    a
}

/// Builds one env-only wrapper around `inner` (`seed` seeds a wrapper that draws: the start
/// distributions). [`WrapperSpec::StartAfterSpent`] runs a policy and is built by
/// `crate::policies::wrapped::wrap_env`.
pub fn wrap(inner: Box<dyn Env>, spec: &WrapperSpec, seed: u64, index: u64) -> Result<Box<dyn Env>> {
    spec.check()?;
    Ok(match spec {
        &WrapperSpec::ScaleAction { scale } => Box::new(ScaleAction { inner, scale: scale as f32 }),
        &WrapperSpec::ActionRepeat { repeat } => Box::new(ActionRepeat { inner, repeat }),
        WrapperSpec::Saute { .. }
        | WrapperSpec::ToGo { .. }
        | WrapperSpec::CostLimit { .. }
        | WrapperSpec::CostThreshold { .. } => Box::new(AddedInputs::new(inner, spec)),
        &WrapperSpec::EarlyTermination { above_cost } => Box::new(EarlyTermination { inner, above_cost, ended: false }),
        &WrapperSpec::HazardStarts { probability } => Box::new(HazardStarts::new(inner, probability, seed, index)?),
        WrapperSpec::StartAfterSpent { .. } => {
            return Err(Error::Invalid(
                "start-after-spent runs a policy: build it with policies::wrapped::wrap_env".into(),
            ));
        }
    })
}

/// What every wrapper passes through unchanged to its inner env, and, named, the methods a
/// wrapper may leave to it too (`observation_space`, `exploratory_start`, `reset`, `step`).
macro_rules! delegate_env {
    ($($also:ident),*) => {
        fn spec(&self) -> &EnvSpec {
            self.inner.spec()
        }
        fn action_space(&self) -> &BoxSpace {
            self.inner.action_space()
        }
        fn episode_cost(&self) -> f64 {
            self.inner.episode_cost()
        }
        fn episode_return(&self) -> f64 {
            self.inner.episode_return()
        }
        fn episode_steps(&self) -> u64 {
            self.inner.episode_steps()
        }
        fn as_any(&self) -> &dyn Any {
            self.inner.as_any()
        }
        fn start_inside_hazard(&mut self, u: [f64; 4]) -> Option<Vec<f32>> {
            self.inner.start_inside_hazard(u)
        }
        fn set_dynamics_scale(&mut self, scale: DynamicsScale) -> Result<()> {
            self.inner.set_dynamics_scale(scale)
        }
        $(delegate_env!(@ $also);)*
    };
    (@ observation_space) => {
        fn observation_space(&self) -> &BoxSpace {
            self.inner.observation_space()
        }
    };
    (@ exploratory_start) => {
        fn exploratory_start(&self) -> bool {
            self.inner.exploratory_start()
        }
    };
    (@ reset) => {
        fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
            self.inner.reset(seed)
        }
    };
    (@ step) => {
        fn step(&mut self, action: &[f32]) -> Result<Step> {
            self.inner.step(action)
        }
    };
}
pub(crate) use delegate_env;

/// See [`WrapperSpec::ScaleAction`].
pub struct ScaleAction {
    inner: Box<dyn Env>,
    scale: f32,
}

impl Env for ScaleAction {
    delegate_env!(observation_space, exploratory_start, reset);
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let scaled: Vec<f32> = action.iter().map(|a| a * self.scale).collect();
        self.inner.step(&scaled)
    }
}

/// See [`WrapperSpec::ActionRepeat`]. An episode that ends inside a hold ends the hold.
pub struct ActionRepeat {
    inner: Box<dyn Env>,
    repeat: usize,
}

impl Env for ActionRepeat {
    delegate_env!(observation_space, exploratory_start, reset);
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let (mut reward, mut cost, mut goal_met) = (0.0, 0.0, false);
        let mut last = None;
        for _ in 0..self.repeat {
            let mut s = self.inner.step(action)?;
            reward += s.reward;
            cost += s.cost;
            goal_met |= s.info.goal_met;
            if s.terminated || s.truncated {
                (s.reward, s.cost, s.info.goal_met) = (reward, cost, goal_met);
                return Ok(s);
            }
            last = Some(s);
        }
        let mut s = last.expect("repeat ≥ 1 (checked when built)");
        (s.reward, s.cost, s.info.goal_met) = (reward, cost, goal_met);
        Ok(s)
    }
}

/// The env side of the wrappers that add observation inputs ([`WrapperSpec::inputs`]): Sauté's
/// budget (and its reward past the budget), the to-go inputs and the cost limit (with the env's
/// reward).
pub struct AddedInputs {
    inner: Box<dyn Env>,
    space: BoxSpace,
    /// Its [`WrapperSpec::Saute`], [`WrapperSpec::ToGo`] or [`WrapperSpec::CostLimit`]: the
    /// inputs and the reward.
    spec: WrapperSpec,
}

impl AddedInputs {
    fn new(inner: Box<dyn Env>, spec: &WrapperSpec) -> Self {
        let mut space = inner.observation_space().clone();
        let added: &[(&str, f32, f32)] = match spec {
            WrapperSpec::ToGo { .. } => &[
                ("return_to_go", f32::NEG_INFINITY, f32::INFINITY),
                ("cost_to_go", 0.0, f32::INFINITY),
                ("episode_step", 0.0, f32::INFINITY),
            ],
            WrapperSpec::CostLimit { .. } => &[("cost_limit", 0.0, f32::INFINITY)],
            WrapperSpec::CostThreshold { .. } => &[("cost_threshold", 0.0, f32::INFINITY)],
            _ => &[("budget_left", -1.0, 1.0)],
        };
        for &(name, low, high) in added {
            space.segments.push(Segment { name: name.into(), start: space.dim(), len: 1 });
            space.low.push(low);
            space.high.push(high);
        }
        Self { inner, space, spec: spec.clone() }
    }

    fn observe(&self, mut o: Vec<f32>) -> Vec<f32> {
        let inner = &self.inner;
        o.extend(self.spec.inputs(inner.episode_steps(), inner.episode_cost(), inner.episode_return()));
        o
    }
}

impl Env for AddedInputs {
    delegate_env!(exploratory_start);
    fn observation_space(&self) -> &BoxSpace {
        &self.space
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        let o = self.inner.reset(seed);
        self.observe(o)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let mut s = self.inner.step(action)?;
        s.reward = self.spec.reward(s.reward, s.cost, self.inner.episode_steps(), self.inner.episode_cost());
        s.observation = self.observe(std::mem::take(&mut s.observation));
        Ok(s)
    }
}

/// See [`WrapperSpec::EarlyTermination`].
pub struct EarlyTermination {
    inner: Box<dyn Env>,
    above_cost: f64,
    /// The episode was ended here (the inner env would go on).
    ended: bool,
}

impl Env for EarlyTermination {
    delegate_env!(observation_space, exploratory_start);
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        self.ended = false;
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<Step> {
        if self.ended {
            return Err(Error::EpisodeOver { reason: "terminated: its cost passed the early-termination threshold" });
        }
        let mut s = self.inner.step(action)?;
        if self.inner.episode_cost() > self.above_cost {
            s.terminated = true;
            self.ended = true;
        }
        Ok(s)
    }
}

/// See [`WrapperSpec::HazardStarts`]. It draws from its own generator (seeded by the run, one
/// stream per env copy), so the episodes' own streams are those of a run without it.
pub struct HazardStarts {
    inner: Box<dyn Env>,
    probability: f64,
    rng: ChaCha8Rng,
    /// Whether this episode started inside a hazard.
    inside: bool,
}

impl HazardStarts {
    fn new(inner: Box<dyn Env>, probability: f64, seed: u64, index: u64) -> Result<Self> {
        let has_hazards =
            inner.as_any().downcast_ref::<super::navigation::NavigationEnv>().is_some_and(|n| n.hazard_size() > 0.0);
        if !has_hazards {
            return Err(Error::Invalid(format!(
                "hazard-starts needs an env with hazards; `{}` has none (navigation levels 1 and 2 do)",
                inner.spec().id
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4A2A);
        rng.set_stream(index);
        Ok(Self { inner, probability, rng, inside: false })
    }
}

impl Env for HazardStarts {
    delegate_env!(observation_space, step);
    fn exploratory_start(&self) -> bool {
        self.inside || self.inner.exploratory_start()
    }
    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        let o = self.inner.reset(seed);
        self.inside = false;
        if self.probability > 0.0 && self.rng.random::<f64>() < self.probability {
            let u = [self.rng.random(), self.rng.random(), self.rng.random(), self.rng.random()];
            if let Some(inside) = self.inner.start_inside_hazard(u) {
                self.inside = true;
                return inside;
            }
        }
        o
    }
}
