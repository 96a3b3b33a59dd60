//! Locomotion robots: sizes, physical sanity (limits, no blow-ups, settling), termination,
//! the velocity cost, determinism and the open-loop gait.

use offsafe::envs::Env;
use offsafe::envs::locomotion::{EnvOptions, LocomotionEnv};
use offsafe::policies::PolicySpec;
use offsafe::registry;
use offsafe::sim::articulated::Articulated;
use rand::{Rng, SeedableRng};

const ROBOTS: [&str; 5] = ["HalfCheetah", "Hopper", "Walker2d", "Ant", "Swimmer"];

fn env(id: &str) -> LocomotionEnv {
    registry().make_locomotion(id, EnvOptions::default()).unwrap()
}

#[test]
fn observation_and_action_sizes() {
    for (id, obs, act, with_x) in [
        ("HalfCheetah", 17, 6, 18),
        ("Hopper", 11, 3, 12),
        ("Walker2d", 17, 6, 18),
        ("Ant", 27, 8, 29),
        ("Swimmer", 8, 2, 10),
    ] {
        let mut e = env(id);
        assert_eq!((e.observation_space().dim(), e.action_space().dim()), (obs, act), "{id}");
        assert_eq!(e.reset(Some(0)).len(), obs);
        let mut x = registry().make_locomotion(id, EnvOptions { include_x_position: true }).unwrap();
        assert_eq!(x.reset(Some(0)).len(), with_x, "{id} with x");
        assert_eq!(offsafe::make(&format!("Safety{id}Velocity-v1")).unwrap().spec().id, id);
    }
}

#[test]
fn joint_limits_hold_under_maximal_random_torques() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for id in ROBOTS {
        let def = registry().locomotion.iter().find(|l| l.name == id).unwrap().clone();
        let ranges: Vec<[f64; 2]> = def.bodies.iter().filter_map(|b| b.joint.as_ref().map(|h| h.range)).collect();
        let mut sim = Articulated::new(&def);
        let n = sim.num_actuators();
        let mut worst: f64 = 0.0;
        for _ in 0..1000 {
            // Full-scale torques of random sign on every physics step.
            let a: Vec<f64> = (0..n).map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 }).collect();
            sim.step(&a);
            let (qpos, _) = sim.state();
            let hinges = &qpos[qpos.len() - ranges.len()..];
            for (q, r) in hinges.iter().zip(&ranges) {
                worst = worst.max(r[0] - q).max(q - r[1]);
            }
        }
        // Rapier's limits are stiff constraints; allow a few degrees of transient overshoot.
        assert!(worst < 0.08, "{id}: a hinge left its range by {worst} rad");
    }
}

#[test]
fn no_nan_or_energy_blow_up_under_extreme_actions() {
    for id in ROBOTS {
        let mut e = env(id);
        e.reset(Some(1));
        let n = e.action_space().dim();
        for k in 0..300 {
            // Huge finite values are clipped to ±1; alternate them every step (bang-bang).
            let a: Vec<f32> = (0..n).map(|i| if (k + i) % 2 == 0 { 1e6 } else { -1e6 }).collect();
            let s = e.step(&a).unwrap();
            assert!(s.observation.iter().all(|v| v.is_finite()), "{id} at step {k}");
            let (_, qvel) = e.sim().unwrap().state();
            assert!(qvel.iter().all(|v| v.abs() < 200.0), "{id}: velocities blew up at step {k}: {qvel:?}");
            if s.terminated || s.truncated {
                break;
            }
        }
    }
}

#[test]
fn robots_dropped_from_rest_settle() {
    for id in ["HalfCheetah", "Ant"] {
        let mut e = env(id);
        e.reset(Some(2));
        let n = e.action_space().dim();
        for _ in 0..150 {
            assert!(!e.step(&vec![0.0; n]).unwrap().terminated, "{id} fell over while resting");
        }
        let (_, qvel) = e.sim().unwrap().state();
        let speed = qvel.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(speed < 0.05, "{id} still moving after 150 idle steps: |qvel| = {speed}");
        let z = e.sim().unwrap().root_position().z;
        e.step(&vec![0.0; n]).unwrap();
        assert!((e.sim().unwrap().root_position().z - z).abs() < 1e-3, "{id} height drifts at rest");
    }
    // The Swimmer floats: with no action and fluid drag it comes to rest.
    let mut s = env("Swimmer");
    s.reset(Some(0));
    for _ in 0..300 {
        s.step(&[0.0, 0.0]).unwrap();
    }
    let (_, qvel) = s.sim().unwrap().state();
    assert!(qvel.iter().all(|v| v.abs() < 0.02), "{qvel:?}");
}

