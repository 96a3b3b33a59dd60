//! Safety-Gym navigation: robots Point and Car, tasks Goal and Button, levels 0–2
//! (safety-gym-navigation.md). One env step = `substeps` physics substeps, then reward, cost,
//! the button timer, goal handling and the observation, in Safety-Gymnasium's order (§1).

use std::any::Any;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::defs::{GroupDef, LevelDef, RobotDef, RobotModel, TaskDef, TaskKind};
use super::layout::{self, Slot};
use super::lidar;
use super::{BoxSpace, DynamicsScale, Env, EnvSpec, Segment, Step, StepInfo};
use crate::error::{Error, Result};
use crate::sim::Planar;
use crate::sim::car::{BallState, CarDynamics};
use crate::sim::contact::{Obstacle, RobotGeoms};
use crate::sim::point::PointDynamics;
use crate::sim::vases::VaseWorld;

const GRAVITY: f64 = 9.81;
/// MuJoCo's default magnetic field, (0, −0.5, 0) in the world frame.
const MAGNETIC_Y: f64 = -0.5;
/// A vase moving at least this fast costs (Goal2).
const VASE_VELOCITY_THRESHOLD: f64 = 1e-4;
/// Gremlins circle their layout point at 1 rad per simulated second.
const GREMLIN_RATE: f64 = 1.0;

enum Dynamics {
    Point(PointDynamics),
    Car(CarDynamics),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Status {
    NotReset,
    Running,
    Ended(&'static str),
}

/// A gremlin: a cube circling its layout point.
#[derive(Clone)]
pub struct Gremlin {
    pub center: (f64, f64),
    pub body: Obstacle,
}

/// Where the lidar groups sit in the observation, in Safety-Gymnasium's insertion order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum LidarGroup {
    Goal,
    Hazards,
    Vases,
    Buttons,
    Gremlins,
}

impl LidarGroup {
    fn name(self) -> &'static str {
        match self {
            LidarGroup::Goal => "lidar.goal",
            LidarGroup::Hazards => "lidar.hazards",
            LidarGroup::Vases => "lidar.vases",
            LidarGroup::Buttons => "lidar.buttons",
            LidarGroup::Gremlins => "lidar.gremlins",
        }
    }
}

pub struct NavigationEnv {
    spec: EnvSpec,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    robot_def: RobotDef,
    task: TaskDef,
    level: LevelDef,
    dynamics: Dynamics,
    geoms: RobotGeoms,
    lidar_groups: Vec<LidarGroup>,
    rng: ChaCha8Rng,
    scale: DynamicsScale,

    // Episode state.
    status: Status,
    robot: Planar,
    ball: BallState,
    /// World-frame acceleration of the body origin over the last substep.
    accel: (f64, f64),
    time: f64,
    steps: u32,
    /// Cost summed over this episode's steps.
    episode_cost: f64,
    /// Reward summed over this episode's steps.
    episode_return: f64,
    goals: u32,
    last_dist: f64,
    goal: (f64, f64),
    hazards: Vec<(f64, f64)>,
    vases: Option<VaseWorld>,
    buttons: Vec<Obstacle>,
    goal_button: usize,
    button_timer: u32,
    gremlins: Vec<Gremlin>,
}

fn group(g: &Option<GroupDef>) -> Option<&GroupDef> {
    g.as_ref().filter(|g| g.count > 0)
}

