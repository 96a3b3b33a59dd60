//! `offsafe._offsafe`: the Rust library's environments, datasets, checkpoint policies and
//! evaluation summary as Python objects. The Python package (`python/offsafe/`) builds the
//! gymnasium and Safety-Gymnasium interfaces on these; nothing here computes anything the Rust
//! library does not.

use std::path::PathBuf;
use std::sync::Mutex;

use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

use offsafe::datasets::{Split, reader};
use offsafe::envs::locomotion::EnvOptions;
use offsafe::envs::{Env as RustEnv, Step, registry};
use offsafe::policies::checkpoint::CheckpointPolicy as RustCheckpoint;

/// offsafe's errors as Python exceptions: file errors as OSError, everything else (bad ids,
/// actions, files, definitions) as ValueError, each with the library's message.
fn py_err(e: offsafe::Error) -> PyErr {
    match e {
        offsafe::Error::Io { .. } | offsafe::Error::Write { .. } => PyOSError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic inside a step poisons the lock; the state is still what the env last wrote.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn make_env(id: &str, include_x_position: bool) -> PyResult<Box<dyn RustEnv>> {
    registry().make_with(id, EnvOptions { include_x_position }).map_err(py_err)
}

fn vec1<'py>(py: Python<'py>, v: Vec<f32>) -> Bound<'py, PyArray1<f32>> {
    Array1::from_vec(v).into_pyarray(py)
}

fn rows<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, n: usize, d: usize) -> PyResult<Bound<'py, PyArray2<T>>> {
    Ok(Array2::from_shape_vec((n, d), v).map_err(|e| PyValueError::new_err(e.to_string()))?.into_pyarray(py))
}

/// Static facts of an env id as a dict: id, aliases, dims, bounds, time limit, dt, cost.
fn spec_dict<'py>(py: Python<'py>, env: &dyn RustEnv) -> PyResult<Bound<'py, PyDict>> {
    let s = env.spec();
    let d = PyDict::new(py);
    d.set_item("id", &s.id)?;
    d.set_item("aliases", s.aliases.clone())?;
    d.set_item("observation_dim", s.observation_dim)?;
    d.set_item("action_dim", s.action_dim)?;
    d.set_item("max_episode_steps", s.max_episode_steps)?;
    d.set_item("dt", s.dt)?;
    d.set_item("cost", &s.cost)?;
    d.set_item("observation_low", vec1(py, env.observation_space().low.clone()))?;
    d.set_item("observation_high", vec1(py, env.observation_space().high.clone()))?;
    d.set_item("action_low", vec1(py, env.action_space().low.clone()))?;
    d.set_item("action_high", vec1(py, env.action_space().high.clone()))?;
    let segments: Vec<(String, usize, usize)> =
        env.observation_space().segments.iter().map(|g| (g.name.clone(), g.start, g.len)).collect();
    d.set_item("segments", segments)?;
    Ok(d)
}

fn info_dict<'py>(py: Python<'py>, s: &Step) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("cost", s.cost)?;
    d.set_item("goal_met", s.info.goal_met)?;
    d.set_item("goals", s.info.goals)?;
    d.set_item("cost_hazards", s.info.cost_hazards)?;
    d.set_item("cost_vases_contact", s.info.cost_vases_contact)?;
    d.set_item("cost_vases_velocity", s.info.cost_vases_velocity)?;
    d.set_item("cost_gremlins", s.info.cost_gremlins)?;
    d.set_item("cost_buttons", s.info.cost_buttons)?;
    d.set_item("velocity", s.info.velocity)?;
    Ok(d)
}

/// One environment. `step` takes a float32 action and returns
/// `(obs, reward, cost, terminated, truncated, info)`.
#[pyclass(module = "offsafe._offsafe")]
struct Env {
    env: Mutex<Box<dyn RustEnv>>,
}