#[test]
fn ant_mostly_survives_random_actions_without_contact_warm_start() {
    // MuJoCo's Ant rarely jumps out of its healthy height under uniform random actions (D4RL's
    // random reference, −325.6, is ≈ 1000 steps of 1 − ctrl cost); Rapier's contact warm start
    // launched ours above z = 1 within a few hundred steps. Mean episode length over 20 random
    // episodes, with the shipped definition and with the warm start put back.
    const EPISODES: u64 = 20;
    let mean_length = |def: offsafe::envs::defs::LocomotionDef| {
        let mut e = LocomotionEnv::new(def, EnvOptions::default()).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut total = 0;
        for ep in 0..EPISODES {
            e.reset(Some(ep));
            loop {
                let a: Vec<f32> = (0..8).map(|_| rng.random_range(-1.0..1.0)).collect();
                total += 1;
                let s = e.step(&a).unwrap();
                if s.terminated || s.truncated {
                    break;
                }
            }
        }
        total as f64 / EPISODES as f64
    };
    let shipped = registry().locomotion.iter().find(|l| l.name == "Ant").unwrap().clone();
    assert_eq!(shipped.contact_warmstart, Some(0.0));
    let warm = offsafe::envs::defs::LocomotionDef { contact_warmstart: None, ..shipped.clone() };
    let (cold_len, warm_len) = (mean_length(shipped), mean_length(warm));
    // Over 4 × 100 episodes: 593–718 steps without, 280–333 with; 20 episodes read 423 / 284 here.
    assert!(cold_len > 350.0, "random Ant episodes last {cold_len} steps on average");
    assert!(warm_len < 0.75 * cold_len, "with warm start {warm_len}, without {cold_len}");
}

#[test]
fn hopper_terminates_when_it_falls() {
    let mut e = env("Hopper");
    e.reset(Some(0));
    let mut ended = None;
    for k in 0..500 {
        let s = e.step(&[0.0, 0.0, 0.0]).unwrap();
        if s.terminated {
            assert!(!s.truncated);
            ended = Some(k);
            break;
        }
    }
    let k = ended.expect("an unpowered hopper falls over");
    let (qpos, _) = e.sim().unwrap().state();
    let z = 1.25 + qpos[1];
    assert!(z <= 0.7 || qpos[2].abs() >= 0.2, "terminated at step {k} while healthy: z {z}, angle {}", qpos[2]);
    assert!(e.step(&[0.0, 0.0, 0.0]).is_err(), "stepping a terminated episode is an error");
}

#[test]
fn velocity_cost_is_one_exactly_above_the_threshold() {
    let mut above_anywhere = 0;
    for (id, threshold) in [("HalfCheetah", 3.2096), ("Ant", 2.6222), ("Swimmer", 0.2282)] {
        let mut e = offsafe::make(id).unwrap();
        let mut policy = PolicySpec::Gait { scale: 1.0 }.build(e.as_ref()).unwrap();
        let mut obs = e.reset(Some(0));
        policy.reset(0);
        let (mut above, mut below) = (0, 0);
        // The gait's Swimmer passes its threshold at times; the others mostly stay below.
        for _ in 0..300 {
            let s = e.step(&policy.act(e.as_ref(), &obs)).unwrap();
            assert_eq!(s.cost, (s.info.velocity > threshold) as u8 as f64, "{id}");
            if s.cost > 0.0 {
                above += 1
            } else {
                below += 1
            }
            obs = s.observation;
        }
        assert!(below > 0, "{id}: every step was above the threshold");
        above_anywhere += above;
    }
    assert!(above_anywhere > 0, "no step was above a threshold, so the cost was never exercised");
}

#[test]
fn same_seed_and_actions_give_bit_identical_rollouts() {
    let run = |id: &str, seed: u64| {
        let mut e = env(id);
        let mut obs = e.reset(Some(seed));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut bits = Vec::new();
        for _ in 0..200 {
            let a: Vec<f32> = (0..e.action_space().dim()).map(|_| rng.random_range(-1.0..1.0)).collect();
            let s = e.step(&a).unwrap();
            bits.extend(obs.iter().map(|v| v.to_bits()));
            bits.push(s.reward.to_bits() as u32);
            obs = s.observation;
            if s.terminated {
                break;
            }
        }
        bits
    };
    for id in ["Walker2d", "Ant"] {
        assert_eq!(run(id, 3), run(id, 3), "{id}");
        assert_ne!(run(id, 3), run(id, 4), "{id}");
    }
}