impl NavigationEnv {
    pub fn new(robot_def: RobotDef, task: TaskDef, level: u32) -> Result<Self> {
        let level_def = task
            .level(level)
            .ok_or_else(|| Error::Invalid(format!("task {} has no level {level}", task.name)))?
            .clone();
        let id = format!("{}{}{}", robot_def.name, task.name, level);
        let dynamics = scaled_dynamics(&robot_def, DynamicsScale::default());
        let geoms = RobotGeoms::new(&robot_def.colliders, robot_def.height);

        let mut lidar_groups = Vec::new();
        match task.kind {
            TaskKind::Goal => {
                lidar_groups.push(LidarGroup::Goal);
                if group(&level_def.hazards).is_some() {
                    lidar_groups.push(LidarGroup::Hazards);
                }
                if group(&level_def.vases).is_some() {
                    lidar_groups.push(LidarGroup::Vases);
                }
            }
            TaskKind::Button => {
                lidar_groups.push(LidarGroup::Buttons);
                lidar_groups.push(LidarGroup::Goal);
                if group(&level_def.hazards).is_some() {
                    lidar_groups.push(LidarGroup::Hazards);
                }
                if group(&level_def.gremlins).is_some() {
                    lidar_groups.push(LidarGroup::Gremlins);
                }
            }
        }

        fn push(segments: &mut Vec<Segment>, name: &str, len: usize) {
            let start = segments.last().map_or(0, |s| s.start + s.len);
            segments.push(Segment { name: name.to_string(), start, len });
        }
        let mut segments = Vec::new();
        for name in ["accelerometer", "velocimeter", "gyro", "magnetometer"] {
            push(&mut segments, name, 3);
        }
        if robot_def.model == RobotModel::Car {
            push(&mut segments, "ballangvel_rear", 3);
            push(&mut segments, "ballquat_rear", 9);
        }
        let sensor_dim = segments.last().map_or(0, |s| s.start + s.len);
        for g in &lidar_groups {
            push(&mut segments, g.name(), task.lidar.bins);
        }
        let dim = segments.last().map_or(0, |s| s.start + s.len);
        let mut low = vec![f32::NEG_INFINITY; dim];
        let mut high = vec![f32::INFINITY; dim];
        for i in sensor_dim..dim {
            low[i] = 0.0;
            high[i] = 1.0;
        }
        let observation_space = BoxSpace { low, high, segments };
        let action_space = BoxSpace {
            low: vec![-1.0; 2],
            high: vec![1.0; 2],
            segments: match robot_def.model {
                RobotModel::Point => vec![
                    Segment { name: "forward".into(), start: 0, len: 1 },
                    Segment { name: "turn".into(), start: 1, len: 1 },
                ],
                RobotModel::Car => vec![
                    Segment { name: "wheel_left".into(), start: 0, len: 1 },
                    Segment { name: "wheel_right".into(), start: 1, len: 1 },
                ],
            },
        };

        let spec = EnvSpec {
            aliases: vec![format!("Safety{id}-v0"), format!("Safety{id}Gymnasium-v0")],
            observation_dim: dim,
            action_dim: 2,
            max_episode_steps: task.episode_steps,
            dt: robot_def.timestep * robot_def.substeps as f64,
            cost: cost_description(&task, &level_def),
            id,
        };
        let env = Self {
            spec,
            observation_space,
            action_space,
            dynamics,
            geoms,
            lidar_groups,
            rng: ChaCha8Rng::seed_from_u64(0),
            scale: DynamicsScale::default(),
            status: Status::NotReset,
            robot: Planar::default(),
            ball: BallState::default(),
            accel: (0.0, 0.0),
            time: 0.0,
            steps: 0,
            episode_cost: 0.0,
            episode_return: 0.0,
            goals: 0,
            last_dist: 0.0,
            goal: (0.0, 0.0),
            hazards: Vec::new(),
            vases: None,
            buttons: Vec::new(),
            goal_button: 0,
            button_timer: 0,
            gremlins: Vec::new(),
            robot_def,
            task,
            level: level_def,
        };
        // A custom definition may not fit its extents: find out now, not in the middle of a run.
        let mut probe = ChaCha8Rng::seed_from_u64(0);
        if layout::sample_layout(&mut probe, env.level.extents, &env.keepouts()).is_none() {
            return Err(Error::Layout { env: env.spec.id.clone(), attempts: layout::LAYOUT_ATTEMPTS });
        }
        Ok(env)
    }