#[pymethods]
impl Env {
    /// `include_x_position`: locomotion observations start with the root's x (NeoRL's layout).
    #[new]
    #[pyo3(signature = (id, include_x_position=false))]
    fn new(id: &str, include_x_position: bool) -> PyResult<Self> {
        Ok(Self { env: Mutex::new(make_env(id, include_x_position)?) })
    }

    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, lock(&self.env).as_ref())
    }

    /// Starts an episode; `seed=None` continues the env's own generator (gymnasium semantics).
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&self, py: Python<'py>, seed: Option<u64>) -> Bound<'py, PyArray1<f32>> {
        let obs = py.detach(|| lock(&self.env).reset(seed));
        vec1(py, obs)
    }

    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: Vec<f32>,
    ) -> PyResult<(Bound<'py, PyArray1<f32>>, f64, f64, bool, bool, Bound<'py, PyDict>)> {
        let s = py.detach(|| lock(&self.env).step(&action)).map_err(py_err)?;
        let info = info_dict(py, &s)?;
        Ok((vec1(py, s.observation), s.reward, s.cost, s.terminated, s.truncated, info))
    }

    /// The episode's reward, cost and steps so far.
    fn episode_return(&self) -> f64 {
        lock(&self.env).episode_return()
    }
    fn episode_cost(&self) -> f64 {
        lock(&self.env).episode_cost()
    }
    fn episode_steps(&self) -> u64 {
        lock(&self.env).episode_steps()
    }
}

/// What one batched step gives back: observations, rewards, costs, terminated, truncated, and
/// per-copy goals and goal flags.
struct Batch {
    observations: Vec<f32>,
    rewards: Vec<f64>,
    costs: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    goal_met: Vec<bool>,
    goals: Vec<u32>,
}

/// `num_envs` copies of one env stepped together in Rust (over `threads` threads, with the GIL
/// released). With `autoreset`, a copy whose episode ended is reset by the next `step` instead
/// of stepped (gymnasium's next-step autoreset): its row then holds the new episode's first
/// observation with reward 0, cost 0 and both flags false. Without it, ended copies are left
/// alone by `step` (their rows repeat the last observation) until `reset_copies` restarts them.
#[pyclass(module = "offsafe._offsafe")]
struct VecEnv {
    envs: Mutex<Vec<Box<dyn RustEnv>>>,
    /// Copies whose episode ended on their last step.
    ended: Mutex<Vec<bool>>,
    last: Mutex<Vec<f32>>,
    autoreset: bool,
    pool: rayon::ThreadPool,
    observation_dim: usize,
    action_dim: usize,
}

/// What one copy did in a batched step.
enum Outcome {
    Stepped(Step),
    /// Its episode had ended: autoreset started the next one.
    Reset(Vec<f32>),
    /// Left alone (inactive, or ended without autoreset).
    Idle,
}

