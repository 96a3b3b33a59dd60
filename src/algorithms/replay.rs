//! A ring replay buffer of transitions, sampled uniformly from a seeded generator.

use rand::Rng;

pub struct Replay {
    pub obs_dim: usize,
    pub act_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    cost: Vec<f32>,
    /// 1 where the transition ended the episode inside the MDP (not at a time limit).
    terminal: Vec<f32>,
}

/// A sampled batch, row-major.
pub struct Batch {
    pub n: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub cost: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminal: Vec<f32>,
}

impl Replay {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        let c = capacity.max(1);
        Self {
            obs_dim,
            act_dim,
            capacity: c,
            len: 0,
            next: 0,
            obs: vec![0.0; c * obs_dim],
            next_obs: vec![0.0; c * obs_dim],
            act: vec![0.0; c * act_dim],
            rew: vec![0.0; c],
            cost: vec![0.0; c],
            terminal: vec![0.0; c],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    #[allow(clippy::too_many_arguments)]
    pub fn push(&mut self, obs: &[f32], act: &[f32], rew: f32, cost: f32, next_obs: &[f32], terminal: bool) {
        let (i, od, ad) = (self.next, self.obs_dim, self.act_dim);
        self.obs[i * od..(i + 1) * od].copy_from_slice(obs);
        self.next_obs[i * od..(i + 1) * od].copy_from_slice(next_obs);
        self.act[i * ad..(i + 1) * ad].copy_from_slice(act);
        self.rew[i] = rew;
        self.cost[i] = cost;
        self.terminal[i] = terminal as u8 as f32;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    pub fn sample(&self, rng: &mut impl Rng, n: usize) -> Batch {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut b = Batch {
            n,
            obs: Vec::with_capacity(n * od),
            act: Vec::with_capacity(n * ad),
            rew: Vec::with_capacity(n),
            cost: Vec::with_capacity(n),
            next_obs: Vec::with_capacity(n * od),
            terminal: Vec::with_capacity(n),
        };
        for _ in 0..n {
            let i = rng.random_range(0..self.len.max(1));
            b.obs.extend_from_slice(&self.obs[i * od..(i + 1) * od]);
            b.next_obs.extend_from_slice(&self.next_obs[i * od..(i + 1) * od]);
            b.act.extend_from_slice(&self.act[i * ad..(i + 1) * ad]);
            b.rew.push(self.rew[i]);
            b.cost.push(self.cost[i]);
            b.terminal.push(self.terminal[i]);
        }
        b
    }
}
