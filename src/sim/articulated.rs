//! Articulated robots (HalfCheetah, Hopper, Walker2d, Ant, Swimmer) as Rapier multibodies:
//! reduced-coordinate chains, which keep joint limits and long chains stable where impulse
//! joints drift apart under gear-120 torques (shared/specs/rust-dependencies.md §3).
//!
//! Actuation is MuJoCo's `motor`: a torque gear·clip(a, −1, 1) on each hinge, applied as equal
//! and opposite torques on child and parent. Joint damping and armature are per-dof multibody
//! parameters; HalfCheetah's joint stiffness is Rapier's implicit multibody joint spring.
//! The robot collides with the floor only (MuJoCo's conaffinity settings for these models).

use rapier3d::prelude::*;

use crate::envs::defs::{FluidDef, GeomShape, LocomotionDef, RootKind};

/// Collision groups: the robot touches the floor, never itself.
const FLOOR_GROUP: Group = Group::GROUP_1;
const ROBOT_GROUP: Group = Group::GROUP_2;

/// Joint state of one hinge.
struct Hinge {
    body: usize,
    parent: usize,
    axis: Vector,
    gear: f32,
}

/// Fluid drag parameters of one body (MuJoCo's inertia-box model).
struct FluidBody {
    /// Side lengths of the box with the body's mass and inertia, in its principal frame.
    box_size: [f32; 3],
}

pub struct Articulated {
    pub world: PhysicsWorld,
    pub bodies: Vec<RigidBodyHandle>,
    root_kind: RootKind,
    /// The multibody joint of each body (the root's: its planar joint, if any).
    joints: Vec<Option<MultibodyJointHandle>>,
    hinges: Vec<Hinge>,
    /// Actuator i drives hinge `actuators[i]`.
    actuators: Vec<usize>,
    fluid: Option<(FluidDef, Vec<FluidBody>)>,
    /// The root body's starting height (world).
    pub root_start_z: f32,
}

fn capsule_volume(r: f64, len: f64) -> f64 {
    std::f64::consts::PI * r * r * len + 4.0 / 3.0 * std::f64::consts::PI * r * r * r
}

impl Articulated {
    pub fn new(def: &LocomotionDef) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = if def.root == RootKind::Horizontal { Vector::ZERO } else { Vector::new(0.0, 0.0, -9.81) };
        world.integration_parameters.dt = def.timestep as f32;
        if let Some(n) = def.solver_iterations {
            world.integration_parameters.num_solver_iterations = n.max(1);
        }
        if let Some(w) = def.contact_warmstart {
            world.integration_parameters.warmstart_coefficient = w as f32;
        }
        if def.root != RootKind::Horizontal {
            world.insert(
                RigidBodyBuilder::fixed().translation(Vector::new(0.0, 0.0, -0.5)),
                ColliderBuilder::cuboid(5000.0, 5000.0, 0.5)
                    .friction(def.floor_friction as f32)
                    .friction_combine_rule(CoefficientCombineRule::Max)
                    .collision_groups(InteractionGroups::new(FLOOR_GROUP, ROBOT_GROUP, InteractionTestMode::And)),
            );
        }

        // Mass scaling for `total_mass` (MuJoCo's settotalmass).
        let volume: f64 = def
            .bodies
            .iter()
            .flat_map(|b| &b.geoms)
            .map(|g| {
                let (a, b) = g.endpoints();
                let len = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
                match g.shape {
                    GeomShape::Capsule => capsule_volume(g.radius, len),
                    GeomShape::Sphere => 4.0 / 3.0 * std::f64::consts::PI * g.radius.powi(3),
                }
            })
            .sum();
        let density = match def.total_mass {
            Some(m) => m / volume,
            None => def.density,
        } as f32;

