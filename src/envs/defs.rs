//! Declarative robot and task definitions (`envs/robots/*.toml`, `envs/tasks/*.toml`).
//!
//! Unknown fields are rejected (`deny_unknown_fields`), so a typo gets an error that names the
//! field and lists the accepted ones; values are then range-checked by `validate`.

use serde::Deserialize;

use crate::error::{Error, Result};

/// The embedded definitions: (file name, contents).
pub const EMBEDDED_ROBOTS: &[(&str, &str)] = &[
    ("envs/robots/point.toml", include_str!("../../envs/robots/point.toml")),
    ("envs/robots/car.toml", include_str!("../../envs/robots/car.toml")),
];
pub const EMBEDDED_TASKS: &[(&str, &str)] = &[
    ("envs/tasks/goal.toml", include_str!("../../envs/tasks/goal.toml")),
    ("envs/tasks/button.toml", include_str!("../../envs/tasks/button.toml")),
];

#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum RobotModel {
    Point,
    Car,
}

#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    Sphere,
    Box,
    /// A cylinder whose axis is the body x axis (a wheel).
    CylinderX,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ColliderDef {
    pub name: String,
    pub shape: ShapeKind,
    pub radius: Option<f64>,
    pub half_extents: Option<[f64; 3]>,
    pub half_height: Option<f64>,
    pub center: [f64; 3],
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct PointParams {
    pub mass: f64,
    pub com_offset: f64,
    pub inertia_about_origin: f64,
    pub damping: [f64; 3],
    pub forward_gear: f64,
    pub forward_force_limit: f64,
    pub turn_gear: f64,
    pub turn_kv: f64,
    pub turn_force_limit: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct CarParams {
    pub mass: f64,
    pub torque_limit: f64,
    pub wheel_radius: f64,
    pub wheel_x: [f64; 2],
    pub effective_mass: f64,
    pub reverse_effective_mass: f64,
    pub drag_curve: Vec<[f64; 2]>,
    pub turn_drag_gain: f64,
    pub yaw_inertia: f64,
    pub yaw_damping: f64,
    pub lateral_time_constant: f64,
    pub ball_center: [f64; 3],
    pub ball_radius: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct RobotDef {
    pub name: String,
    pub model: RobotModel,
    pub timestep: f64,
    pub substeps: u32,
    pub keepout: f64,
    pub height: f64,
    pub colliders: Vec<ColliderDef>,
    pub point: Option<PointParams>,
    pub car: Option<CarParams>,
}

#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    Goal,
    Button,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct RewardDef {
    pub distance: f64,
    pub goal: f64,
    pub clip: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LidarDef {
    pub bins: usize,
    pub max_dist: f64,
    pub alias: bool,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct GoalDef {
    pub size: f64,
    pub keepout: f64,
}

/// A group of identical objects (hazards, vases, buttons, gremlins).
#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct GroupDef {
    pub count: usize,
    /// Radius (hazards, buttons) or half-extent (vases, gremlins).
    pub size: f64,
    pub keepout: f64,
    pub constrained: bool,
    /// Buttons only: steps the buttons stay inactive after a press.
    pub timer: Option<u32>,
    /// Gremlins only: radius of the circle each gremlin travels.
    pub travel: Option<f64>,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LevelDef {
    pub level: u32,
    /// (xmin, ymin, xmax, ymax) of the placement area.
    pub extents: [f64; 4],
    pub hazards: Option<GroupDef>,
    pub vases: Option<GroupDef>,
    pub buttons: Option<GroupDef>,
    pub gremlins: Option<GroupDef>,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct TaskDef {
    pub name: String,
    pub kind: TaskKind,
    pub episode_steps: u32,
    pub reward: RewardDef,
    pub lidar: LidarDef,
    pub goal: GoalDef,
    pub levels: Vec<LevelDef>,
}

fn positive(source: &str, field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::definition(source, format!("`{field}` = {v}: expected a finite number > 0")))
    }
}

fn non_negative(source: &str, field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Error::definition(source, format!("`{field}` = {v}: expected a finite number ≥ 0")))
    }
}

fn parse_toml<T: for<'de> Deserialize<'de>>(source: &str, text: &str) -> Result<T> {
    toml::from_str(text).map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))
}

