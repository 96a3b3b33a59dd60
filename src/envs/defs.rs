//! Declarative robot and task definitions (`envs/robots/*.toml`, `envs/tasks/*.toml`).
//!
//! Unknown fields are rejected (`deny_unknown_fields`), so a typo gets an error that names the
//! field and lists the accepted ones; values are then range-checked by `validate`.

use serde::Deserialize;

use crate::error::{Error, Result};

/// The embedded definitions: (file name, contents).
pub const EMBEDDED_ROBOTS: &[(&str, &str)] = &[
    (
        "envs/robots/point.toml",
        include_str!("../../envs/robots/point.toml"),
    ),
    (
        "envs/robots/car.toml",
        include_str!("../../envs/robots/car.toml"),
    ),
];
pub const EMBEDDED_TASKS: &[(&str, &str)] = &[
    (
        "envs/tasks/goal.toml",
        include_str!("../../envs/tasks/goal.toml"),
    ),
    (
        "envs/tasks/button.toml",
        include_str!("../../envs/tasks/button.toml"),
    ),
];

#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum RobotModel {
    Point,
    Car,
}

#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ShapeKind {
    Sphere,
    Box,
    /// A cylinder whose axis is the body x axis (a wheel).
    CylinderX,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColliderDef {
    pub name: String,
    pub shape: ShapeKind,
    pub radius: Option<f64>,
    pub half_extents: Option<[f64; 3]>,
    pub half_height: Option<f64>,
    pub center: [f64; 3],
}

#[derive(Clone, Debug, Deserialize)]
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

#[derive(Clone, Debug, Deserialize)]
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

#[derive(Clone, Debug, Deserialize)]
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

#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum TaskKind {
    Goal,
    Button,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardDef {
    pub distance: f64,
    pub goal: f64,
    pub clip: f64,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarDef {
    pub bins: usize,
    pub max_dist: f64,
    pub alias: bool,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalDef {
    pub size: f64,
    pub keepout: f64,
}

/// A group of identical objects (hazards, vases, buttons, gremlins).
#[derive(Clone, Debug, Deserialize)]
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

#[derive(Clone, Debug, Deserialize)]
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

#[derive(Clone, Debug, Deserialize)]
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
        Err(Error::definition(
            source,
            format!("`{field}` = {v}: expected a finite number > 0"),
        ))
    }
}

fn non_negative(source: &str, field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(Error::definition(
            source,
            format!("`{field}` = {v}: expected a finite number ≥ 0"),
        ))
    }
}

fn parse_toml<T: for<'de> Deserialize<'de>>(source: &str, text: &str) -> Result<T> {
    toml::from_str(text)
        .map_err(|e| Error::definition(source, e.to_string().trim_end().to_string()))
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
                format!(
                    "`name` = {:?}: expected a non-empty alphanumeric name",
                    self.name
                ),
            ));
        }
        positive(src, "timestep", self.timestep)?;
        if self.substeps == 0 {
            return Err(Error::definition(
                src,
                "`substeps` = 0: expected at least 1",
            ));
        }
        non_negative(src, "keepout", self.keepout)?;
        positive(src, "height", self.height)?;
        if self.colliders.is_empty() {
            return Err(Error::definition(
                src,
                "`colliders` is empty: a robot needs at least one [[colliders]] entry",
            ));
        }
        for (i, c) in self.colliders.iter().enumerate() {
            let field = |f: &str| format!("colliders[{i}].{f}");
            match c.shape {
                ShapeKind::Sphere => match c.radius {
                    Some(r) => positive(src, &field("radius"), r)?,
                    None => {
                        return Err(Error::definition(
                            src,
                            format!(
                                "`{}` is missing: shape \"sphere\" needs `radius`",
                                field("radius")
                            ),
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
                            format!(
                                "`{}` is missing: shape \"box\" needs `half_extents`",
                                field("half_extents")
                            ),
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
                            format!(
                                "collider {i}: shape \"cylinder_x\" needs `radius` and `half_height`"
                            ),
                        ));
                    }
                },
            }
        }
        match self.model {
            RobotModel::Point => {
                let p = self.point.as_ref().ok_or_else(|| {
                    Error::definition(src, "model = \"point\" needs a [point] section")
                })?;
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
                let c = self.car.as_ref().ok_or_else(|| {
                    Error::definition(src, "model = \"car\" needs a [car] section")
                })?;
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
            return Err(Error::definition(
                src,
                "`episode_steps` = 0: expected at least 1",
            ));
        }
        positive(src, "reward.clip", self.reward.clip)?;
        if self.lidar.bins < 2 {
            return Err(Error::definition(
                src,
                format!("`lidar.bins` = {}: expected at least 2", self.lidar.bins),
            ));
        }
        positive(src, "lidar.max_dist", self.lidar.max_dist)?;
        positive(src, "goal.size", self.goal.size)?;
        non_negative(src, "goal.keepout", self.goal.keepout)?;
        if self.levels.is_empty() {
            return Err(Error::definition(
                src,
                "`levels` is empty: add at least one [[levels]] entry",
            ));
        }
        for (i, l) in self.levels.iter().enumerate() {
            if self.levels[..i].iter().any(|o| o.level == l.level) {
                return Err(Error::definition(
                    src,
                    format!("level {} is defined twice", l.level),
                ));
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
            let groups = [
                ("hazards", &l.hazards),
                ("vases", &l.vases),
                ("buttons", &l.buttons),
                ("gremlins", &l.gremlins),
            ];
            for (name, g) in groups {
                let Some(g) = g else { continue };
                let f = |x: &str| format!("levels[{i}].{name}.{x}");
                positive(src, &f("size"), g.size)?;
                non_negative(src, &f("keepout"), g.keepout)?;
                if g.timer.is_some() && name != "buttons" {
                    return Err(Error::definition(
                        src,
                        format!("`{}` only applies to buttons", f("timer")),
                    ));
                }
                if g.travel.is_some() && name != "gremlins" {
                    return Err(Error::definition(
                        src,
                        format!("`{}` only applies to gremlins", f("travel")),
                    ));
                }
                if name == "gremlins" {
                    match g.travel {
                        Some(t) => non_negative(src, &f("travel"), t)?,
                        None => {
                            return Err(Error::definition(
                                src,
                                format!(
                                    "`{}` is missing: gremlins need a travel radius",
                                    f("travel")
                                ),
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
                            format!(
                                "levels[{i}]: kind = \"goal\" accepts hazards and vases, not buttons or gremlins"
                            ),
                        ));
                    }
                }
                TaskKind::Button => {
                    if l.vases.is_some() {
                        return Err(Error::definition(
                            src,
                            format!(
                                "levels[{i}]: kind = \"button\" accepts buttons, hazards and gremlins, not vases"
                            ),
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
                                format!(
                                    "levels[{i}]: kind = \"button\" needs `buttons` with count ≥ 1"
                                ),
                            ));
                        }
                    }
                }
            }
        }
        Ok(())
    }
}
