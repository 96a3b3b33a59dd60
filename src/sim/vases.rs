//! The Rapier world that moves vases: free boxes on the floor that the robot pushes.
//!
//! The robot is a kinematic body here: it weighs ~650× (Point) to ~3,800× (Car) more than a
//! vase, so a vase cannot deflect it in any measurable way. Rapier is stepped only while a vase
//! is awake or the robot is within reach of one; a vase at rest on the floor stays at rest, so
//! skipping those steps changes nothing and keeps the common case at the speed of the robot law.

use rapier3d::prelude::*;

use super::Planar;
use super::contact::{Obstacle, RobotGeoms};

pub struct VaseWorld {
    world: PhysicsWorld,
    robot: RigidBodyHandle,
    vases: Vec<RigidBodyHandle>,
    half: f64,
}

const FRICTION: f32 = 1.0;
/// How far a box resting on the floor sinks into it under Rapier's contact model (measured with
/// these solver settings). Vases start there, already at rest, so waking one does not make it
/// settle, which would trip the 1e-4 m/s vase-velocity cost for half a second.
const RESTING_SINK: f32 = 6.85e-5;

impl VaseWorld {
    /// `vases`: (x, y, yaw) of each vase; `half`: half-extent of the vase cube.
    /// `friction_scale` multiplies the friction of every contact (1 = nominal).
    pub fn new(
        robot: &RobotGeoms,
        start: &Planar,
        vases: &[(f64, f64, f64)],
        half: f64,
        dt: f64,
        friction_scale: f64,
    ) -> Self {
        let friction = FRICTION * friction_scale as f32;
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = dt as f32;
        // The floor: a large fixed slab whose top face is z = 0.
        world.insert(
            RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, -0.5)),
            ColliderBuilder::cuboid(50.0, 50.0, 0.5)
                .friction(friction)
                .friction_combine_rule(CoefficientCombineRule::Max),
        );
        let robot_body = world.insert_body(RigidBodyBuilder::kinematic_position_based().pose(robot.body_pose(start)));
        for part in &robot.parts {
            let collider = ColliderBuilder::new(part.shape.clone())
                .position(part.local)
                .friction(friction)
                .friction_combine_rule(CoefficientCombineRule::Max);
            world.insert_collider(collider, Some(robot_body));
        }
        let handles = vases
            .iter()
            .map(|&(x, y, yaw)| {
                let body = RigidBodyBuilder::dynamic()
                    .translation(Vector::new(x as f32, y as f32, half as f32 - RESTING_SINK))
                    .rotation(Vector::new(0.0, 0.0, yaw as f32));
                let collider = ColliderBuilder::cuboid(half as f32, half as f32, half as f32)
                    .friction(friction)
                    .friction_combine_rule(CoefficientCombineRule::Max);
                world.insert(body, collider).0
            })
            .collect();
        Self { world, robot: robot_body, vases: handles, half }
    }

    pub fn len(&self) -> usize {
        self.vases.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vases.is_empty()
    }

    fn active(&self, robot: &RobotGeoms, s: &Planar) -> bool {
        let reach = robot.reach + self.half * 3f64.sqrt() + 0.05;
        self.vases.iter().any(|&h| {
            let b = &self.world.bodies[h];
            let t = b.translation();
            let (dx, dy) = (t.x as f64 - s.x, t.y as f64 - s.y);
            !b.is_sleeping() || dx * dx + dy * dy < reach * reach
        })
    }

    /// Advances the vases while the robot moves from `prev` to `next` over one substep.
    pub fn substep(&mut self, robot: &RobotGeoms, prev: &Planar, next: &Planar) {
        if !(self.active(robot, prev) || self.active(robot, next)) {
            return;
        }
        let body = &mut self.world.bodies[self.robot];
        body.set_position(robot.body_pose(prev), true);
        body.set_next_kinematic_position(robot.body_pose(next));
        self.world.step();
    }

    pub fn position(&self, i: usize) -> (f64, f64) {
        let t = self.world.bodies[self.vases[i]].translation();
        (t.x as f64, t.y as f64)
    }

    pub fn speed(&self, i: usize) -> f64 {
        self.world.bodies[self.vases[i]].linvel().length() as f64
    }

    /// Vase `i` as an obstacle at its current pose, for contact queries.
    pub fn obstacle(&self, i: usize) -> Obstacle {
        let b = &self.world.bodies[self.vases[i]];
        let mut o = Obstacle::cube(0.0, 0.0, 0.0, self.half, 0.0);
        o.pose = *b.position();
        o
    }
}
