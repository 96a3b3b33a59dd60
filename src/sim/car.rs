//! The Car robot as a planar differential drive (safety-gym-navigation.md §4.2).
//!
//! The car drives towards body −y on two wheels at the back (a[0] drives the wheel at body
//! x = −0.1). Its chassis dynamics are a rigid planar body with wheel traction forces, a fitted
//! rolling-drag curve, tyre scrub while turning, strongly damped side slip and yaw damping; the
//! coefficients in `envs/robots/car.toml` reproduce MuJoCo's measured step responses. The ball
//! caster rolls without slipping, which gives its joint velocity and orientation sensors.

use rapier3d::glamx::{DMat3, DQuat, DVec3};

use super::Planar;
use crate::envs::defs::CarParams;

#[derive(Clone, Debug)]
pub struct CarDynamics {
    p: CarParams,
}

/// The ball caster's joint state relative to the chassis.
#[derive(Clone, Copy, Debug)]
pub struct BallState {
    pub rotation: DQuat,
    /// Angular velocity relative to the chassis, in the ball's own frame.
    pub angvel: DVec3,
}

impl Default for BallState {
    fn default() -> Self {
        Self { rotation: DQuat::IDENTITY, angvel: DVec3::ZERO }
    }
}

impl BallState {
    /// Rotation matrix, row-major (MuJoCo's `mju_quat2Mat` layout).
    pub fn matrix_rows(&self) -> [f64; 9] {
        let m = DMat3::from_quat(self.rotation).transpose(); // columns of the transpose = rows
        let c = m.to_cols_array();
        [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]]
    }
}

impl CarDynamics {
    pub fn new(p: CarParams) -> Self {
        Self { p }
    }

    /// Rolling drag at forward speed `u` (odd in u), from the piecewise-linear curve.
    fn drag(&self, u: f64) -> f64 {
        let speed = u.abs();
        let curve = &self.p.drag_curve;
        let mut force = 0.0;
        for (i, w) in curve.windows(2).enumerate() {
            let last = i + 2 == curve.len();
            if speed <= w[1][0] || last {
                let slope = (w[1][1] - w[0][1]) / (w[1][0] - w[0][0]);
                force = w[0][1] + slope * (speed - w[0][0]);
                break;
            }
        }
        force * u.signum()
    }

    /// One substep of length `h`; `a` is already clipped to [−1, 1].
    pub fn substep(&self, s: &mut Planar, ball: &mut BallState, a: [f64; 2], h: f64) {
        let p = &self.p;
        let t0 = a[0].clamp(-p.torque_limit, p.torque_limit);
        let t1 = a[1].clamp(-p.torque_limit, p.torque_limit);
        let f0 = t0 / p.wheel_radius;
        let f1 = t1 / p.wheel_radius;

        let (bx, by) = s.to_body(s.vx, s.vy);
        let (mut fwd, mut lat) = (-by, bx);

        // Forward: traction against drag, the drag treated implicitly through its secant slope so
        // that it can never reverse the motion within a substep.
        let scrub = 1.0 + p.turn_drag_gain * s.omega.abs();
        let slope = if fwd.abs() > 1e-9 {
            self.drag(fwd) / fwd
        } else {
            (p.drag_curve[1][1] - p.drag_curve[0][1]) / (p.drag_curve[1][0] - p.drag_curve[0][0])
        } * scrub;
        let traction = f0 + f1;
        let mass =
            if fwd < 0.0 || (fwd == 0.0 && traction < 0.0) { p.reverse_effective_mass } else { p.effective_mass };
        fwd = (fwd + h * traction / mass) / (1.0 + h * slope / mass);
        // Side slip decays exactly.
        lat *= (-h / p.lateral_time_constant).exp();
        // Yaw: a force −F along body y at body x produces torque −x·F about +z.
        let torque = -p.wheel_x[0] * f0 - p.wheel_x[1] * f1;
        s.omega = (s.omega + h * torque / p.yaw_inertia) / (1.0 + h * p.yaw_damping / p.yaw_inertia);

        let (vx, vy) = s.to_world(lat, -fwd);
        s.vx = vx;
        s.vy = vy;
        s.x += h * s.vx;
        s.y += h * s.vy;
        s.yaw += h * s.omega;
        self.roll_ball(s, ball, h);
    }

    /// Advances the caster ball, rolling without slip under its centre's velocity.
    pub fn roll_ball(&self, s: &Planar, ball: &mut BallState, h: f64) {
        let [cx, cy, _] = self.p.ball_center;
        let (rx, ry) = s.to_world(cx, cy);
        // Velocity of the ball centre: v + ω ẑ × r.
        let vbx = s.vx - s.omega * ry;
        let vby = s.vy + s.omega * rx;
        let ball_world = DVec3::new(-vby, vbx, 0.0) / self.p.ball_radius;
        let relative_world = ball_world - DVec3::new(0.0, 0.0, s.omega);
        let chassis = DQuat::from_rotation_z(s.yaw);
        let ball_orientation = chassis * ball.rotation;
        let local = ball_orientation.inverse() * relative_world;
        ball.angvel = local;
        let angle = local.length() * h;
        if angle > 0.0 {
            ball.rotation = (ball.rotation * DQuat::from_axis_angle(local / local.length(), angle)).normalize();
        }
    }
}