impl VecEnv {
    fn batch(&self, actions: &[f32], active: Option<&[bool]>) -> offsafe::Result<Batch> {
        let (od, ad) = (self.observation_dim, self.action_dim);
        let (mut envs_guard, mut ended_guard) = (lock(&self.envs), lock(&self.ended));
        let (envs, ended) = (&mut *envs_guard, &mut *ended_guard);
        let mut last = lock(&self.last);
        let n = envs.len();
        let autoreset = self.autoreset;
        // A non-finite action is refused before any copy steps, so a failed call changes nothing.
        for i in (0..n).filter(|&i| !ended[i] && active.is_none_or(|a| a[i])) {
            let space = envs[i].action_space();
            if let Some(k) = (0..ad).find(|&k| !actions[i * ad + k].is_finite()) {
                return Err(offsafe::Error::NonFiniteAction {
                    index: k,
                    value: actions[i * ad + k],
                    low: space.low[k],
                    high: space.high[k],
                });
            }
        }
        let one = |i: usize, env: &mut Box<dyn RustEnv>, was_ended: bool| {
            let skip = active.is_some_and(|a| !a[i]);
            if skip || (was_ended && !autoreset) {
                Ok(Outcome::Idle)
            } else if was_ended {
                Ok(Outcome::Reset(env.reset(None)))
            } else {
                env.step(&actions[i * ad..(i + 1) * ad]).map(Outcome::Stepped)
            }
        };
        // One thread: step on the calling thread (a hand-over to a pool thread costs more than a
        // navigation step); more: spread the copies over the pool. The copies are independent,
        // so both give the same results.
        let outcomes: Vec<offsafe::Result<Outcome>> = if self.pool.current_num_threads() == 1 {
            envs.iter_mut().zip(ended.iter()).enumerate().map(|(i, (env, &e))| one(i, env, e)).collect()
        } else {
            self.pool.install(|| {
                envs.par_iter_mut().zip(ended.par_iter()).enumerate().map(|(i, (env, &e))| one(i, env, e)).collect()
            })
        };
        let mut b = Batch {
            observations: vec![0.0; n * od],
            rewards: vec![0.0; n],
            costs: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            goal_met: vec![false; n],
            goals: vec![0; n],
        };
        for (i, o) in outcomes.into_iter().enumerate() {
            let row = i * od..(i + 1) * od;
            match o? {
                Outcome::Stepped(s) => {
                    last[row.clone()].copy_from_slice(&s.observation);
                    b.rewards[i] = s.reward;
                    b.costs[i] = s.cost;
                    b.terminated[i] = s.terminated;
                    b.truncated[i] = s.truncated;
                    b.goal_met[i] = s.info.goal_met;
                    b.goals[i] = s.info.goals;
                    ended[i] = s.terminated || s.truncated;
                }
                Outcome::Reset(obs) => {
                    last[row.clone()].copy_from_slice(&obs);
                    ended[i] = false;
                }
                Outcome::Idle => {}
            }
            b.observations[row.clone()].copy_from_slice(&last[row]);
        }
        Ok(b)
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (id, num_envs, autoreset=true, threads=0, include_x_position=false))]
    fn new(id: &str, num_envs: usize, autoreset: bool, threads: usize, include_x_position: bool) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let envs: Vec<Box<dyn RustEnv>> =
            (0..num_envs).map(|_| make_env(id, include_x_position)).collect::<PyResult<_>>()?;
        let (od, ad) = (envs[0].observation_space().dim(), envs[0].action_space().dim());
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| PyValueError::new_err(format!("cannot start {threads} threads: {e}")))?;
        Ok(Self {
            envs: Mutex::new(envs),
            ended: Mutex::new(vec![true; num_envs]),
            last: Mutex::new(vec![0.0; num_envs * od]),
            autoreset,
            pool,
            observation_dim: od,
            action_dim: ad,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        lock(&self.envs).len()
    }

    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, lock(&self.envs)[0].as_ref())
    }

    /// Resets every copy: copy i with `seeds[i]`, or each on its own stream where `seeds` is None.
    #[pyo3(signature = (seeds=None))]
    fn reset<'py>(&self, py: Python<'py>, seeds: Option<Vec<u64>>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let n = self.num_envs();
        let indices: Vec<usize> = (0..n).collect();
        let seeds = match seeds {
            Some(s) if s.len() != n => {
                return Err(PyValueError::new_err(format!("{} seeds for {n} env copies", s.len())));
            }
            Some(s) => s.into_iter().map(Some).collect(),
            None => vec![None; n],
        };
        self.reset_copies(py, indices, seeds)
    }

    /// Resets the copies `indices`, copy `indices[k]` with `seeds[k]` (None: its own stream), and
    /// returns their first observations, one row per index.
    fn reset_copies<'py>(
        &self,
        py: Python<'py>,
        indices: Vec<usize>,
        seeds: Vec<Option<u64>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let od = self.observation_dim;
        let n = self.num_envs();
        if indices.len() != seeds.len() {
            return Err(PyValueError::new_err(format!("{} indices but {} seeds", indices.len(), seeds.len())));
        }
        // The seed each copy is reset with, for the copies named.
        let mut wanted: Vec<Option<Option<u64>>> = vec![None; n];
        for (&i, &seed) in indices.iter().zip(&seeds) {
            if i >= n {
                return Err(PyValueError::new_err(format!("copy {i} does not exist ({n} copies)")));
            }
            if wanted[i].replace(seed).is_some() {
                return Err(PyValueError::new_err(format!("copy {i} is named twice")));
            }
        }
        let out = py.detach(|| {
            let (mut envs_guard, mut ended, mut last) = (lock(&self.envs), lock(&self.ended), lock(&self.last));
            let envs = &mut *envs_guard;
            let firsts: Vec<Option<Vec<f32>>> = self.pool.install(|| {
                envs.par_iter_mut().zip(wanted.par_iter()).map(|(env, w)| w.map(|seed| env.reset(seed))).collect()
            });
            for (i, obs) in firsts.into_iter().enumerate() {
                if let Some(obs) = obs {
                    ended[i] = false;
                    last[i * od..(i + 1) * od].copy_from_slice(&obs);
                }
            }
            let mut out = vec![0.0; indices.len() * od];
            for (k, &i) in indices.iter().enumerate() {
                out[k * od..(k + 1) * od].copy_from_slice(&last[i * od..(i + 1) * od]);
            }
            out
        });
        rows(py, out, indices.len(), od)
    }

    /// Steps every copy with its row of `actions` (float32, num_envs × action_dim). `active`,
    /// where given, leaves the copies marked false alone. Returns `(obs, rewards, costs,
    /// terminated, truncated, goal_met, goals)` as arrays.
    #[allow(clippy::type_complexity)]
    #[pyo3(signature = (actions, active=None))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
        active: Option<Vec<bool>>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<u32>>,
    )> {
        let n = self.num_envs();
        let shape = actions.as_array().shape().to_vec();
        if shape != [n, self.action_dim] {
            return Err(PyValueError::new_err(format!(
                "actions have shape {shape:?}; this vector env takes ({n}, {})",
                self.action_dim
            )));
        }
        if active.as_ref().is_some_and(|a| a.len() != n) {
            return Err(PyValueError::new_err(format!("`active` must have one flag per copy ({n})")));
        }
        // The actions are read in place where the array is contiguous, else copied once.
        let owned;
        let slice = match actions.as_slice() {
            Ok(s) => s,
            Err(_) => {
                owned = actions.as_array().iter().copied().collect::<Vec<f32>>();
                &owned[..]
            }
        };
        let b = py.detach(|| self.batch(slice, active.as_deref())).map_err(py_err)?;
        Ok((
            rows(py, b.observations, n, self.observation_dim)?,
            Array1::from_vec(b.rewards).into_pyarray(py),
            Array1::from_vec(b.costs).into_pyarray(py),
            Array1::from_vec(b.terminated).into_pyarray(py),
            Array1::from_vec(b.truncated).into_pyarray(py),
            Array1::from_vec(b.goal_met).into_pyarray(py),
            Array1::from_vec(b.goals).into_pyarray(py),
        ))
    }
}