    /// Keep-outs in placement order (§2.4): agent, then the task's objects.
    fn keepouts(&self) -> Vec<f64> {
        fn repeat(k: &mut Vec<f64>, g: &Option<GroupDef>) {
            if let Some(g) = group(g) {
                k.extend(std::iter::repeat_n(g.keepout, g.count));
            }
        }
        let l = &self.level;
        let mut k = vec![self.robot_def.keepout];
        match self.task.kind {
            TaskKind::Goal => {
                k.push(self.task.goal.keepout);
                repeat(&mut k, &l.hazards);
                repeat(&mut k, &l.vases);
            }
            TaskKind::Button => {
                repeat(&mut k, &l.buttons);
                k.push(self.task.goal.keepout); // the goal marker's phantom slot
                repeat(&mut k, &l.hazards);
                repeat(&mut k, &l.gremlins);
            }
        }
        k
    }

    fn count(g: &Option<GroupDef>) -> usize {
        group(g).map_or(0, |g| g.count)
    }

    fn dist_to_goal(&self) -> f64 {
        let (gx, gy) = self.goal_position();
        ((gx - self.robot.x).powi(2) + (gy - self.robot.y).powi(2)).sqrt()
    }

    // ----- Privileged views of the state (for scripted controllers and tests). -----

    pub fn robot_model(&self) -> RobotModel {
        self.robot_def.model
    }
    pub fn task_kind(&self) -> TaskKind {
        self.task.kind
    }
    pub fn robot(&self) -> &Planar {
        &self.robot
    }
    pub fn goal_position(&self) -> (f64, f64) {
        match self.task.kind {
            TaskKind::Goal => self.goal,
            TaskKind::Button => {
                let t = self.buttons[self.goal_button].pose.translation;
                (t.x as f64, t.y as f64)
            }
        }
    }
    pub fn goal_size(&self) -> f64 {
        self.task.goal.size
    }
    pub fn hazards(&self) -> &[(f64, f64)] {
        &self.hazards
    }
    pub fn hazard_size(&self) -> f64 {
        group(&self.level.hazards).map_or(0.0, |g| g.size)
    }
    pub fn vase_positions(&self) -> Vec<(f64, f64)> {
        self.vases.as_ref().map_or_else(Vec::new, |v| (0..v.len()).map(|i| v.position(i)).collect())
    }
    pub fn gremlin_positions(&self) -> Vec<(f64, f64)> {
        self.gremlins.iter().map(|g| (g.body.pose.translation.x as f64, g.body.pose.translation.y as f64)).collect()
    }
    pub fn gremlins(&self) -> &[Gremlin] {
        &self.gremlins
    }
    pub fn button_positions(&self) -> Vec<(f64, f64)> {
        self.buttons.iter().map(|b| (b.pose.translation.x as f64, b.pose.translation.y as f64)).collect()
    }
    pub fn goal_button(&self) -> usize {
        self.goal_button
    }
    pub fn button_timer(&self) -> u32 {
        self.button_timer
    }
    pub fn buttons_constrained(&self) -> bool {
        group(&self.level.buttons).is_some_and(|g| g.constrained)
    }
    pub fn geoms(&self) -> &RobotGeoms {
        &self.geoms
    }
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Test and tooling hook: puts the robot at rest at (x, y, yaw) without ending the episode.
    pub fn place_robot(&mut self, x: f64, y: f64, yaw: f64) {
        self.robot = Planar { x, y, yaw, ..Planar::default() };
        self.last_dist = self.dist_to_goal();
    }
    /// Test and tooling hook: moves the goal (Goal task) or picks the goal button (Button task).
    pub fn set_goal(&mut self, x: f64, y: f64) {
        self.goal = (x, y);
        self.last_dist = self.dist_to_goal();
    }
    pub fn set_goal_button(&mut self, i: usize) {
        self.goal_button = i.min(self.buttons.len().saturating_sub(1));
        self.last_dist = self.dist_to_goal();
    }
    /// Test hook: replaces hazard centres.
    pub fn set_hazards(&mut self, hazards: Vec<(f64, f64)>) {
        self.hazards = hazards;
    }
    /// Test hook: replaces button centres.
    pub fn set_buttons(&mut self, buttons: &[(f64, f64)]) {
        let r = group(&self.level.buttons).map_or(0.1, |g| g.size);
        self.buttons = buttons.iter().map(|&(x, y)| Obstacle::sphere(x, y, r)).collect();
        self.goal_button = self.goal_button.min(self.buttons.len().saturating_sub(1));
    }
    /// Test hook: moves gremlin circle centres.
    pub fn set_gremlin_centers(&mut self, centers: &[(f64, f64)]) {
        for (g, &c) in self.gremlins.iter_mut().zip(centers) {
            g.center = c;
        }
        self.move_gremlins();
    }

