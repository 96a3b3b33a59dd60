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