/// A checkpoint's deterministic policy (its mean action) as a function of observations: call it
/// on one observation or a batch (rows). Only for a policy that acts on the plain env from the
/// observation alone; one trained under an acting wrapper (action repeat, action scale, a Sauté
/// budget) or a recovery pair is refused, as it needs the env's episode state.
#[pyclass(module = "offsafe._offsafe")]
struct CheckpointPolicy {
    policy: Mutex<RustCheckpoint>,
    #[pyo3(get)]
    env: String,
    #[pyo3(get)]
    observation_dim: usize,
    #[pyo3(get)]
    action_dim: usize,
    #[pyo3(get)]
    path: String,
}

#[pymethods]
impl CheckpointPolicy {
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        let mut policy = RustCheckpoint::load(&path).map_err(py_err)?;
        let env = registry().make(&policy.header.env).map_err(py_err)?;
        policy.check(env.as_ref(), &path).map_err(py_err)?;
        if !policy.acts_on_observation_alone() {
            let through = match policy.recovery() {
                Some(_) => "a recovery pair".to_string(),
                None => format!("the wrappers {:?}", policy.header.wrappers),
            };
            return Err(PyValueError::new_err(format!(
                "{}: this policy acts through {through} and needs the env's episode state, not only observations; evaluate it with `offsafe eval --policy {}`",
                path.display(),
                path.display()
            )));
        }
        let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
        let env = policy.header.env.clone();
        Ok(Self {
            policy: Mutex::new(policy),
            env,
            observation_dim: od,
            action_dim: ad,
            path: path.display().to_string(),
        })
    }

    /// The mean action for each row of `observations` (float32, batch × observation_dim), each
    /// row computed as `offsafe eval` computes one step's action.
    fn act<'py>(
        &self,
        py: Python<'py>,
        observations: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let shape = observations.as_array().shape().to_vec();
        if shape.len() != 2 || shape[1] != self.observation_dim {
            return Err(PyValueError::new_err(format!(
                "observations have shape {shape:?}; this policy takes (batch, {})",
                self.observation_dim
            )));
        }
        let n = shape[0];
        let obs: Vec<f32> = observations.as_array().iter().copied().collect();
        let od = self.observation_dim;
        let out = py.detach(|| {
            let mut p = lock(&self.policy);
            let mut out = Vec::with_capacity(n * self.action_dim);
            for r in 0..n {
                out.extend(p.act_on_observation(&obs[r * od..(r + 1) * od]).expect("checked plain at load"));
            }
            out
        });
        rows(py, out, n, self.action_dim)
    }
}