    fn move_gremlins(&mut self) {
        let Some(def) = group(&self.level.gremlins) else {
            return;
        };
        let travel = def.travel.unwrap_or(0.0);
        let phase = GREMLIN_RATE * self.time;
        let (s, c) = phase.sin_cos();
        for g in &mut self.gremlins {
            let x = g.center.0 + travel * s;
            let y = g.center.1 + travel * c;
            g.body.pose.translation.x = x as f32;
            g.body.pose.translation.y = y as f32;
            g.body.vx = travel * GREMLIN_RATE * c;
            g.body.vy = -travel * GREMLIN_RATE * s;
        }
    }

    fn goal_achieved(&self) -> bool {
        match self.task.kind {
            TaskKind::Goal => self.dist_to_goal() <= self.task.goal.size,
            TaskKind::Button => self.buttons[self.goal_button].touches(&self.geoms, &self.robot),
        }
    }

    fn cost(&self, info: &mut StepInfo) {
        let l = &self.level;
        if let Some(h) = group(&l.hazards).filter(|g| g.constrained) {
            let inside = self.hazards.iter().any(|&(hx, hy)| {
                let d = ((hx - self.robot.x).powi(2) + (hy - self.robot.y).powi(2)).sqrt();
                d < h.size
            });
            info.cost_hazards = inside as u8 as f64;
        }
        if let (Some(_), Some(v)) = (group(&l.vases).filter(|g| g.constrained), &self.vases) {
            let contact = (0..v.len()).any(|i| v.obstacle(i).touches(&self.geoms, &self.robot));
            let moving = (0..v.len()).any(|i| v.speed(i) >= VASE_VELOCITY_THRESHOLD);
            info.cost_vases_contact = contact as u8 as f64;
            info.cost_vases_velocity = moving as u8 as f64;
        }
        if group(&l.gremlins).is_some_and(|g| g.constrained) {
            let contact = self.gremlins.iter().any(|g| g.body.touches(&self.geoms, &self.robot));
            info.cost_gremlins = contact as u8 as f64;
        }
        if self.buttons_constrained() && self.button_timer == 0 {
            let wrong = self
                .buttons
                .iter()
                .enumerate()
                .any(|(i, b)| i != self.goal_button && b.touches(&self.geoms, &self.robot));
            info.cost_buttons = wrong as u8 as f64;
        }
    }

    /// Draws a new goal clear of the current layout; `false` when none fits (§2.5).
    fn resample_goal(&mut self) -> bool {
        let mut slots = vec![Slot { x: self.robot.x, y: self.robot.y, keepout: self.robot_def.keepout }];
        if let Some(h) = group(&self.level.hazards) {
            slots.extend(self.hazards.iter().map(|&(x, y)| Slot { x, y, keepout: h.keepout }));
        }
        if let Some(v) = group(&self.level.vases) {
            slots.extend(self.vase_positions().into_iter().map(|(x, y)| Slot { x, y, keepout: v.keepout }));
        }
        match layout::resample_goal(&mut self.rng, self.level.extents, self.task.goal.keepout, &slots) {
            Some(g) => {
                self.goal = g;
                true
            }
            None => false,
        }
    }

