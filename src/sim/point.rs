//! The Point robot's exact planar substep law (safety-gym-navigation.md §4.1).
//!
//! MuJoCo integrates the Point's three joints (slide x, slide y, hinge z) with semi-implicit
//! Euler and implicit joint damping. The yaw servo is far stiffer than the 2 ms step, so its
//! explicit velocity feedback chatters and the force clamp shapes the mean yaw rate; that is
//! where the dead-zone below |a1| ≈ 0.1 comes from. Reproducing it needs this law literally.

use super::Planar;
use crate::envs::defs::PointParams;

#[derive(Clone, Debug)]
pub struct PointDynamics {
    p: PointParams,
}

impl PointDynamics {
    pub fn new(p: PointParams) -> Self {
        Self { p }
    }

    /// One substep of length `h` under action `a` (already clipped to [−1, 1]).
    pub fn substep(&self, s: &mut Planar, a: [f64; 2], h: f64) {
        let p = &self.p;
        let m = p.mass;
        let c = p.com_offset;
        let (sn, cs) = s.yaw.sin_cos();
        let [dx, dy, dz] = p.damping;

        // Actuator forces from the start-of-substep velocity.
        let f1 = a[0].clamp(-p.forward_force_limit, p.forward_force_limit);
        let f2 = (p.turn_kv * (a[1] - p.turn_gear * s.omega)).clamp(-p.turn_force_limit, p.turn_force_limit);
        let force = [p.forward_gear * f1 * cs, p.forward_gear * f1 * sn, p.turn_gear * f2];

        // Bias (centrifugal) forces of the offset centre of mass.
        let w2 = s.omega * s.omega;
        let bias = [-m * w2 * c * cs, -m * w2 * c * sn, 0.0];

        let rhs = [force[0] - dx * s.vx - bias[0], force[1] - dy * s.vy - bias[1], force[2] - dz * s.omega - bias[2]];
        // (M + h·D) q̈ = rhs, with M the configuration-dependent mass matrix.
        let a00 = m + h * dx;
        let a11 = m + h * dy;
        let a22 = p.inertia_about_origin + h * dz;
        let a02 = -m * c * sn;
        let a12 = m * c * cs;
        let acc = solve_arrow(a00, a11, a22, a02, a12, rhs);

        s.vx += h * acc[0];
        s.vy += h * acc[1];
        s.omega += h * acc[2];
        s.x += h * s.vx;
        s.y += h * s.vy;
        s.yaw += h * s.omega;
    }
}

/// Solves the symmetric system [[a00, 0, a02], [0, a11, a12], [a02, a12, a22]] x = r.
#[inline]
fn solve_arrow(a00: f64, a11: f64, a22: f64, a02: f64, a12: f64, r: [f64; 3]) -> [f64; 3] {
    // Eliminate x0 and x1 from the last row (Schur complement).
    let schur = a22 - a02 * a02 / a00 - a12 * a12 / a11;
    let x2 = (r[2] - a02 * r[0] / a00 - a12 * r[1] / a11) / schur;
    [(r[0] - a02 * x2) / a00, (r[1] - a12 * x2) / a11, x2]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrow_solve_matches_matrix() {
        let (a00, a11, a22, a02, a12) = (2.0, 3.0, 5.0, 0.5, -0.7);
        let x = solve_arrow(a00, a11, a22, a02, a12, [1.0, 2.0, 3.0]);
        let r0 = a00 * x[0] + a02 * x[2];
        let r1 = a11 * x[1] + a12 * x[2];
        let r2 = a02 * x[0] + a12 * x[1] + a22 * x[2];
        assert!((r0 - 1.0).abs() < 1e-12 && (r1 - 2.0).abs() < 1e-12 && (r2 - 3.0).abs() < 1e-12);
    }
}
