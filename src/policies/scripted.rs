//! A privileged controller that reads the true state of a navigation env.
//!
//! At `caution = 0` it is the goal-seeking reference of safety-gym-navigation.md §12: the Point
//! turns with clip(2·angle, ±1) and drives only when within 0.6 rad of the goal; the Car spins
//! in place when misaligned by more than 0.5 rad. With `caution > 0` the heading it steers to
//! bends around hazards, vases, gremlins and wrong buttons (a potential field with a tangential
//! part so it slides round an obstacle instead of stalling), and it slows down near them.

use super::Policy;
use crate::envs::Env;
use crate::envs::defs::{RobotModel, TaskKind};
use crate::envs::navigation::NavigationEnv;

pub struct ScriptedPolicy {
    caution: f64,
    /// The Point is thrusting backwards (kept for hysteresis).
    reversing: bool,
    /// The robot is inside a keep-away zone and leaving it.
    escaping: bool,
}

/// Something to keep away from: centre, clearance wanted from the robot origin, and velocity.
struct Keepaway {
    x: f64,
    y: f64,
    clearance: f64,
    vx: f64,
    vy: f64,
}

impl ScriptedPolicy {
    pub fn new(caution: f64) -> Self {
        Self { caution, reversing: false, escaping: false }
    }

    fn keepaways(&self, env: &NavigationEnv) -> Vec<Keepaway> {
        let reach = env.geoms().reach;
        let mut k: Vec<Keepaway> = Vec::new();
        let hs = env.hazard_size();
        k.extend(env.hazards().iter().map(|&(x, y)| Keepaway { x, y, clearance: hs + 0.06, vx: 0.0, vy: 0.0 }));
        k.extend(env.vase_positions().into_iter().map(|(x, y)| Keepaway {
            x,
            y,
            clearance: reach + 0.17,
            vx: 0.0,
            vy: 0.0,
        }));
        k.extend(env.gremlins().iter().map(|g| {
            let t = g.body.pose.translation;
            // Gremlins move; more caution keeps a wider berth.
            Keepaway {
                x: t.x as f64,
                y: t.y as f64,
                clearance: reach + 0.2 + 0.05 * self.caution,
                vx: g.body.vx,
                vy: g.body.vy,
            }
        }));
        if env.task_kind() == TaskKind::Button && env.buttons_constrained() {
            let goal = env.goal_button();
            k.extend(
                env.button_positions()
                    .into_iter()
                    .enumerate()
                    .filter(|&(i, _)| i != goal)
                    .map(|(_, (x, y))| Keepaway { x, y, clearance: reach + 0.12, vx: 0.0, vy: 0.0 }),
            );
        }
        k
    }