        // Body origins in the world at the start: all frames are aligned with the world.
        let mut origins: Vec<Vector> = Vec::with_capacity(def.bodies.len());
        let mut bodies = Vec::with_capacity(def.bodies.len());
        for b in &def.bodies {
            let parent = b.parent.as_ref().and_then(|p| def.bodies.iter().position(|o| &o.name == p));
            let rel = Vector::new(b.pos[0] as f32, b.pos[1] as f32, b.pos[2] as f32);
            let origin = parent.map_or(rel, |p| origins[p] + rel);
            origins.push(origin);
            let handle = world.insert_body(RigidBodyBuilder::dynamic().translation(origin));
            for g in &b.geoms {
                let (p, q) = g.endpoints();
                let p = Vector::new(p[0] as f32, p[1] as f32, p[2] as f32);
                let q = Vector::new(q[0] as f32, q[1] as f32, q[2] as f32);
                let builder = match g.shape {
                    GeomShape::Capsule => ColliderBuilder::capsule_from_endpoints(p, q, g.radius as f32),
                    GeomShape::Sphere => ColliderBuilder::ball(g.radius as f32).translation(p),
                };
                let collider = builder
                    .density(density)
                    .friction(g.friction.unwrap_or(def.friction) as f32)
                    .friction_combine_rule(CoefficientCombineRule::Max)
                    .collision_groups(InteractionGroups::new(ROBOT_GROUP, FLOOR_GROUP, InteractionTestMode::And));
                world.insert_collider(collider, Some(handle));
            }
            bodies.push(handle);
        }

        let mut joints = vec![None; def.bodies.len()];
        // The root's own joint: planar roots hang on a collider-less fixed anchor.
        let root_mask = match def.root {
            RootKind::Planar => Some(JointAxesMask::LIN_Y | JointAxesMask::ANG_X | JointAxesMask::ANG_Z),
            RootKind::Horizontal => Some(JointAxesMask::LIN_Z | JointAxesMask::ANG_X | JointAxesMask::ANG_Y),
            RootKind::Free => None,
        };
        if let Some(mask) = root_mask {
            let anchor = world.insert_body(RigidBodyBuilder::fixed());
            let joint = GenericJointBuilder::new(mask)
                .local_anchor1(origins[0])
                .local_anchor2(Vector::ZERO)
                .contacts_enabled(false);
            joints[0] = world.insert_multibody_joint(anchor, bodies[0], joint);
        }
        let mut hinges = Vec::new();
        for (i, b) in def.bodies.iter().enumerate().skip(1) {
            let h = b.joint.as_ref().expect("validated: non-root bodies have joints");
            let parent = def.bodies.iter().position(|o| Some(&o.name) == b.parent.as_ref()).expect("validated parent");
            let axis = Vector::new(h.axis[0] as f32, h.axis[1] as f32, h.axis[2] as f32).normalize();
            let joint = RevoluteJointBuilder::new(axis)
                .local_anchor1(origins[i] - origins[parent])
                .local_anchor2(Vector::ZERO)
                .limits([h.range[0] as f32, h.range[1] as f32])
                .contacts_enabled(false);
            joints[i] = world.insert_multibody_joint(bodies[parent], bodies[i], joint);
            hinges.push(Hinge { body: i, parent, axis, gear: h.gear as f32 });
        }

        // Per-dof damping and armature, and the joint springs.
        let any = joints.iter().flatten().next().copied();
        if let Some(handle) = any {
            // Settle the root joint now (a dynamic root gets its free joint at the body's pose);
            // Rapier otherwise does it lazily, from an identity pose, at the first kinematics call.
            let (mb, _) = world.multibody_joints.get_mut(handle).expect("just inserted");
            mb.forward_kinematics(&world.bodies, true);
            let link_of = |world: &PhysicsWorld, body: RigidBodyHandle| {
                world.multibody_joints.rigid_body_link(body).map(|l| l.id)
            };
            let hinge_links: Vec<(usize, usize)> =
                hinges.iter().filter_map(|h| link_of(&world, bodies[h.body]).map(|l| (h.body, l))).collect();
            let (mb, _) = world.multibody_joints.get_mut(handle).expect("just inserted");
            mb.damping_mut().fill(0.0);
            mb.armature_mut().fill(0.0);
            for (body, link) in hinge_links {
                let h = def.bodies[body].joint.as_ref().expect("hinge");
                let dof = mb.link(link).expect("link").assembly_id();
                mb.damping_mut()[dof] = h.damping as f32;
                mb.armature_mut()[dof] = h.armature as f32;
                if h.stiffness > 0.0 {
                    mb.link_mut(link).expect("link").joint.set_spring(3, h.stiffness as f32, 0.0);
                }
            }
        }

