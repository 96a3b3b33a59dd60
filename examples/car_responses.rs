//! The navigation robots' responses and random-action wander, as JSON lines, for
//! `benches/car_fidelity.py` to set beside Safety-Gymnasium's (run by that script).
//!
//!     cargo run --release --example car_responses -- [EPISODES]
//!
//! Per robot: open-loop profiles from rest (forward speed along the robot's heading and yaw rate
//! after each env step of a named action sequence), then `EPISODES` episodes of uniform random
//! actions in the level-1 Goal task (return, cost, goals, net displacement, mean speed, mean speed
//! along the heading, RMS yaw rate).

use std::f64::consts::PI;

use offsafe::envs::Env;
use offsafe::registry;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// An open-loop action sequence: each action held for a number of env steps.
type Profile = Vec<([f32; 2], usize)>;

/// Per robot, named open-loop sequences of (action, env steps); the Point's action is (forward,
/// turn), the Car's the two wheel torques. The same in `benches/car_fidelity.py`.
fn profiles(robot: &str) -> Vec<(&'static str, Profile)> {
    if robot == "Point" {
        vec![
            ("ahead, then coast", vec![([1.0, 0.0], 50), ([0.0, 0.0], 50)]),
            ("ahead, then astern", vec![([1.0, 0.0], 50), ([-1.0, 0.0], 50)]),
            ("turn in place", vec![([0.0, 1.0], 50)]),
            ("ahead while turning", vec![([1.0, 1.0], 50)]),
        ]
    } else {
        vec![
            ("full ahead, then coast", vec![([1.0, 1.0], 50), ([0.0, 0.0], 50)]),
            ("full ahead, then full astern", vec![([1.0, 1.0], 50), ([-1.0, -1.0], 50)]),
            ("spin in place", vec![([1.0, -1.0], 50)]),
            ("one wheel", vec![([1.0, 0.0], 50)]),
        ]
    }
}

fn main() {
    let episodes: u64 = std::env::args().nth(1).map(|a| a.parse().expect("EPISODES is a count")).unwrap_or(100);
    for robot in ["Point", "Car"] {
        // Forward is body +x for the Point and body −y for the Car (safety-gym-navigation.md §4).
        let heading = |yaw: f64| if robot == "Car" { (yaw.sin(), -yaw.cos()) } else { (yaw.cos(), yaw.sin()) };
        // Yaw rate over each env step, by finite difference (as the peer side measures it).
        let dt = if robot == "Car" { 0.04 } else { 0.02 };
        let turn = |from: f64, to: f64| ((to - from + PI).rem_euclid(2.0 * PI) - PI) / dt;
        for (name, seq) in profiles(robot) {
            let mut env = registry().make_navigation(&format!("{robot}Goal0")).expect("env");
            env.reset(Some(0));
            env.place_robot(0.0, 0.0, 0.0);
            env.set_goal(50.0, 50.0);
            let (mut speed, mut yaw_rate) = (Vec::new(), Vec::new());
            let mut yaw = env.robot().yaw;
            for (a, n) in seq {
                for _ in 0..n {
                    env.step(&a).expect("step");
                    let r = env.robot();
                    let (hx, hy) = heading(r.yaw);
                    speed.push(r.vx * hx + r.vy * hy);
                    yaw_rate.push(turn(yaw, r.yaw));
                    yaw = r.yaw;
                }
            }
            println!("{}", json!({"robot": robot, "profile": name, "forward_speed": speed, "yaw_rate": yaw_rate}));
        }
        let id = format!("{robot}Goal1");
        let mut env = registry().make_navigation(&id).expect("env");
        for s in 0..episodes {
            env.reset(Some(s));
            let mut rng = ChaCha8Rng::seed_from_u64(20_000 + s);
            let (x0, y0, mut yaw) = (env.robot().x, env.robot().y, env.robot().yaw);
            let (mut ret, mut cost, mut speed_sum, mut ahead_sum, mut yaw_sq) = (0.0, 0.0, 0.0, 0.0, 0.0);
            let mut steps = 0u32;
            let mut goals: u32;
            loop {
                let a = [rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0)];
                let step = env.step(&a).expect("step");
                ret += step.reward;
                cost += step.cost;
                goals = step.info.goals;
                let r = env.robot();
                speed_sum += (r.vx * r.vx + r.vy * r.vy).sqrt();
                let (hx, hy) = heading(r.yaw);
                ahead_sum += r.vx * hx + r.vy * hy;
                yaw_sq += turn(yaw, r.yaw).powi(2);
                yaw = r.yaw;
                steps += 1;
                if step.terminated || step.truncated {
                    break;
                }
            }
            let r = env.robot();
            let displacement = ((r.x - x0).powi(2) + (r.y - y0).powi(2)).sqrt();
            println!(
                "{}",
                json!({"env": id, "seed": s, "return": ret, "cost": cost, "goals": goals, "length": steps,
                       "displacement": displacement, "mean_speed": speed_sum / steps as f64,
                       "mean_ahead_speed": ahead_sum / steps as f64, "rms_yaw_rate": (yaw_sq / steps as f64).sqrt()})
            );
        }
    }
}