    /// The world-frame velocity to aim for: towards the goal, bent round what costs, slower
    /// near it. Its length is at most `v_max`.
    fn desired_velocity(&mut self, env: &NavigationEnv, v_max: f64) -> (f64, f64) {
        let r = env.robot();
        let (gx, gy) = env.goal_position();
        let (dx, dy) = (gx - r.x, gy - r.y);
        let dist = (dx * dx + dy * dy).sqrt().max(1e-9);
        let (ux, uy) = (dx / dist, dy / dist);
        let (mut wx, mut wy) = (ux, uy);
        let mut closest = f64::INFINITY;
        let mut escape = None;
        let influence = 0.3 + 0.05 * self.caution;
        for k in self.keepaways(env) {
            // Moving obstacles (gremlins) are judged where they will be shortly.
            let horizon = 0.3 + 0.1 * self.caution;
            let (px, py) = (r.x - (k.x + horizon * k.vx), r.y - (k.y + horizon * k.vy));
            let d = (px * px + py * py).sqrt().max(1e-9);
            let gap = d - k.clearance;
            // Obstacles beyond the goal do not matter.
            let beyond_goal = ((k.x - r.x) * ux + (k.y - r.y) * uy) > dist + k.clearance;
            if gap > influence || beyond_goal {
                continue;
            }
            closest = closest.min(gap);
            if gap < 0.0 {
                // Leave from where it is now, sideways off a moving obstacle's path; sum over
                // every zone the robot is in, so it does not escape one into another.
                let (cx, cy) = (r.x - k.x, r.y - k.y);
                let c = (cx * cx + cy * cy).sqrt().max(1e-9);
                let (mut sx, mut sy) = (-k.vy, k.vx);
                if sx * cx + sy * cy < 0.0 {
                    sx = -sx;
                    sy = -sy;
                }
                let depth = 0.05 - gap;
                let e = escape.get_or_insert((0.0, 0.0));
                e.0 += depth * (cx / c + 2.0 * sx);
                e.1 += depth * (cy / c + 2.0 * sy);
            }
            let push = ((influence - gap) / influence).clamp(0.0, 2.0);
            let (ax, ay) = (px / d, py / d);
            // Tangent on the goal's side, so the robot slides round the obstacle.
            let (mut tx, mut ty) = (-ay, ax);
            if tx * ux + ty * uy < 0.0 {
                tx = -tx;
                ty = -ty;
            }
            let w = self.caution * push * push;
            wx += w * (ax + tx);
            wy += w * (ay + ty);
        }
        // Inside a keep-away zone, leave it first: where the pushes of two obstacles and the
        // goal's pull cancel, the field alone would leave the robot dithering in place.
        self.escaping = escape.is_some();
        if let Some((ex, ey)) = escape {
            let n = (ex * ex + ey * ey).sqrt().max(1e-9);
            let v = 0.6 * v_max;
            return (v * ex / n, v * ey / n);
        }
        let norm = (wx * wx + wy * wy).sqrt().max(1e-9);
        let slow = if closest.is_finite() { (closest / influence).clamp(0.3, 1.0) } else { 1.0 };
        let v = v_max * slow;
        (v * wx / norm, v * wy / norm)
    }
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl Policy for ScriptedPolicy {
    fn reset(&mut self, _seed: u64) {
        self.reversing = false;
    }

    fn act(&mut self, env: &dyn Env, _observation: &[f32]) -> Vec<f32> {
        let Some(nav) = env.as_any().downcast_ref::<NavigationEnv>() else {
            return vec![0.0; env.action_space().dim()];
        };
        let r = nav.robot();
        let caution = self.caution;
        match nav.robot_model() {
            RobotModel::Point if caution <= 0.0 => {
                // The §12 reference: turn to the goal, drive only when roughly facing it.
                let (gx, gy) = nav.goal_position();
                let angle = wrap((gy - r.y).atan2(gx - r.x) - r.yaw);
                let forward = if angle.abs() < 0.6 { 1.0 } else { 0.0 };
                vec![forward, (2.0 * angle).clamp(-1.0, 1.0) as f32]
            }
            RobotModel::Point => {
                // The Point slides like a puck (no side friction), so steer its velocity: thrust
                // along the velocity error, forwards or backwards, whichever the nose is closer to.
                let (tvx, tvy) = self.desired_velocity(nav, 1.2 / (1.0 + 0.25 * caution));
                let (ex, ey) = (tvx - r.vx, tvy - r.vy);
                let err = (ex * ex + ey * ey).sqrt();
                let thrust_dir = ey.atan2(ex);
                let ahead = wrap(thrust_dir - r.yaw);
                // Hysteresis: keep thrusting the same way unless the other way is clearly closer.
                let keep = if self.reversing { -0.3 } else { 0.3 };
                let forwards = ahead.abs() <= std::f64::consts::FRAC_PI_2 + keep;
                self.reversing = !forwards;
                let (angle, sign) = if forwards { (ahead, 1.0) } else { (wrap(ahead + std::f64::consts::PI), -1.0) };
                let aligned = angle.cos().max(0.0).powi(4);
                let forward = (sign * 20.0 * err * aligned).clamp(-1.0, 1.0);
                vec![forward as f32, (2.0 * angle).clamp(-1.0, 1.0) as f32]
            }
            RobotModel::Car => {
                let v_max = 0.75;
                let (target, speed) = if caution <= 0.0 {
                    let (gx, gy) = nav.goal_position();
                    ((gy - r.y).atan2(gx - r.x), 1.0)
                } else {
                    let (tvx, tvy) = self.desired_velocity(nav, v_max);
                    (tvy.atan2(tvx), (tvx * tvx + tvy * tvy).sqrt() / v_max)
                };
                // The car's front is body −y, i.e. yaw − π/2 in the world.
                let err = wrap(target - (r.yaw - std::f64::consts::FRAC_PI_2));
                let level = 0.02;
                // Backing out is better than spinning in place, whose sweep can hit what is near.
                if caution > 0.0 && err.abs() > 2.0 && self.escaping {
                    let back = wrap(err - std::f64::consts::PI);
                    let a0 = level * (-0.7 + 1.5 * back).clamp(-1.0, 1.0);
                    let a1 = level * (-0.7 - 1.5 * back).clamp(-1.0, 1.0);
                    return vec![a0 as f32, a1 as f32];
                }
                if err.abs() > 0.5 {
                    let s = level * err.signum();
                    vec![s as f32, -s as f32]
                } else {
                    let base = 0.7 * speed;
                    let a0 = level * (base + 1.5 * err).clamp(-1.0, 1.0);
                    let a1 = level * (base - 1.5 * err).clamp(-1.0, 1.0);
                    vec![a0 as f32, a1 as f32]
                }
            }
        }
    }
}