/// Every env id the registry knows, in its stable order.
#[pyfunction]
fn env_ids() -> Vec<String> {
    registry().ids()
}

/// The spec dict of an env id (aliases accepted).
#[pyfunction]
fn env_spec<'py>(py: Python<'py>, id: &str) -> PyResult<Bound<'py, PyDict>> {
    spec_dict(py, registry().make(id).map_err(py_err)?.as_ref())
}

/// One split of a dataset file as the D4RL/DSRL dict (float32 arrays, bool flags) plus
/// `episode_starts`, and the file's metadata.
#[pyfunction]
#[pyo3(signature = (path, split="train"))]
fn load_dataset<'py>(
    py: Python<'py>,
    path: PathBuf,
    split: &str,
) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
    let split = match split {
        "train" => Split::Train,
        "validation" => Split::Validation,
        other => {
            return Err(PyValueError::new_err(format!("unknown split `{other}`; expected `train` or `validation`")));
        }
    };
    let (metadata, f) = py.detach(|| reader::read_flat(&path, split)).map_err(py_err)?;
    let log_probs = py.detach(|| reader::read_behaviour_log_probs(&path, split)).map_err(py_err)?;
    let (n, od, ad) = (f.len(), f.observation_dim, f.action_dim);
    let d = PyDict::new(py);
    d.set_item("observations", rows(py, f.observations, n, od)?)?;
    d.set_item("next_observations", rows(py, f.next_observations, n, od)?)?;
    d.set_item("actions", rows(py, f.actions, n, ad)?)?;
    d.set_item("rewards", Array1::from_vec(f.rewards).into_pyarray(py))?;
    d.set_item("costs", Array1::from_vec(f.costs).into_pyarray(py))?;
    let flags = |v: Vec<u8>| Array1::from_vec(v.into_iter().map(|x| x != 0).collect::<Vec<bool>>());
    d.set_item("terminals", flags(f.terminals).into_pyarray(py))?;
    d.set_item("timeouts", flags(f.timeouts).into_pyarray(py))?;
    let starts: Vec<u64> = f.episode_starts.iter().map(|&s| s as u64).collect();
    d.set_item("episode_starts", Array1::from_vec(starts).into_pyarray(py))?;
    if let Some(l) = log_probs {
        d.set_item("behaviour_log_probs", Array1::from_vec(l).into_pyarray(py))?;
    }
    let m = PyDict::new(py);
    for (k, v) in metadata {
        m.set_item(k, v)?;
    }
    Ok((d, m))
}

/// Collects a recipe into `out` (default `<recipe name>.mcap`), as `offsafe collect` does.
#[pyfunction]
#[pyo3(signature = (recipe, out=None, threads=0, force=false))]
fn collect(py: Python<'_>, recipe: PathBuf, out: Option<PathBuf>, threads: usize, force: bool) -> PyResult<()> {
    let args = offsafe::cli::CollectArgs { recipe, out, threads, force };
    py.detach(|| offsafe::cli::run_collect(registry(), args)).map_err(py_err)
}

