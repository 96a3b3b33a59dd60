//! Learning algorithms, one file each. Online: SAC and SAC-Lagrangian (behaviour policies for
//! the dataset zoo). Offline RL: BC, TD3+BC, CQL, CPQL, IQL, AWR, BAIL, BCQ, BEAR. Offline safe RL: BC-Safe (in
//! `bc`), BCQ-Lag, BEAR-Lag, CPQ, COptiDICE, C-CRR, VOCE; serving every cost limit from one
//! run: CDT-MLP, BC-Safe conditioned, CAPS. Model-based: MOPO, MOReL and MOReL-Lag on
//! the learned dynamics ensemble of `dynamics`. `offline` holds what the offline ones share.

pub mod awr;
pub mod bail;
pub mod bc;
pub mod bc_safe_conditioned;
pub mod bcq;
pub mod bcq_lag;
pub mod bear;
pub mod bear_lag;
pub mod c_crr;
pub mod caps;
pub mod cdt_mlp;
pub mod coptidice;
pub mod cpq;
pub mod cpql;
pub mod cql;
pub mod dynamics;
pub mod iql;
pub mod mopo;
pub mod morel;
pub mod morel_lag;
pub mod offline;
pub mod replay;
pub mod sac;
pub mod td3_bc;
pub mod voce;

/// An algorithm's hyperparameters from a TOML file (unknown keys are rejected by each config's
/// `deny_unknown_fields`, values out of range by [`check_config`]), or its defaults without one.
pub fn read_config<T: for<'de> serde::Deserialize<'de> + serde::Serialize + Default>(
    path: Option<&std::path::Path>,
) -> crate::error::Result<T> {
    use crate::error::Error;
    match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })?;
            parse_config(&p.display().to_string(), &text)
        }
        None => Ok(T::default()),
    }
}

/// [`read_config`] from a config's text (`source` names it in errors).
pub fn parse_config<T: for<'de> serde::Deserialize<'de> + serde::Serialize>(
    source: &str,
    text: &str,
) -> crate::error::Result<T> {
    use crate::error::Error;
    let cfg: T = toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))?;
    check_config(&cfg).map_err(|m| Error::definition(source, m))?;
    Ok(cfg)
}

/// Checks every value of a config by what its field is, wherever it appears (nested configs
/// too), so each algorithm's knobs are held to one rule per kind: sizes and counts ≥ 1, network
/// widths in 1..=65536, the policy's learning rate > 0 and the others ≥ 0, discounts and
/// Polyak rates in (0, 1], probabilities and quantiles in [0, 1], gradient clips > 0, and every
/// number finite. Returns the first offence, naming the field and its range.
pub fn check_config<T: serde::Serialize>(cfg: &T) -> std::result::Result<(), String> {
    let value = toml::Value::try_from(cfg).map_err(|e| format!("cannot inspect the config: {e}"))?;
    check_value("", &value)
}

/// Counts and sizes that must be at least 1.
const AT_LEAST_ONE: &[&str] = &[
    "batch_size",
    "buffer_size",
    "num_q",
    "num_envs",
    "row_blocks",
    "sample_action_num",
    "select_candidates",
    "mmd_samples",
    "cql_n_actions",
    "n_step",
    "m_steps",
    "policy_freq",
    "eval_every",
    "eval_episodes",
    "initial_states",
    "envelope_batch_size",
    "envelope_updates",
    "validate_every",
    "patience",
    "critic_updates",
    "actor_updates",
    "ensemble_size",
    "elites",
    "max_updates",
    "max_holdout",
    "rollout_length",
    "rollout_batch_size",
    "rollout_every",
    "retain_rollouts",
    "threshold_samples",
];
/// Learning rates of the policy being trained; every other learning rate may be 0, holding its
/// network or multiplier fixed (e.g. a critic taken over from a checkpoint, kept as it is).
const POLICY_LR: &[&str] = &["lr", "actor_lr"];
const UNIT_OPEN_LOW: &[&str] = &["gamma", "cost_gamma", "tau", "keep_fraction"];
const UNIT_CLOSED: &[&str] =
    &["peng_lambda", "ood_quantile", "td_lambda", "holdout_fraction", "real_ratio", "halt_quantile"];
const POSITIVE: &[&str] = &["max_grad_norm", "actor_max_grad_norm"];

fn check_value(key: &str, v: &toml::Value) -> std::result::Result<(), String> {
    use toml::Value;
    let field = key.rsplit('.').next().unwrap_or(key);
    let path = |k: &str| if key.is_empty() { k.to_string() } else { format!("{key}.{k}") };
    let number = match v {
        Value::Table(t) => return t.iter().try_for_each(|(k, v)| check_value(&path(k), v)),
        Value::Array(items) if field.ends_with("hidden") => {
            if items.is_empty() {
                return Err(format!("`{key}` is empty: expected at least one layer width"));
            }
            for w in items {
                if !w.as_integer().is_some_and(|w| (1..=65536).contains(&w)) {
                    return Err(format!("`{key}` has width {w}: expected widths in 1..=65536"));
                }
            }
            return Ok(());
        }
        Value::Array(items) => {
            return items.iter().enumerate().try_for_each(|(i, x)| check_value(&format!("{key}[{i}]"), x));
        }
        Value::Integer(i) => *i as f64,
        Value::Float(f) => *f,
        _ => return Ok(()),
    };
    let bad = |range: &str| Err(format!("`{key}` = {number}: expected {range}"));
    if !number.is_finite() {
        return bad("a finite number");
    }
    if AT_LEAST_ONE.contains(&field) && number < 1.0 {
        return bad("at least 1");
    }
    if POLICY_LR.contains(&field) && number <= 0.0 {
        return bad("a learning rate > 0");
    }
    if field.ends_with("_lr") && number < 0.0 {
        return bad("a learning rate ≥ 0");
    }
    if UNIT_OPEN_LOW.contains(&field) && !(number > 0.0 && number <= 1.0) {
        return bad("a number in (0, 1]");
    }
    if UNIT_CLOSED.contains(&field) && !(0.0..=1.0).contains(&number) {
        return bad("a number in [0, 1]");
    }
    if field == "expectile" && !(number > 0.0 && number < 1.0) {
        return bad("an expectile in (0, 1)");
    }
    if POSITIVE.contains(&field) && number <= 0.0 {
        return bad("a gradient-norm clip > 0");
    }
    Ok(())
}

/// Adam for a handful of host-side scalars (SAC's temperature), so they need no tensors.
#[derive(Clone, Debug)]
pub struct ScalarAdam {
    pub lr: f64,
    m: f64,
    v: f64,
    t: i32,
}

impl ScalarAdam {
    pub fn new(lr: f64) -> Self {
        Self { lr, m: 0.0, v: 0.0, t: 0 }
    }

    /// One descent step on `x` with gradient `g`.
    pub fn step(&mut self, x: &mut f64, g: f64) {
        let (b1, b2, eps) = (0.9, 0.999, 1e-8);
        self.t += 1;
        self.m = b1 * self.m + (1.0 - b1) * g;
        self.v = b2 * self.v + (1.0 - b2) * g * g;
        let mh = self.m / (1.0 - b1.powi(self.t));
        let vh = self.v / (1.0 - b2.powi(self.t));
        *x -= self.lr * mh / (vh.sqrt() + eps);
    }
}
