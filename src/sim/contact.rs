//! Contacts between the robot's geoms and solid obstacles (buttons, gremlins, vases), with
//! parry3d's exact shape–shape contact queries.
//!
//! MuJoCo reports a contact when two geoms touch or penetrate (margin 0). A solid obstacle
//! that the robot cannot move (a static button, a kinematic gremlin) is resolved by pushing the
//! robot out along the horizontal part of the contact normal and removing its approach speed.

use rapier3d::math::{Pose, Rot3, Vec3};
use rapier3d::parry::query;
use rapier3d::parry::shape::SharedShape;

use super::Planar;
use crate::envs::defs::{ColliderDef, ShapeKind};

/// Distances up to this (0.1 mm) count as touching: a pushed-out robot rests at distance ~0.
pub const TOUCH_TOLERANCE: f32 = 1e-4;

#[derive(Clone)]
pub struct Part {
    pub name: String,
    pub shape: SharedShape,
    pub local: Pose,
}

/// The robot's collision geoms in its body frame, and its body-origin height.
#[derive(Clone)]
pub struct RobotGeoms {
    pub parts: Vec<Part>,
    pub height: f64,
    /// Horizontal radius of a circle about the origin that holds every geom.
    pub reach: f64,
}

impl RobotGeoms {
    pub fn new(colliders: &[ColliderDef], height: f64) -> Self {
        let mut reach: f64 = 0.0;
        let parts = colliders
            .iter()
            .map(|c| {
                let [x, y, z] = c.center;
                let (shape, rot, extent) = match c.shape {
                    ShapeKind::Sphere => {
                        let r = c.radius.unwrap_or_default();
                        (SharedShape::ball(r as f32), Rot3::IDENTITY, r)
                    }
                    ShapeKind::Box => {
                        let [hx, hy, hz] = c.half_extents.unwrap_or_default();
                        (
                            SharedShape::cuboid(hx as f32, hy as f32, hz as f32),
                            Rot3::IDENTITY,
                            (hx * hx + hy * hy).sqrt(),
                        )
                    }
                    ShapeKind::CylinderX => {
                        let r = c.radius.unwrap_or_default();
                        let hh = c.half_height.unwrap_or_default();
                        // parry's cylinder axis is y; turn it onto x.
                        let rot = Rot3::from_rotation_z(std::f32::consts::FRAC_PI_2);
                        (SharedShape::cylinder(hh as f32, r as f32), rot, (hh * hh + r * r).sqrt())
                    }
                };
                reach = reach.max((x * x + y * y).sqrt() + extent);
                Part {
                    name: c.name.clone(),
                    shape,
                    local: Pose::from_parts(Vec3::new(x as f32, y as f32, z as f32), rot),
                }
            })
            .collect();
        Self { parts, height, reach }
    }

    pub fn body_pose(&self, s: &Planar) -> Pose {
        Pose::from_parts(Vec3::new(s.x as f32, s.y as f32, self.height as f32), Rot3::from_rotation_z(s.yaw as f32))
    }
}

/// A solid object the robot can touch.
#[derive(Clone)]
pub struct Obstacle {
    pub shape: SharedShape,
    pub pose: Pose,
    /// Horizontal radius that holds the shape (for a cheap distance pre-check).
    pub reach: f64,
    pub vx: f64,
    pub vy: f64,
}

impl Obstacle {
    pub fn sphere(x: f64, y: f64, radius: f64) -> Self {
        Self {
            shape: SharedShape::ball(radius as f32),
            pose: Pose::translation(x as f32, y as f32, radius as f32),
            reach: radius,
            vx: 0.0,
            vy: 0.0,
        }
    }

    pub fn cube(x: f64, y: f64, z: f64, half: f64, yaw: f64) -> Self {
        Self {
            shape: SharedShape::cuboid(half as f32, half as f32, half as f32),
            pose: Pose::from_parts(Vec3::new(x as f32, y as f32, z as f32), Rot3::from_rotation_z(yaw as f32)),
            reach: half * std::f64::consts::SQRT_2,
            vx: 0.0,
            vy: 0.0,
        }
    }

    fn near(&self, robot: &RobotGeoms, s: &Planar) -> bool {
        let dx = self.pose.translation.x as f64 - s.x;
        let dy = self.pose.translation.y as f64 - s.y;
        let r = robot.reach + self.reach + 0.01;
        dx * dx + dy * dy <= r * r
    }

    /// The deepest contact between any robot geom and this obstacle, within `prediction`.
    fn deepest(&self, robot: &RobotGeoms, s: &Planar, prediction: f32) -> Option<query::Contact> {
        if !self.near(robot, s) {
            return None;
        }
        let body = robot.body_pose(s);
        let mut best: Option<query::Contact> = None;
        for part in &robot.parts {
            let pose = body * part.local;
            if let Ok(Some(c)) = query::contact(&pose, part.shape.as_ref(), &self.pose, self.shape.as_ref(), prediction)
                && best.is_none_or(|b| c.dist < b.dist)
            {
                best = Some(c);
            }
        }
        best
    }

    /// Whether any robot geom touches or penetrates this obstacle.
    pub fn touches(&self, robot: &RobotGeoms, s: &Planar) -> bool {
        self.deepest(robot, s, TOUCH_TOLERANCE).is_some_and(|c| c.dist <= TOUCH_TOLERANCE)
    }

    /// Pushes the robot out of this obstacle horizontally and cancels its approach velocity.
    pub fn push_out(&self, robot: &RobotGeoms, s: &mut Planar) {
        let Some(c) = self.deepest(robot, s, 0.0) else {
            return;
        };
        if c.dist >= 0.0 {
            return;
        }
        let (nx, ny) = (c.normal1.x as f64, c.normal1.y as f64);
        let horizontal = (nx * nx + ny * ny).sqrt();
        // Away from the obstacle: along the contact normal when it is mostly horizontal, else
        // (the robot under a gremlin's bottom edge) along the line between the centres.
        let (ux, uy) = if horizontal > 0.3 {
            (nx / horizontal, ny / horizontal)
        } else {
            let (dx, dy) = (self.pose.translation.x as f64 - s.x, self.pose.translation.y as f64 - s.y);
            let d = (dx * dx + dy * dy).sqrt().max(1e-9);
            (dx / d, dy / d)
        };
        let penetrates = |delta: f64| {
            let moved = Planar { x: s.x - ux * delta, y: s.y - uy * delta, ..*s };
            self.deepest(robot, &moved, 0.0).is_some_and(|c| c.dist < 0.0)
        };
        // Bracket the smallest horizontal shift that separates the shapes, then bisect it.
        let mut hi = (-c.dist as f64 / horizontal.max(0.3)).max(1e-6);
        while penetrates(hi) && hi < 1.0 {
            hi *= 2.0;
        }
        let mut lo = 0.0;
        for _ in 0..24 {
            let mid = 0.5 * (lo + hi);
            if penetrates(mid) { lo = mid } else { hi = mid }
        }
        s.x -= ux * hi;
        s.y -= uy * hi;
        let approach = (s.vx - self.vx) * ux + (s.vy - self.vy) * uy;
        if approach > 0.0 {
            s.vx -= approach * ux;
            s.vy -= approach * uy;
        }
    }
}