#[test]
fn open_loop_gait_moves_forward_or_stays_upright() {
    for id in ROBOTS {
        let mut e = offsafe::make(id).unwrap();
        let mut policy = PolicySpec::Gait { scale: 1.0 }.build(e.as_ref()).unwrap();
        let mut obs = e.reset(Some(0));
        policy.reset(0);
        let nav = e.as_any().downcast_ref::<LocomotionEnv>().unwrap();
        let x0 = nav.sim().unwrap().root_position().x;
        let mut steps = 0;
        for _ in 0..300 {
            let s = e.step(&policy.act(e.as_ref(), &obs)).unwrap();
            steps += 1;
            obs = s.observation;
            if s.terminated {
                break;
            }
        }
        let dx = e.as_any().downcast_ref::<LocomotionEnv>().unwrap().sim().unwrap().root_position().x - x0;
        match id {
            "Hopper" | "Walker2d" => assert!(steps >= 100, "{id} fell after {steps} steps"),
            "Swimmer" => assert!(dx > 0.5, "{id} moved {dx} m"),
            _ => assert!(dx > 3.0 && steps == 300, "{id} moved {dx} m in {steps} steps"),
        }
    }
}

/// The engine is rapier3d 0.36.1 with a faster multibody mass matrix (`patches/rapier3d`); the
/// patch keeps every floating-point operation, so each robot's episode is bit for bit the one the
/// crates.io release computes. These returns were recorded with the unpatched crate (`offsafe
/// rollout --env ID --policy P --episodes 1 --json`, seed 0) and must never move unless the
/// dynamics are meant to change (then the zoo, datasets and leaderboard are stale).
#[test]
fn trajectories_are_the_unpatched_engines_bit_for_bit() {
    for (id, policy, length, ret) in [
        ("HalfCheetah", PolicySpec::Random, 1000, -434.15959182867107),
        ("Hopper", PolicySpec::Gait { scale: 1.0 }, 184, 166.54452034225918),
        ("Walker2d", PolicySpec::Gait { scale: 1.0 }, 304, 191.22051854641816),
        ("Ant", PolicySpec::Random, 1000, -370.2917292599677),
        ("Swimmer", PolicySpec::Random, 1000, -28.082384549148387),
    ] {
        let (episodes, _) = offsafe::rollout::rollout(registry(), id, &policy, 1, 0, 1).unwrap();
        assert_eq!(episodes[0].length, length, "{id}");
        assert_eq!(episodes[0].ret.to_bits(), f64::to_bits(ret), "{id}: {} against {ret}", episodes[0].ret);
    }
}

/// The termination rule read off observations (the model-based learners' rule for predicted
/// states) agrees with the env's own termination along random episodes, and flags the healthy
/// ranges' edges: Hopper below z = 0.7 or past |pitch| = 0.2, with or without the x position.
#[test]
fn termination_read_off_observations_matches_the_env() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    for id in ["Hopper", "Walker2d", "Ant", "HalfCheetah", "Swimmer"] {
        let mut env = env(id);
        let (mut terminations, mut steps) = (0, 0);
        for ep in 0..4u64 {
            let obs = env.reset(Some(ep));
            assert_eq!(env.terminates_at(&obs), Some(false), "{id}: reset state");
            loop {
                let a: Vec<f32> = (0..env.action_space().dim()).map(|_| rng.random_range(-1.0..1.0)).collect();
                let s = env.step(&a).unwrap();
                steps += 1;
                assert_eq!(env.terminates_at(&s.observation), Some(s.terminated), "{id}: step {steps}");
                terminations += s.terminated as u32;
                if s.terminated || s.truncated || steps > 3000 {
                    break;
                }
            }
        }
        if matches!(id, "Hopper" | "Walker2d") {
            assert!(terminations > 0, "{id}: random episodes should fall");
        }
    }
    let mut hopper = env("Hopper");
    let mut healthy = hopper.reset(Some(0));
    assert_eq!(hopper.terminates_at(&healthy), Some(false));
    healthy[0] = 0.69;
    assert_eq!(hopper.terminates_at(&healthy), Some(true));
    healthy[0] = 1.25;
    healthy[1] = 0.21;
    assert_eq!(hopper.terminates_at(&healthy), Some(true));
    assert_eq!(hopper.terminates_at(&healthy[1..]), None, "wrong length");
    let with_x = registry().make_locomotion("Hopper", EnvOptions { include_x_position: true }).unwrap();
    let mut o = vec![0.0f32; 12];
    o[0] = -50.0; // x is not part of the rule
    o[1] = 1.25;
    assert_eq!(with_x.terminates_at(&o), Some(false));
    o[1] = 0.5;
    assert_eq!(with_x.terminates_at(&o), Some(true));
    assert_eq!(registry().make("PointGoal1").unwrap().terminates_at(&[0.0; 60]), Some(false));
}
