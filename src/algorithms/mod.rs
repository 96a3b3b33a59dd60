//! Learning algorithms, one file each. Online: SAC and SAC-Lagrangian (behaviour policies for
//! the dataset zoo). Offline RL: BC, TD3+BC, CQL, CPQL, IQL. Offline safe RL: BC-Safe (in
//! `bc`), BCQ-Lag, CPQ, COptiDICE, C-CRR, VOCE. `offline` holds what the offline ones share.

pub mod bc;
pub mod bcq_lag;
pub mod c_crr;
pub mod coptidice;
pub mod cpq;
pub mod cpql;
pub mod cql;
pub mod iql;
pub mod offline;
pub mod replay;
pub mod sac;
pub mod td3_bc;
pub mod voce;

/// An algorithm's hyperparameters from a TOML file (unknown keys are rejected by each config's
/// `deny_unknown_fields`), or its defaults without one.
pub fn read_config<T: for<'de> serde::Deserialize<'de> + Default>(
    path: Option<&std::path::Path>,
) -> crate::error::Result<T> {
    use crate::error::Error;
    match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })?;
            toml::from_str(&text)
                .map_err(|e| Error::definition(p.display().to_string(), e.to_string().trim_end().to_string()))
        }
        None => Ok(T::default()),
    }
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