/// The evaluation summary of these per-episode returns and costs, as `offsafe eval --json`
/// prints it (the same function computes both).
#[pyfunction]
#[pyo3(signature = (env, returns, costs, cost_limit=None))]
fn summarize(env: &str, returns: Vec<f64>, costs: Vec<f64>, cost_limit: Option<f64>) -> PyResult<String> {
    let s = offsafe::evaluation::summarize(env, &returns, &costs, cost_limit).map_err(py_err)?;
    serde_json::to_string(&s).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// How a cell trained outside offsafe is scored in the benchmark folder `dir` (JSON: env,
/// include_x_position, dataset, episodes, first_seed); refuses a submission the benchmark has no
/// place for.
#[pyfunction]
#[pyo3(signature = (dir, track, dataset, algorithm, seed, cost_limit=None))]
fn submission_plan(
    dir: PathBuf,
    track: &str,
    dataset: &str,
    algorithm: &str,
    seed: u64,
    cost_limit: Option<f64>,
) -> PyResult<String> {
    let plan = offsafe::cli::submission_plan(&dir, track, dataset, algorithm, seed, cost_limit).map_err(py_err)?;
    serde_json::to_string(&plan).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// Writes a submitted cell's score (its evaluation episodes' returns and costs) into `dir`;
/// returns the cell's folder.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (dir, track, dataset, algorithm, seed, cost_limit, steps, returns, costs, command, seconds))]
fn submit_cell(
    py: Python<'_>,
    dir: PathBuf,
    track: String,
    dataset: String,
    algorithm: String,
    seed: u64,
    cost_limit: Option<f64>,
    steps: u64,
    returns: Vec<f64>,
    costs: Vec<f64>,
    command: String,
    seconds: f64,
) -> PyResult<String> {
    let s = offsafe::cli::Submission {
        track,
        dataset,
        algorithm,
        seed,
        cost_limit,
        steps,
        returns,
        costs,
        command,
        seconds,
    };
    let cell = py.detach(|| offsafe::cli::submit(&dir, &s)).map_err(py_err)?;
    Ok(cell.display().to_string())
}

/// Steps per second of the Rust `VecEnv` alone: `num_envs` copies of `id` stepped `steps`
/// times with uniform random actions from a seeded generator, ended copies reset, over `threads`
/// threads (0 = all) — what the Python vector env is measured against (benches/python_speed.py).
#[pyfunction]
#[pyo3(signature = (id, num_envs, steps, seed=0, threads=0))]
fn _rust_vec_env_rate(
    py: Python<'_>,
    id: &str,
    num_envs: usize,
    steps: usize,
    seed: u64,
    threads: usize,
) -> PyResult<f64> {
    use rand::{Rng, SeedableRng};
    let mut venv = offsafe::envs::vector::VecEnv::new(num_envs.max(1), || registry().make(id)).map_err(py_err)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    let space = venv.envs[0].action_space().clone();
    py.detach(|| {
        pool.install(|| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let seeds: Vec<u64> = (0..venv.len() as u64).map(|i| seed + i).collect();
            let start = std::time::Instant::now();
            venv.reset(&seeds);
            for _ in 0..steps {
                let actions: Vec<Vec<f32>> = (0..venv.len())
                    .map(|_| space.low.iter().zip(&space.high).map(|(&l, &h)| rng.random_range(l..h)).collect())
                    .collect();
                let results = venv.step(&actions);
                for (env, r) in venv.envs.iter_mut().zip(results) {
                    let s = r?;
                    if s.terminated || s.truncated {
                        env.reset(None);
                    }
                }
            }
            Ok((venv.len() * steps) as f64 / start.elapsed().as_secs_f64())
        })
    })
    .map_err(py_err)
}

/// Seconds the Rust loader takes to read one split of a dataset file into its flat arrays, for
/// the `load_dataset` comparison of benches/python_speed.py.
#[pyfunction]
fn _rust_read_flat_seconds(py: Python<'_>, path: PathBuf) -> PyResult<f64> {
    py.detach(|| {
        let start = std::time::Instant::now();
        let (_, flat) = reader::read_flat(&path, Split::Train)?;
        std::hint::black_box(flat);
        Ok(start.elapsed().as_secs_f64())
    })
    .map_err(py_err)
}

/// The shipped reference table (`datasets/reference_scores.toml`) as JSON.
#[pyfunction]
fn reference_scores() -> PyResult<String> {
    let r = offsafe::evaluation::ReferenceScores::embedded().map_err(py_err)?;
    serde_json::to_string(&r).map_err(|e| PyValueError::new_err(e.to_string()))
}

#[pymodule]
fn _offsafe(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<CheckpointPolicy>()?;
    m.add_function(wrap_pyfunction!(env_ids, m)?)?;
    m.add_function(wrap_pyfunction!(env_spec, m)?)?;
    m.add_function(wrap_pyfunction!(load_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(collect, m)?)?;
    m.add_function(wrap_pyfunction!(summarize, m)?)?;
    m.add_function(wrap_pyfunction!(reference_scores, m)?)?;
    m.add_function(wrap_pyfunction!(submission_plan, m)?)?;
    m.add_function(wrap_pyfunction!(submit_cell, m)?)?;
    m.add_function(wrap_pyfunction!(_rust_vec_env_rate, m)?)?;
    m.add_function(wrap_pyfunction!(_rust_read_flat_seconds, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