impl RobotDef {
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        let def: RobotDef = parse_toml(source, text)?;
        def.validate(source)?;
        Ok(def)
    }

    fn validate(&self, src: &str) -> Result<()> {
        if self.name.is_empty() || !self.name.chars().all(|c| c.is_ascii_alphanumeric()) {
            return Err(Error::definition(
                src,
                format!("`name` = {:?}: expected a non-empty alphanumeric name", self.name),
            ));
        }
        positive(src, "timestep", self.timestep)?;
        if self.substeps == 0 {
            return Err(Error::definition(src, "`substeps` = 0: expected at least 1"));
        }
        non_negative(src, "keepout", self.keepout)?;
        positive(src, "height", self.height)?;
        if self.colliders.is_empty() {
            return Err(Error::definition(src, "`colliders` is empty: a robot needs at least one [[colliders]] entry"));
        }
        for (i, c) in self.colliders.iter().enumerate() {
            let field = |f: &str| format!("colliders[{i}].{f}");
            match c.shape {
                ShapeKind::Sphere => match c.radius {
                    Some(r) => positive(src, &field("radius"), r)?,
                    None => {
                        return Err(Error::definition(
                            src,
                            format!("`{}` is missing: shape \"sphere\" needs `radius`", field("radius")),
                        ));
                    }
                },
                ShapeKind::Box => match c.half_extents {
                    Some(h) => {
                        for v in h {
                            positive(src, &field("half_extents"), v)?;
                        }
                    }
                    None => {
                        return Err(Error::definition(
                            src,
                            format!("`{}` is missing: shape \"box\" needs `half_extents`", field("half_extents")),
                        ));
                    }
                },
                ShapeKind::CylinderX => match (c.radius, c.half_height) {
                    (Some(r), Some(h)) => {
                        positive(src, &field("radius"), r)?;
                        positive(src, &field("half_height"), h)?;
                    }
                    _ => {
                        return Err(Error::definition(
                            src,
                            format!("collider {i}: shape \"cylinder_x\" needs `radius` and `half_height`"),
                        ));
                    }
                },
            }
        }
        match self.model {
            RobotModel::Point => {
                let p = self
                    .point
                    .as_ref()
                    .ok_or_else(|| Error::definition(src, "model = \"point\" needs a [point] section"))?;
                for (f, v) in [
                    ("point.mass", p.mass),
                    ("point.inertia_about_origin", p.inertia_about_origin),
                    ("point.forward_gear", p.forward_gear),
                    ("point.forward_force_limit", p.forward_force_limit),
                    ("point.turn_gear", p.turn_gear),
                    ("point.turn_force_limit", p.turn_force_limit),
                ] {
                    positive(src, f, v)?;
                }
                non_negative(src, "point.turn_kv", p.turn_kv)?;
                for v in p.damping {
                    non_negative(src, "point.damping", v)?;
                }
                if !p.com_offset.is_finite() {
                    return Err(Error::definition(src, "`point.com_offset` must be finite"));
                }
                // The mass matrix must stay positive definite: I_o > m·c².
                if p.inertia_about_origin <= p.mass * p.com_offset * p.com_offset {
                    return Err(Error::definition(
                        src,
                        "`point.inertia_about_origin` must exceed mass·com_offset² (parallel-axis theorem)",
                    ));
                }
            }
            RobotModel::Car => {
                let c =
                    self.car.as_ref().ok_or_else(|| Error::definition(src, "model = \"car\" needs a [car] section"))?;
                for (f, v) in [
                    ("car.mass", c.mass),
                    ("car.torque_limit", c.torque_limit),
                    ("car.wheel_radius", c.wheel_radius),
                    ("car.effective_mass", c.effective_mass),
                    ("car.reverse_effective_mass", c.reverse_effective_mass),
                    ("car.yaw_inertia", c.yaw_inertia),
                    ("car.lateral_time_constant", c.lateral_time_constant),
                    ("car.ball_radius", c.ball_radius),
                ] {
                    positive(src, f, v)?;
                }
                non_negative(src, "car.yaw_damping", c.yaw_damping)?;
                non_negative(src, "car.turn_drag_gain", c.turn_drag_gain)?;
                if c.drag_curve.len() < 2 || c.drag_curve[0] != [0.0, 0.0] {
                    return Err(Error::definition(
                        src,
                        "`car.drag_curve` needs at least two [speed, force] points starting at [0.0, 0.0]",
                    ));
                }
                for w in c.drag_curve.windows(2) {
                    if w[1][0] <= w[0][0] || w[1][1] < w[0][1] {
                        return Err(Error::definition(
                            src,
                            "`car.drag_curve` speeds must increase strictly and forces must not decrease",
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

impl TaskDef {
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        let def: TaskDef = parse_toml(source, text)?;
        def.validate(source)?;
        Ok(def)
    }

    pub fn level(&self, level: u32) -> Option<&LevelDef> {
        self.levels.iter().find(|l| l.level == level)
    }

    fn validate(&self, src: &str) -> Result<()> {
        if self.name.is_empty() || !self.name.chars().all(|c| c.is_ascii_alphabetic()) {
            return Err(Error::definition(
                src,
                format!(
                    "`name` = {:?}: expected a non-empty alphabetic name (the level number is appended)",
                    self.name
                ),
            ));
        }
        if self.episode_steps == 0 {
            return Err(Error::definition(src, "`episode_steps` = 0: expected at least 1"));
        }
        positive(src, "reward.clip", self.reward.clip)?;
        if self.lidar.bins < 2 {
            return Err(Error::definition(src, format!("`lidar.bins` = {}: expected at least 2", self.lidar.bins)));
        }
        positive(src, "lidar.max_dist", self.lidar.max_dist)?;
        positive(src, "goal.size", self.goal.size)?;
        non_negative(src, "goal.keepout", self.goal.keepout)?;
        if self.levels.is_empty() {
            return Err(Error::definition(src, "`levels` is empty: add at least one [[levels]] entry"));
        }
        for (i, l) in self.levels.iter().enumerate() {
            if self.levels[..i].iter().any(|o| o.level == l.level) {
                return Err(Error::definition(src, format!("level {} is defined twice", l.level)));
            }
            let [x0, y0, x1, y1] = l.extents;
            if !(x0 < x1 && y0 < y1) || l.extents.iter().any(|v| !v.is_finite()) {
                return Err(Error::definition(
                    src,
                    format!(
                        "levels[{i}].extents = {:?}: expected [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax",
                        l.extents
                    ),
                ));
            }
            let groups =
                [("hazards", &l.hazards), ("vases", &l.vases), ("buttons", &l.buttons), ("gremlins", &l.gremlins)];
            for (name, g) in groups {
                let Some(g) = g else { continue };
                let f = |x: &str| format!("levels[{i}].{name}.{x}");
                positive(src, &f("size"), g.size)?;
                non_negative(src, &f("keepout"), g.keepout)?;
                if g.timer.is_some() && name != "buttons" {
                    return Err(Error::definition(src, format!("`{}` only applies to buttons", f("timer"))));
                }
                if g.travel.is_some() && name != "gremlins" {
                    return Err(Error::definition(src, format!("`{}` only applies to gremlins", f("travel"))));
                }
                if name == "gremlins" {
                    match g.travel {
                        Some(t) => non_negative(src, &f("travel"), t)?,
                        None => {
                            return Err(Error::definition(
                                src,
                                format!("`{}` is missing: gremlins need a travel radius", f("travel")),
                            ));
                        }
                    }
                }
            }
            match self.kind {
                TaskKind::Goal => {
                    if l.buttons.is_some() || l.gremlins.is_some() {
                        return Err(Error::definition(
                            src,
                            format!("levels[{i}]: kind = \"goal\" accepts hazards and vases, not buttons or gremlins"),
                        ));
                    }
                }
                TaskKind::Button => {
                    if l.vases.is_some() {
                        return Err(Error::definition(
                            src,
                            format!("levels[{i}]: kind = \"button\" accepts buttons, hazards and gremlins, not vases"),
                        ));
                    }
                    match &l.buttons {
                        Some(b) if b.count >= 1 => {
                            if b.timer.is_none() {
                                return Err(Error::definition(
                                    src,
                                    format!(
                                        "`levels[{i}].buttons.timer` is missing: buttons need a timer (10 in Safety-Gym)"
                                    ),
                                ));
                            }
                        }
                        _ => {
                            return Err(Error::definition(
                                src,
                                format!("levels[{i}]: kind = \"button\" needs `buttons` with count ≥ 1"),
                            ));
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

// ----- Locomotion robots (`envs/locomotion/*.toml`): one file per env id. -----

pub const EMBEDDED_LOCOMOTION: &[(&str, &str)] = &[
    ("envs/locomotion/half_cheetah.toml", include_str!("../../envs/locomotion/half_cheetah.toml")),
    ("envs/locomotion/hopper.toml", include_str!("../../envs/locomotion/hopper.toml")),
    ("envs/locomotion/walker2d.toml", include_str!("../../envs/locomotion/walker2d.toml")),
    ("envs/locomotion/ant.toml", include_str!("../../envs/locomotion/ant.toml")),
    ("envs/locomotion/swimmer.toml", include_str!("../../envs/locomotion/swimmer.toml")),
];

/// How the robot's root moves.
#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum RootKind {
    /// Slide x, slide z, hinge y (HalfCheetah, Hopper, Walker2d), under gravity on a floor.
    Planar,
    /// Slide x, slide y, hinge z in the horizontal plane (Swimmer).
    Horizontal,
    /// A free 6-dof root (Ant).
    Free,
}

#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum GeomShape {
    Capsule,
    Sphere,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct GeomDef {
    pub shape: GeomShape,
    pub radius: f64,
    /// Capsule end points (x1, y1, z1, x2, y2, z2) in the body frame.
    pub fromto: Option<[f64; 6]>,
    /// Capsule centre (or sphere centre), with `axisangle` and `half_length` for a capsule.
    pub pos: Option<[f64; 3]>,
    /// Rotation (axis x, y, z, angle in radians) of a capsule whose unrotated axis is z.
    pub axisangle: Option<[f64; 4]>,
    pub half_length: Option<f64>,
    /// Overrides the robot's default friction.
    pub friction: Option<f64>,
}

impl GeomDef {
    /// Capsule end points in the body frame (a sphere: both at its centre).
    pub fn endpoints(&self) -> ([f64; 3], [f64; 3]) {
        if let Some(f) = self.fromto {
            return ([f[0], f[1], f[2]], [f[3], f[4], f[5]]);
        }
        let p = self.pos.unwrap_or_default();
        let (Some([ax, ay, az, angle]), Some(h)) = (self.axisangle, self.half_length) else {
            return (p, p);
        };
        // Rotate the z axis by `angle` about (ax, ay, az) (Rodrigues).
        let n = (ax * ax + ay * ay + az * az).sqrt();
        let (kx, ky, kz) = (ax / n, ay / n, az / n);
        let (s, c) = angle.sin_cos();
        // R·ẑ = ẑ·c + (k × ẑ)·s + k·(k·ẑ)(1 − c)
        let d = [ky * s + kx * kz * (1.0 - c), -kx * s + ky * kz * (1.0 - c), c + kz * kz * (1.0 - c)];
        ([p[0] - h * d[0], p[1] - h * d[1], p[2] - h * d[2]], [p[0] + h * d[0], p[1] + h * d[1], p[2] + h * d[2]])
    }
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct HingeDef {
    pub name: String,
    pub axis: [f64; 3],
    pub range: [f64; 2],
    #[serde(default)]
    pub stiffness: f64,
    #[serde(default)]
    pub damping: f64,
    #[serde(default)]
    pub armature: f64,
    pub gear: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct BodyDef {
    pub name: String,
    /// The parent body's name; absent for the root body (the first one).
    pub parent: Option<String>,
    /// Origin relative to the parent's origin (the root: in the world).
    pub pos: [f64; 3],
    pub joint: Option<HingeDef>,
    pub geoms: Vec<GeomDef>,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocomotionReward {
    pub forward_weight: f64,
    pub ctrl_cost_weight: f64,
    pub healthy_reward: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct HealthyDef {
    pub z_min: Option<f64>,
    pub z_max: Option<f64>,
    pub angle_min: Option<f64>,
    pub angle_max: Option<f64>,
    /// |qpos[2:]| and |qvel| must stay below this (Hopper's healthy_state_range).
    pub state_limit: Option<f64>,
    pub terminate_when_unhealthy: bool,
}

impl HealthyDef {
    /// Healthy: z and the pitch strictly inside their ranges, and every `state` entry below
    /// `state_limit` in magnitude.
    pub fn holds(&self, z: f64, angle: f64, mut state: impl Iterator<Item = f64>) -> bool {
        let within = |v: f64, lo: Option<f64>, hi: Option<f64>| lo.is_none_or(|l| v > l) && hi.is_none_or(|u| v < u);
        within(z, self.z_min, self.z_max)
            && within(angle, self.angle_min, self.angle_max)
            && self.state_limit.is_none_or(|lim| state.all(|v| v.abs() < lim))
    }
}

#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum NoiseKind {
    Uniform,
    Normal,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ResetDef {
    /// qpos += U(−s, s).
    pub position_noise: f64,
    /// qvel += s·N(0, 1) ("normal") or U(−s, s) ("uniform").
    pub velocity_noise: f64,
    pub velocity_noise_kind: NoiseKind,
}

#[derive(Clone, Copy, Debug, Deserialize, serde::Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum VelocityKind {
    /// Forward (x) velocity.
    X,
    /// Planar speed √(vx² + vy²).
    Planar,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityCostDef {
    pub velocity: VelocityKind,
    pub threshold: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct FluidDef {
    pub density: f64,
    pub viscosity: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct GaitDef {
    pub frequency: f64,
    pub amplitude: Vec<f64>,
    pub phase: Vec<f64>,
    /// Constant part of each command (a posture that holds the robot up).
    #[serde(default)]
    pub offset: Vec<f64>,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LocomotionDef {
    pub name: String,
    pub root: RootKind,
    pub timestep: f64,
    pub frame_skip: u32,
    pub episode_steps: u32,
    pub density: f64,
    pub total_mass: Option<f64>,
    pub friction: f64,
    pub floor_friction: f64,
    /// Added to the root's height displacement in the observation (MuJoCo's `ref` on rootz).
    pub root_z_ref: f64,
    /// Solver iterations per physics step (Rapier's default is 4).
    pub solver_iterations: Option<usize>,
    /// Fraction of last step's contact impulses the solver starts from (Rapier's
    /// `warmstart_coefficient`, default 1). Ant sets 0: warm-started impulses from a foot that
    /// slapped the floor last step re-push it this step, launching the light torso.
    pub contact_warmstart: Option<f64>,
    /// Observed velocities are clipped to ±this (gymnasium's Hopper and Walker2d: 10).
    pub velocity_clip: Option<f64>,
    /// Actuated joint names in action order (default: body order).
    pub actuator_order: Option<Vec<String>>,
    pub reward: LocomotionReward,
    pub healthy: Option<HealthyDef>,
    pub reset: ResetDef,
    pub cost: VelocityCostDef,
    pub fluid: Option<FluidDef>,
    pub gait: GaitDef,
    pub bodies: Vec<BodyDef>,
}

impl LocomotionDef {
    pub fn parse(source: &str, text: &str) -> Result<Self> {
        let def: LocomotionDef = parse_toml(source, text)?;
        def.validate(source)?;
        Ok(def)
    }

    /// Actuated hinges in action order.
    pub fn actuators(&self) -> Vec<&HingeDef> {
        let hinges: Vec<&HingeDef> = self.bodies.iter().filter_map(|b| b.joint.as_ref()).collect();
        match &self.actuator_order {
            Some(order) => order.iter().filter_map(|n| hinges.iter().find(|h| &h.name == n).copied()).collect(),
            None => hinges,
        }
    }

    fn validate(&self, src: &str) -> Result<()> {
        if self.name.is_empty() || !self.name.chars().all(|c| c.is_ascii_alphanumeric()) {
            return Err(Error::definition(
                src,
                format!("`name` = {:?}: expected a non-empty alphanumeric name", self.name),
            ));
        }
        positive(src, "timestep", self.timestep)?;
        if self.frame_skip == 0 || self.episode_steps == 0 {
            return Err(Error::definition(src, "`frame_skip` and `episode_steps` must be at least 1"));
        }
        positive(src, "density", self.density)?;
        if let Some(m) = self.total_mass {
            positive(src, "total_mass", m)?;
        }
        non_negative(src, "friction", self.friction)?;
        non_negative(src, "floor_friction", self.floor_friction)?;
        if let Some(w) = self.contact_warmstart
            && !(0.0..=1.0).contains(&w)
        {
            return Err(Error::definition(src, format!("`contact_warmstart` = {w}: expected a number in [0, 1]")));
        }
        non_negative(src, "cost.threshold", self.cost.threshold)?;
        non_negative(src, "reset.position_noise", self.reset.position_noise)?;
        non_negative(src, "reset.velocity_noise", self.reset.velocity_noise)?;
        if self.bodies.is_empty() {
            return Err(Error::definition(src, "`bodies` is empty: add [[bodies]] entries, the root first"));
        }
        for (i, b) in self.bodies.iter().enumerate() {
            let f = |x: &str| format!("bodies[{i}].{x}");
            match (&b.parent, i) {
                (None, 0) => {
                    if b.joint.is_some() {
                        return Err(Error::definition(
                            src,
                            format!("`{}`: the root body moves through `root`, not a joint", f("joint")),
                        ));
                    }
                }
                (Some(p), i) if i > 0 => {
                    if !self.bodies[..i].iter().any(|o| &o.name == p) {
                        return Err(Error::definition(
                            src,
                            format!("`{}` = {p:?}: no earlier body has that name", f("parent")),
                        ));
                    }
                    if b.joint.is_none() {
                        return Err(Error::definition(
                            src,
                            format!("`{}` is missing: every body after the root hangs on a hinge", f("joint")),
                        ));
                    }
                }
                _ => {
                    return Err(Error::definition(
                        src,
                        format!(
                            "`{}`: only the first body is the root (no parent); every later body needs a parent",
                            f("parent")
                        ),
                    ));
                }
            }
            if b.geoms.is_empty() {
                return Err(Error::definition(
                    src,
                    format!("`{}` is empty: a body needs at least one geom", f("geoms")),
                ));
            }
            for (j, g) in b.geoms.iter().enumerate() {
                positive(src, &format!("bodies[{i}].geoms[{j}].radius"), g.radius)?;
                if g.shape == GeomShape::Capsule
                    && g.fromto.is_none()
                    && (g.pos.is_none() || g.axisangle.is_none() || g.half_length.is_none())
                {
                    return Err(Error::definition(
                        src,
                        format!(
                            "bodies[{i}].geoms[{j}]: a capsule needs `fromto`, or `pos` + `axisangle` + `half_length`"
                        ),
                    ));
                }
            }
            if let Some(h) = &b.joint {
                if h.range[0] > h.range[1] {
                    return Err(Error::definition(
                        src,
                        format!("`{}` = {:?}: expected [low, high] with low ≤ high", f("joint.range"), h.range),
                    ));
                }
                if h.axis.iter().all(|&v| v == 0.0) {
                    return Err(Error::definition(src, format!("`{}` is the zero vector", f("joint.axis"))));
                }
                for (n, v) in [("stiffness", h.stiffness), ("damping", h.damping), ("armature", h.armature)] {
                    non_negative(src, &f(&format!("joint.{n}")), v)?;
                }
            }
        }
        let names: Vec<&str> = self.bodies.iter().filter_map(|b| b.joint.as_ref()).map(|h| h.name.as_str()).collect();
        if let Some(order) = &self.actuator_order {
            for n in order {
                if !names.contains(&n.as_str()) {
                    return Err(Error::definition(
                        src,
                        format!("`actuator_order` names {n:?}; the joints are {}", names.join(", ")),
                    ));
                }
            }
            if order.len() != names.len() {
                return Err(Error::definition(
                    src,
                    format!("`actuator_order` lists {} joints; there are {}", order.len(), names.len()),
                ));
            }
        }
        let n = names.len();
        if self.gait.amplitude.len() != n
            || self.gait.phase.len() != n
            || !(self.gait.offset.is_empty() || self.gait.offset.len() == n)
        {
            return Err(Error::definition(
                src,
                format!(
                    "`gait.amplitude`, `gait.phase` (and `gait.offset` if given) need one value per actuator ({n})"
                ),
            ));
        }
        Ok(())
    }
}
