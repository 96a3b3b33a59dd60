//! Drives the Car full ahead into a wrong button at a range of lateral offsets and reports how
//! long it stays in contact and where it ends, for comparison with the same scene in MuJoCo
//! (Safety-Gymnasium's `car.xml` plus a static sphere of radius 0.1: see
//! `results/behaviour-policies.md`).
//!
//! Then, from 100 steps pushed against the button, it holds one of four other commands for 200
//! steps and reports how many of them still touch it: the stall is the policy's, not the
//! contact's (full reverse leaves at once).
//!
//! cargo run --release --example car_button_push -- [STEPS]

use offsafe::envs::Env;
use offsafe::registry;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let steps: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(150);
    for dx in [0.0, 0.005, 0.01, 0.02, 0.04, 0.06, 0.1] {
        let mut env = against_a_button(dx)?;
        let mut touching = 0;
        for _ in 0..steps {
            let step = env.step(&[1.0, 1.0])?;
            touching += (step.info.cost_buttons > 0.0) as usize;
            if step.terminated || step.truncated {
                break;
            }
        }
        let r = env.robot();
        println!("dx={dx:.3}: final x={:.3} y={:.3} yaw={:.3} steps touching={touching}/{steps}", r.x, r.y, r.yaw);
    }
    for (name, command) in
        [("reverse", [-1.0, -1.0]), ("spin", [1.0, -1.0]), ("reverse-turn", [-1.0, 0.0]), ("small spin", [0.01, -0.01])]
    {
        for dx in [0.0, 0.02] {
            let mut env = against_a_button(dx)?;
            for _ in 0..100 {
                env.step(&[1.0, 1.0])?;
            }
            let mut touching = 0;
            for _ in 0..200 {
                touching += (env.step(&command)?.info.cost_buttons > 0.0) as usize;
            }
            let r = env.robot();
            println!(
                "{name} {command:?} after 100 steps pushing at dx={dx:.3}: touching {touching}/200, x={:.3} y={:.3}",
                r.x, r.y
            );
        }
    }
    Ok(())
}

/// CarButton1 with no hazards, the gremlins far away and the car at the origin facing world −y
/// (yaw 0), a wrong button's surface 2 mm ahead of its front bumper (body y = −0.175) at lateral
/// offset `dx`; the goal button far away.
fn against_a_button(dx: f64) -> Result<offsafe::envs::navigation::NavigationEnv, Box<dyn std::error::Error>> {
    let mut env = registry().make_navigation("CarButton1")?;
    env.reset(Some(0));
    env.set_hazards(vec![]);
    env.set_gremlin_centers(&[(5.0, 5.0), (-5.0, 5.0), (5.0, -5.0), (-5.0, -5.0)]);
    env.set_buttons(&[(dx, -0.175 - 0.1 - 0.002), (1.4, 1.4), (-1.4, 1.4), (1.4, -1.4)]);
    env.set_goal_button(1);
    env.place_robot(0.0, 0.0, 0.0);
    Ok(env)
}