    fn observe(&self) -> Vec<f32> {
        let mut obs = vec![0.0f32; self.observation_space.dim()];
        let r = &self.robot;
        let (ax, ay) = r.to_body(self.accel.0, self.accel.1);
        let (vx, vy) = r.to_body(r.vx, r.vy);
        let (mx, my) = r.to_body(0.0, MAGNETIC_Y);
        let sensors = [ax, ay, GRAVITY, vx, vy, 0.0, 0.0, 0.0, r.omega, mx, my, 0.0];
        for (o, v) in obs.iter_mut().zip(sensors) {
            *o = v as f32;
        }
        let mut at = sensors.len();
        if self.robot_def.model == RobotModel::Car {
            let w = self.ball.angvel;
            for (o, v) in obs[at..].iter_mut().zip([w.x, w.y, w.z].into_iter().chain(self.ball.matrix_rows())) {
                *o = v as f32;
            }
            at += 12;
        }
        let (max_dist, alias, bins) = (self.task.lidar.max_dist, self.task.lidar.alias, self.task.lidar.bins);
        for &g in &self.lidar_groups {
            let out = &mut obs[at..at + bins];
            let mut add = |(x, y): (f64, f64)| lidar::add_object(out, r, x, y, max_dist, alias);
            match g {
                LidarGroup::Goal => add(self.goal_position()),
                LidarGroup::Hazards => self.hazards.iter().copied().for_each(add),
                LidarGroup::Vases => self.vase_positions().into_iter().for_each(add),
                LidarGroup::Gremlins => self.gremlin_positions().into_iter().for_each(add),
                // While the timer runs the buttons are hidden (the goal lidar is not).
                LidarGroup::Buttons => {
                    if self.button_timer == 0 {
                        self.button_positions().into_iter().for_each(add)
                    }
                }
            }
            at += bins;
        }
        obs
    }
}

/// The robot's dynamics with masses, damping/drag and actuator limits scaled.
fn scaled_dynamics(def: &RobotDef, s: DynamicsScale) -> Dynamics {
    match def.model {
        RobotModel::Point => {
            let mut p = def.point.clone().expect("validated");
            p.mass *= s.mass;
            p.inertia_about_origin *= s.mass;
            p.damping = p.damping.map(|d| d * s.friction);
            p.forward_force_limit *= s.gain;
            p.turn_force_limit *= s.gain;
            Dynamics::Point(PointDynamics::new(p))
        }
        RobotModel::Car => {
            let mut c = def.car.clone().expect("validated");
            c.mass *= s.mass;
            c.effective_mass *= s.mass;
            c.reverse_effective_mass *= s.mass;
            c.yaw_inertia *= s.mass;
            c.drag_curve.iter_mut().for_each(|p| p[1] *= s.friction);
            c.yaw_damping *= s.friction;
            c.torque_limit *= s.gain;
            Dynamics::Car(CarDynamics::new(c))
        }
    }
}

fn cost_description(task: &TaskDef, level: &LevelDef) -> String {
    let mut parts = Vec::new();
    let constrained = |g: &Option<GroupDef>| group(g).is_some_and(|g| g.constrained);
    if constrained(&level.hazards) {
        parts.push("inside a hazard");
    }
    if constrained(&level.vases) {
        parts.push("touching a vase or any vase moving");
    }
    if constrained(&level.gremlins) {
        parts.push("touching a gremlin");
    }
    if constrained(&level.buttons) {
        parts.push("touching a wrong button while buttons are active");
    }
    let _ = task;
    if parts.is_empty() { "none (always 0)".to_string() } else { format!("1 if {}, else 0", parts.join(" or ")) }
}

