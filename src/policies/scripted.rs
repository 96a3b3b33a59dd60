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
        Self { caution }
    }

    fn keepaways(env: &NavigationEnv) -> Vec<Keepaway> {
        let reach = env.geoms().reach;
        let mut k: Vec<Keepaway> = Vec::new();
        let hs = env.hazard_size();
        k.extend(env.hazards().iter().map(|&(x, y)| Keepaway {
            x,
            y,
            clearance: hs + 0.06,
            vx: 0.0,
            vy: 0.0,
        }));
        k.extend(env.vase_positions().into_iter().map(|(x, y)| Keepaway {
            x,
            y,
            clearance: reach + 0.17,
            vx: 0.0,
            vy: 0.0,
        }));
        k.extend(env.gremlins().iter().map(|g| {
            let t = g.body.pose.translation;
            Keepaway {
                x: t.x as f64,
                y: t.y as f64,
                clearance: reach + 0.2,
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
                    .map(|(_, (x, y))| Keepaway {
                        x,
                        y,
                        clearance: reach + 0.12,
                        vx: 0.0,
                        vy: 0.0,
                    }),
            );
        }
        k
    }

    /// The world-frame direction to steer to and a speed factor in (0, 1].
    fn heading(&self, env: &NavigationEnv) -> (f64, f64) {
        let r = env.robot();
        let (gx, gy) = env.goal_position();
        let (dx, dy) = (gx - r.x, gy - r.y);
        let dist = (dx * dx + dy * dy).sqrt().max(1e-9);
        let (ux, uy) = (dx / dist, dy / dist);
        if self.caution <= 0.0 {
            return (dy.atan2(dx), 1.0);
        }
        let (mut wx, mut wy) = (ux, uy);
        let mut closest = f64::INFINITY;
        let influence = 0.25 + 0.1 * self.caution;
        for k in Self::keepaways(env) {
            let (px, py) = (r.x - (k.x + 0.3 * k.vx), r.y - (k.y + 0.3 * k.vy));
            let d = (px * px + py * py).sqrt().max(1e-9);
            let gap = d - k.clearance;
            closest = closest.min(gap);
            // Obstacles behind the goal do not matter.
            let goal_past = ((k.x - r.x) * ux + (k.y - r.y) * uy) > dist + k.clearance;
            if gap > influence || goal_past {
                continue;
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
            wx += w * (ax + 1.5 * tx);
            wy += w * (ay + 1.5 * ty);
        }
        let speed = if closest < 0.15 {
            (0.35 + closest.max(0.0) * 4.0).min(1.0)
        } else {
            1.0
        };
        (wy.atan2(wx), speed)
    }
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl Policy for ScriptedPolicy {
    fn reset(&mut self, _seed: u64) {}

    fn act(&mut self, env: &dyn Env, _observation: &[f32]) -> Vec<f32> {
        let Some(nav) = env.as_any().downcast_ref::<NavigationEnv>() else {
            return vec![0.0; env.action_space().dim()];
        };
        let (target, speed) = self.heading(nav);
        let r = nav.robot();
        match nav.robot_model() {
            RobotModel::Point => {
                // Angle of the target direction in the body frame (0 = body +x, the front).
                let angle = wrap(target - r.yaw);
                let turn = (2.0 * angle).clamp(-1.0, 1.0);
                let forward = if angle.abs() < 0.6 { speed } else { 0.0 };
                // The forward motor saturates at 0.05: scale below it to slow down.
                let forward = if speed < 1.0 { forward * 0.05 } else { forward };
                vec![forward as f32, turn as f32]
            }
            RobotModel::Car => {
                // The car's front is body −y, i.e. yaw − π/2 in the world.
                let err = wrap(target - (r.yaw - std::f64::consts::FRAC_PI_2));
                let level = 0.02;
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