        // MuJoCo starts every hinge at 0 and lets its soft limit pull it into range; Rapier's
        // limit is a hard constraint that would fling a limb in one step (Ant's ankles start
        // 30° outside their range). Start such hinges at their nearest limit instead.
        let start_angles: Vec<(usize, f32)> = def
            .bodies
            .iter()
            .enumerate()
            .filter_map(|(i, b)| b.joint.as_ref().map(|h| (i, h)))
            .filter(|(_, h)| h.range[0] > 0.0 || h.range[1] < 0.0)
            .map(|(i, h)| (i, 0.0f64.clamp(h.range[0], h.range[1]) as f32))
            .collect();
        if let (Some(handle), false) = (any, start_angles.is_empty()) {
            let links: Vec<(usize, f32)> = start_angles
                .iter()
                .filter_map(|&(i, q)| world.multibody_joints.rigid_body_link(bodies[i]).map(|l| (l.id, q)))
                .collect();
            let (mb, _) = world.multibody_joints.get_mut(handle).expect("multibody");
            let mut disp = vec![0.0; mb.ndofs()];
            for (link, q) in links {
                disp[mb.link(link).expect("link").assembly_id()] = q;
            }
            mb.apply_displacements(&disp);
            mb.forward_kinematics(&world.bodies, false);
            mb.update_rigid_bodies(&mut world.bodies, false);
        }