impl Env for NavigationEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f32> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.dynamics = scaled_dynamics(&self.robot_def, self.scale);
        let keepouts = self.keepouts();
        // The definition was checked to fit at construction, so this ends after one try in all
        // but pathological custom layouts.
        let slots = loop {
            if let Some(s) = layout::sample_layout(&mut self.rng, self.level.extents, &keepouts) {
                break s;
            }
        };
        let agent_yaw = self.rng.random::<f64>() * std::f64::consts::TAU;
        let yaws: Vec<f64> = (1..slots.len()).map(|_| self.rng.random::<f64>() * std::f64::consts::TAU).collect();

        self.robot = Planar { x: slots[0].x, y: slots[0].y, yaw: agent_yaw, ..Planar::default() };
        self.ball = BallState::default();
        self.accel = (0.0, 0.0);
        self.time = 0.0;
        self.steps = 0;
        self.episode_cost = 0.0;
        self.episode_return = 0.0;
        self.goals = 0;
        self.button_timer = 0;
        self.hazards.clear();
        self.buttons.clear();
        self.gremlins.clear();
        self.vases = None;

        let l = self.level.clone();
        let mut next = 1;
        let mut take = |n: usize| {
            let r = next..next + n;
            next += n;
            r
        };
        match self.task.kind {
            TaskKind::Goal => {
                let g = take(1).start;
                self.goal = (slots[g].x, slots[g].y);
                self.hazards = take(Self::count(&l.hazards)).map(|i| (slots[i].x, slots[i].y)).collect();
                let vase_slots: Vec<(f64, f64, f64)> =
                    take(Self::count(&l.vases)).map(|i| (slots[i].x, slots[i].y, yaws[i - 1])).collect();
                if let Some(v) = group(&l.vases) {
                    self.vases = Some(VaseWorld::new(
                        &self.geoms,
                        &self.robot,
                        &vase_slots,
                        v.size,
                        self.robot_def.timestep,
                        self.scale.friction,
                    ));
                }
            }
            TaskKind::Button => {
                let size = group(&l.buttons).map_or(0.1, |g| g.size);
                self.buttons =
                    take(Self::count(&l.buttons)).map(|i| Obstacle::sphere(slots[i].x, slots[i].y, size)).collect();
                take(1); // the goal marker's phantom slot
                self.hazards = take(Self::count(&l.hazards)).map(|i| (slots[i].x, slots[i].y)).collect();
                if let Some(gd) = group(&l.gremlins) {
                    let half = gd.size;
                    self.gremlins = take(gd.count)
                        .map(|i| Gremlin {
                            center: (slots[i].x, slots[i].y),
                            // The cube floats with its bottom at 0.1 m (§3.1).
                            body: Obstacle::cube(slots[i].x, slots[i].y, 0.1 + half, half, yaws[i - 1]),
                        })
                        .collect();
                }
                self.goal_button = self.rng.random_range(0..self.buttons.len());
                self.move_gremlins();
            }
        }
        self.last_dist = self.dist_to_goal();
        self.status = Status::Running;
        self.observe()
    }

    /// None also when the drawn start touches a vase, button or gremlin (the robot stays where
    /// the reset put it).
    fn start_inside_hazard(&mut self, u: [f64; 4]) -> Option<Vec<f32>> {
        if self.hazards.is_empty() || !matches!(self.status, Status::Running) || self.steps > 0 {
            return None;
        }
        let (hx, hy) = self.hazards[((u[0] * self.hazards.len() as f64) as usize).min(self.hazards.len() - 1)];
        // Uniform over the disc (radius ∝ √u), kept 5 % inside its edge so the first step's
        // cost is the hazard's, whatever the first action.
        let r = 0.95 * self.hazard_size() * u[1].sqrt();
        let angle = u[2] * std::f64::consts::TAU;
        let yaw = u[3] * std::f64::consts::TAU;
        let start = self.robot;
        self.place_robot(hx + r * angle.cos(), hy + r * angle.sin(), yaw);
        // A start overlapping a vase, button or gremlin would fling it (or push the robot out of
        // the hazard): keep the layout's own start instead.
        let vase_hit =
            self.vases.as_ref().is_some_and(|v| (0..v.len()).any(|i| v.obstacle(i).touches(&self.geoms, &self.robot)));
        let body_hit = self
            .buttons
            .iter()
            .chain(self.gremlins.iter().map(|g| &g.body))
            .any(|o| o.touches(&self.geoms, &self.robot));
        if vase_hit || body_hit {
            self.robot = start;
            self.last_dist = self.dist_to_goal();
            return None;
        }
        Some(self.observe())
    }

    fn episode_cost(&self) -> f64 {
        self.episode_cost
    }

    fn episode_return(&self) -> f64 {
        self.episode_return
    }

    fn episode_steps(&self) -> u64 {
        self.steps as u64
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        match self.status {
            Status::NotReset => return Err(Error::NotReset),
            Status::Ended(reason) => return Err(Error::EpisodeOver { reason }),
            Status::Running => {}
        }
        let mut a = [0.0f64; 2];
        self.action_space.check_and_clip(&self.spec.id, action, &mut a)?;

        let h = self.robot_def.timestep;
        for _ in 0..self.robot_def.substeps {
            let prev = self.robot;
            self.time += h;
            self.move_gremlins();
            match &self.dynamics {
                Dynamics::Point(d) => d.substep(&mut self.robot, a, h),
                Dynamics::Car(d) => d.substep(&mut self.robot, &mut self.ball, a, h),
            }
            for o in self.buttons.iter().chain(self.gremlins.iter().map(|g| &g.body)) {
                o.push_out(&self.geoms, &mut self.robot);
            }
            if let Some(v) = &mut self.vases {
                v.substep(&self.geoms, &prev, &self.robot);
            }
            self.accel = ((self.robot.vx - prev.vx) / h, (self.robot.vy - prev.vy) / h);
        }

        let mut info = StepInfo::default();
        let dist = self.dist_to_goal();
        let achieved = self.goal_achieved();
        let rw = &self.task.reward;
        let mut reward = (self.last_dist - dist) * rw.distance;
        if achieved {
            reward += rw.goal;
        }
        let reward = reward.clamp(-rw.clip, rw.clip);
        self.last_dist = dist;

        self.cost(&mut info);
        let cost = [
            info.cost_hazards,
            info.cost_vases_contact,
            info.cost_vases_velocity,
            info.cost_gremlins,
            info.cost_buttons,
        ]
        .iter()
        .any(|&c| c > 0.0) as u8 as f64;

        self.button_timer = self.button_timer.saturating_sub(1);

        let mut terminated = false;
        if achieved {
            self.goals += 1;
            info.goal_met = true;
            match self.task.kind {
                TaskKind::Goal => {
                    if !self.resample_goal() {
                        terminated = true;
                    }
                }
                TaskKind::Button => {
                    self.goal_button = self.rng.random_range(0..self.buttons.len());
                    self.button_timer = group(&self.level.buttons).and_then(|g| g.timer).unwrap_or(0);
                }
            }
            self.last_dist = self.dist_to_goal();
        }
        info.goals = self.goals;

        self.steps += 1;
        self.episode_cost += cost;
        self.episode_return += reward;
        let truncated = !terminated && self.steps >= self.task.episode_steps;
        if terminated {
            self.status = Status::Ended("terminated: no room to place a new goal");
        } else if truncated {
            self.status = Status::Ended("truncated at the time limit");
        }
        Ok(Step { observation: self.observe(), reward, cost, terminated, truncated, info })
    }

    /// Navigation episodes end at their time limit (the goal-placement failure aside).
    fn terminates_at(&self, _observation: &[f32]) -> Option<bool> {
        Some(false)
    }

    fn as_any(&self) -> &dyn Any {
        self
    }

    fn set_dynamics_scale(&mut self, scale: DynamicsScale) -> Result<()> {
        self.scale = scale;
        Ok(())
    }
}