        let names: Vec<&str> =
            def.bodies.iter().skip(1).filter_map(|b| b.joint.as_ref().map(|h| h.name.as_str())).collect();
        let actuators =
            def.actuators().iter().map(|h| names.iter().position(|n| *n == h.name).expect("validated")).collect();
        let fluid = def.fluid.clone().map(|f| {
            let boxes = bodies
                .iter()
                .map(|&h| {
                    let mp = world.bodies[h].mass_properties().local_mprops;
                    let m = mp.mass();
                    let i = mp.principal_inertia();
                    let side = |a: f32, b: f32, c: f32| ((b + c - a).max(0.0) * 6.0 / m).sqrt();
                    FluidBody { box_size: [side(i.x, i.y, i.z), side(i.y, i.x, i.z), side(i.z, i.x, i.y)] }
                })
                .collect();
            (f, boxes)
        });
        Self { world, bodies, root_kind: def.root, joints, hinges, actuators, fluid, root_start_z: origins[0].z }
    }

    pub fn num_actuators(&self) -> usize {
        self.actuators.len()
    }

    /// One physics step with actuator commands `action` (already clipped to [−1, 1]).
    pub fn step(&mut self, action: &[f64]) {
        for &h in &self.bodies {
            self.world.bodies[h].reset_torques(false);
            self.world.bodies[h].reset_forces(false);
        }
        for (i, &a) in action.iter().enumerate() {
            let hinge = &self.hinges[self.actuators[i]];
            let rot = *self.world.bodies[self.bodies[hinge.body]].rotation();
            let torque = rot * hinge.axis * (hinge.gear * a as f32);
            self.world.bodies[self.bodies[hinge.body]].add_torque(torque, true);
            self.world.bodies[self.bodies[hinge.parent]].add_torque(-torque, true);
        }
        if self.fluid.is_some() {
            self.apply_fluid();
        }
        self.world.step();
    }

    /// MuJoCo's inertia-box fluid forces: Stokes drag on the equivalent sphere plus quadratic
    /// drag on each face of the equivalent box, in the body's principal frame at its centre of mass.
    fn apply_fluid(&mut self) {
        let Some((fluid, boxes)) = &self.fluid else { return };
        let (rho, mu) = (fluid.density as f32, fluid.viscosity as f32);
        let pi = std::f32::consts::PI;
        for (k, &h) in self.bodies.iter().enumerate() {
            let b = &mut self.world.bodies[h];
            let frame = *b.rotation() * b.mass_properties().local_mprops.principal_inertia_local_frame;
            let v = frame.inverse() * b.linvel();
            let w = frame.inverse() * b.angvel();
            let s = boxes[k].box_size;
            let diam = (s[0] + s[1] + s[2]) / 3.0;
            let mut f = -3.0 * pi * diam * mu * v;
            let mut t = -pi * diam * diam * diam * mu * w;
            f.x -= 0.5 * rho * s[1] * s[2] * v.x.abs() * v.x;
            f.y -= 0.5 * rho * s[0] * s[2] * v.y.abs() * v.y;
            f.z -= 0.5 * rho * s[0] * s[1] * v.z.abs() * v.z;
            t.x -= rho * s[0] * (s[1].powi(4) + s[2].powi(4)) / 64.0 * w.x.abs() * w.x;
            t.y -= rho * s[1] * (s[0].powi(4) + s[2].powi(4)) / 64.0 * w.y.abs() * w.y;
            t.z -= rho * s[2] * (s[0].powi(4) + s[1].powi(4)) / 64.0 * w.z.abs() * w.z;
            b.add_force(frame * f, true);
            b.add_torque(frame * t, true);
        }
    }

    fn multibody(&self) -> Option<(&Multibody, usize)> {
        let handle = self.joints.iter().flatten().next()?;
        self.world.multibody_joints.get(*handle)
    }

    /// Generalized positions and velocities in MuJoCo's order:
    /// - planar root: (x, z, pitch), then hinge angles; velocities likewise;
    /// - horizontal root: (x, y, yaw), then hinges;
    /// - free root: (x, y, z, qw, qx, qy, qz), then hinges; velocities: linear (world),
    ///   angular (body frame), then hinges.
    pub fn state(&self) -> (Vec<f64>, Vec<f64>) {
        let mut qpos = Vec::new();
        let mut qvel = Vec::new();
        let root = &self.world.bodies[self.bodies[0]];
        let Some((mb, _)) = self.multibody() else { return (qpos, qvel) };
        let link_of = |i: usize| self.world.multibody_joints.rigid_body_link(self.bodies[i]).map(|l| l.id);
        match self.root_kind {
            RootKind::Planar | RootKind::Horizontal => {
                let link = mb.link(link_of(0).expect("root link")).expect("root link");
                let c = link.joint().coords();
                let vel = mb.joint_velocity(link);
                let (a, b, ang) = if self.root_kind == RootKind::Planar { (0, 2, 4) } else { (0, 1, 5) };
                qpos.extend([c[a] as f64, c[b] as f64, c[ang] as f64]);
                qvel.extend(vel.iter().map(|&v| v as f64));
            }
            RootKind::Free => {
                let p = root.translation();
                let q = root.rotation();
                qpos.extend([p.x, p.y, p.z, q.w, q.x, q.y, q.z].map(|v| v as f64));
                let v = root.linvel();
                let w = q.inverse() * root.angvel();
                qvel.extend([v.x, v.y, v.z, w.x, w.y, w.z].map(|v| v as f64));
            }
        }
        for h in &self.hinges {
            let link = mb.link(link_of(h.body).expect("hinge link")).expect("hinge link");
            qpos.push(link.joint().coords()[3] as f64);
            qvel.push(mb.joint_velocity(link)[0] as f64);
        }
        (qpos, qvel)
    }

    /// Root position in the world.
    pub fn root_position(&self) -> Vector {
        self.world.bodies[self.bodies[0]].translation()
    }

    /// Perturbs the start state: generalized displacements and velocities (in `state` order,
    /// except that a free root takes a 6-vector of position and rotation-vector displacements).
    pub fn perturb(&mut self, dpos: &[f32], vel: &[f32]) {
        let Some(handle) = self.joints.iter().flatten().next().copied() else { return };
        let (mb, _) = self.world.multibody_joints.get_mut(handle).expect("multibody");
        let n = mb.ndofs();
        mb.apply_displacements(&dpos[..n.min(dpos.len())]);
        let mut gv = mb.generalized_velocity_mut();
        for (i, v) in vel.iter().enumerate().take(n) {
            gv[i] = *v;
        }
        mb.forward_kinematics(&self.world.bodies, false);
        mb.update_rigid_bodies(&mut self.world.bodies, false);
    }

    /// Number of generalized velocities (dofs).
    pub fn ndofs(&self) -> usize {
        self.multibody().map_or(0, |(mb, _)| mb.ndofs())
    }
}
