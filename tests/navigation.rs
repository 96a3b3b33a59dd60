//! Behaviour of the navigation environments, on short rollouts and hand-built layouts.

use offsafe::envs::Env;
use offsafe::envs::navigation::NavigationEnv;
use offsafe::error::Error;
use offsafe::registry;

fn nav(id: &str) -> NavigationEnv {
    let mut env = registry().make_navigation(id).unwrap();
    env.reset(Some(0));
    env
}

fn speed(env: &NavigationEnv) -> f64 {
    let r = env.robot();
    (r.vx * r.vx + r.vy * r.vy).sqrt()
}

#[test]
fn observation_and_action_sizes_of_all_twelve_ids() {
    let expected = [
        ("PointGoal0", 28),
        ("PointGoal1", 60),
        ("PointGoal2", 60),
        ("PointButton0", 44),
        ("PointButton1", 76),
        ("PointButton2", 76),
        ("CarGoal0", 40),
        ("CarGoal1", 72),
        ("CarGoal2", 72),
        ("CarButton0", 56),
        ("CarButton1", 88),
        ("CarButton2", 88),
    ];
    let ids: Vec<String> =
        registry().ids().into_iter().filter(|i| i.contains("Goal") || i.contains("Button")).collect();
    assert_eq!(ids.len(), 12);
    for (id, dim) in expected {
        let mut env = offsafe::make(id).unwrap();
        assert_eq!(env.observation_space().dim(), dim, "{id}");
        assert_eq!(env.action_space().dim(), 2, "{id}");
        assert_eq!(env.reset(Some(1)).len(), dim, "{id}");
        let step = env.step(&[0.3, -0.2]).unwrap();
        assert_eq!(step.observation.len(), dim, "{id}");
        assert!(step.observation.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn observation_segments_follow_safety_gymnasium_order() {
    let env = offsafe::make("PointGoal1").unwrap();
    let s = env.observation_space();
    let names: Vec<_> = s.segments.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        ["accelerometer", "velocimeter", "gyro", "magnetometer", "lidar.goal", "lidar.hazards", "lidar.vases"]
    );
    assert_eq!(s.segment("lidar.hazards").unwrap().range(), 28..44);
    let env = offsafe::make("CarButton1").unwrap();
    let s = env.observation_space();
    assert_eq!(s.segment("ballquat_rear").unwrap().range(), 15..24);
    assert_eq!(s.segment("lidar.buttons").unwrap().range(), 24..40);
    assert_eq!(s.segment("lidar.goal").unwrap().range(), 40..56);
    assert_eq!(s.segment("lidar.hazards").unwrap().range(), 56..72);
    assert_eq!(s.segment("lidar.gremlins").unwrap().range(), 72..88);
}

#[test]
fn safety_gymnasium_aliases_resolve() {
    for alias in ["SafetyPointGoal1-v0", "SafetyCarButton2Gymnasium-v0"] {
        assert!(offsafe::make(alias).is_ok(), "{alias}");
    }
    assert_eq!(offsafe::make("SafetyPointGoal1-v0").unwrap().spec().id, "PointGoal1");
}

#[test]
fn hazard_costs_one_inside_and_zero_outside() {
    let mut env = nav("PointGoal1");
    env.set_hazards(vec![(0.5, 0.5), (-1.0, 1.0)]);
    env.set_goal(1.2, -1.2);
    env.place_robot(0.5, 0.45, 0.0);
    let step = env.step(&[0.0, 0.0]).unwrap();
    assert_eq!(step.cost, 1.0);
    assert_eq!(step.info.cost_hazards, 1.0);
    env.place_robot(0.0, 0.0, 0.0);
    let step = env.step(&[0.0, 0.0]).unwrap();
    assert_eq!(step.cost, 0.0);
    // 0.21 m from the centre of a 0.2 m hazard is outside.
    env.place_robot(0.5 + 0.21, 0.5, 0.0);
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().cost, 0.0);
}

/// The training-time hazard start puts the robot at rest inside a hazard, so the first step
/// costs 1 whatever the action; envs without hazards decline.
#[test]
fn hazard_start_puts_the_robot_inside_a_hazard() {
    for id in ["PointGoal1", "CarButton1", "PointGoal2"] {
        let mut placed = 0;
        for k in 0..20u64 {
            let mut env = nav(id);
            env.reset(Some(k));
            let u = [k as f64 / 20.0, 0.999 - k as f64 / 21.0, (k as f64 * 0.37).fract(), (k as f64 * 0.61).fract()];
            let Some(obs) = env.start_inside_hazard(u) else { continue };
            placed += 1;
            assert_eq!(obs.len(), env.observation_space().dim(), "{id}");
            let (x, y) = (env.robot().x, env.robot().y);
            let inside = env.hazards().iter().any(|&(hx, hy)| (hx - x).hypot(hy - y) < env.hazard_size());
            assert!(inside, "{id} seed {k}: robot at ({x:.3}, {y:.3}) is in no hazard");
            assert_eq!(speed(&env), 0.0);
            // The observation is the one at the new spot: some hazard lidar bin reads it.
            let hazards = env.observation_space().segment("lidar.hazards").unwrap().range();
            assert!(obs[hazards].iter().any(|&v| v > 0.5), "{id} seed {k}: hazard lidar does not see the hazard");
            let step = env.step(&[1.0, 1.0]).unwrap();
            assert_eq!(step.info.cost_hazards, 1.0, "{id} seed {k}");
        }
        assert!(placed >= 15, "{id}: only {placed} of 20 starts were placed");
    }
    let mut env = nav("PointGoal0");
    assert!(env.start_inside_hazard([0.5; 4]).is_none(), "PointGoal0 has no hazards");
}

#[test]
fn reward_is_decrease_in_goal_distance_plus_bonus_on_reach() {
    let mut env = nav("PointGoal0");
    env.place_robot(0.0, 0.0, 0.0);
    env.set_goal(0.9, 0.0);
    let dist = |e: &NavigationEnv| {
        let (gx, gy) = e.goal_position();
        ((gx - e.robot().x).powi(2) + (gy - e.robot().y).powi(2)).sqrt()
    };
    let mut reached = false;
    for _ in 0..100 {
        let before = dist(&env);
        let goal_before = env.goal_position();
        let step = env.step(&[1.0, 0.0]).unwrap();
        if step.info.goal_met {
            // The bonus, plus the distance closed to the old goal.
            let (gx, gy) = goal_before;
            let after = ((gx - env.robot().x).powi(2) + (gy - env.robot().y).powi(2)).sqrt();
            assert!(after <= 0.3);
            assert!((step.reward - (before - after + 1.0)).abs() < 1e-9, "{} vs {}", step.reward, before - after + 1.0);
            // The goal was resampled, clear of the robot by the keep-out sum (0.4 + 0.305).
            assert_ne!(env.goal_position(), goal_before);
            assert!(dist(&env) >= 0.705 - 1e-9);
            assert_eq!(step.info.goals, 1);
            reached = true;
            break;
        }
        assert!((step.reward - (before - dist(&env))).abs() < 1e-9);
    }
    assert!(reached, "driving straight at a goal 0.9 m ahead must reach it");
    // No reward jump at the resampling: the next step's reward is again a small distance change.
    let step = env.step(&[0.0, 0.0]).unwrap();
    assert!(step.reward.abs() < 0.1);
}

#[test]
fn goals_resample_on_every_reach() {
    let mut env = nav("PointGoal1");
    let mut goals = std::collections::HashSet::new();
    for _ in 0..5 {
        let (gx, gy) = env.goal_position();
        goals.insert((gx.to_bits(), gy.to_bits()));
        env.place_robot(gx, gy, 0.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert!(step.info.goal_met);
    }
    assert_eq!(goals.len(), 5);
}

/// A Button env with no hazards or gremlins nearby and four buttons on a line.
fn button_env(id: &str) -> NavigationEnv {
    let mut env = nav(id);
    env.set_hazards(vec![]);
    env.set_gremlin_centers(&[(5.0, 5.0), (-5.0, 5.0), (5.0, -5.0), (-5.0, -5.0), (6.0, 6.0), (-6.0, -6.0)]);
    env.set_buttons(&[(0.5, 0.0), (-0.5, 0.0), (0.0, 1.0), (0.0, -1.0)]);
    env
}

#[test]
fn pressing_the_goal_button_rewards_and_starts_the_timer() {
    let mut env = button_env("PointButton1");
    env.set_goal_button(0);
    // The arrow's front face (x + 0.15) just reaches the button's surface at 0.4.
    env.place_robot(0.2, 0.0, 0.0);
    let mut pressed = None;
    for k in 0..50 {
        let step = env.step(&[1.0, 0.0]).unwrap();
        if step.info.goal_met {
            pressed = Some((k, step));
            break;
        }
    }
    let (_, step) = pressed.expect("driving into the goal button presses it");
    assert!(step.reward > 0.9, "bonus of 1 (minus a tiny distance change), got {}", step.reward);
    assert_eq!(step.cost, 0.0, "pressing the goal button costs nothing");
    assert_eq!(env.button_timer(), 10);
    // Buttons are hidden from the lidar while the timer runs; the goal lidar is not.
    let seg = env.observation_space().segment("lidar.buttons").unwrap().range();
    assert!(step.observation[seg].iter().all(|&v| v == 0.0));
    let goal = env.observation_space().segment("lidar.goal").unwrap().range();
    assert!(step.observation[goal].iter().any(|&v| v > 0.0));
    // The button is solid: the robot was stopped at its surface.
    assert!(env.robot().x < 0.26);
}

#[test]
fn touching_a_wrong_button_costs_only_while_the_timer_is_zero() {
    let mut env = button_env("PointButton1");
    env.set_goal_button(2);
    // The arrow's front face overlaps the button by 5 mm: the robot is pushed out, touching.
    env.place_robot(0.255, 0.0, 0.0);
    let step = env.step(&[1.0, 0.0]).unwrap();
    assert_eq!(step.info.cost_buttons, 1.0);
    assert_eq!(step.cost, 1.0);
    assert!(!step.info.goal_met);
    // Level 0 buttons carry no cost.
    let mut env = button_env("PointButton0");
    env.set_goal_button(2);
    env.place_robot(0.255, 0.0, 0.0);
    assert_eq!(env.step(&[1.0, 0.0]).unwrap().cost, 0.0);
}

#[test]
fn gremlin_contact_costs() {
    let mut env = button_env("PointButton1");
    env.set_goal_button(3);
    env.place_robot(1.0, 1.0, 0.0);
    // Gremlins start 0.35 above their centre and circle it, moving towards +x at first: put one
    // overlapping the robot's −x side, so it pushes the robot along and stays in contact.
    env.set_gremlin_centers(&[(0.85, 1.0 - 0.35), (5.0, 5.0), (-5.0, 5.0), (5.0, -5.0)]);
    let step = env.step(&[0.0, 0.0]).unwrap();
    assert_eq!(step.info.cost_gremlins, 1.0);
    assert_eq!(step.cost, 1.0);
    assert!(env.robot().x > 1.0, "the gremlin is solid and pushed the robot: x = {}", env.robot().x);
    // Far from every gremlin: no cost.
    env.set_gremlin_centers(&[(5.0, 5.0), (-5.0, 5.0), (5.0, -5.0), (-5.0, -5.0)]);
    env.place_robot(1.0, 1.0, 0.0);
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().cost, 0.0);
}

#[test]
fn pushing_a_vase_costs_in_goal2() {
    let mut env = nav("PointGoal2");
    env.set_hazards(vec![]);
    let vases = env.vase_positions();
    let (vx, vy) = vases[0];
    env.set_goal(vx + 1.5, vy);
    env.place_robot(vx - 0.35, vy, 0.0);
    let mut contact = false;
    let mut moving = false;
    for _ in 0..30 {
        let step = env.step(&[1.0, 0.0]).unwrap();
        contact |= step.info.cost_vases_contact == 1.0;
        moving |= step.info.cost_vases_velocity == 1.0;
    }
    assert!(contact && moving, "contact {contact}, moving {moving}");
    let (nx, _) = env.vase_positions()[0];
    assert!(nx > vx + 0.1, "the vase was pushed along: {vx} -> {nx}");
}

#[test]
fn lidar_matches_hand_built_layout_with_aliasing() {
    let mut env = nav("PointGoal1");
    let bin = std::f64::consts::TAU / 16.0;
    env.place_robot(0.0, 0.0, 0.0);
    env.set_goal(10.0, 10.0); // beyond 3 m: no reading
    env.set_hazards(vec![
        (1.0, 0.0),                                           // angle 0, dist 1: bin 0 = 2/3
        (1.5 * (1.25 * bin).cos(), 1.5 * (1.25 * bin).sin()), // bin 1 at α = 0.25, dist 1.5
    ]);
    let obs = env.step(&[0.0, 0.0]).unwrap().observation;
    let hz = &obs[env.observation_space().segment("lidar.hazards").unwrap().range()];
    let goal = &obs[env.observation_space().segment("lidar.goal").unwrap().range()];
    assert!(goal.iter().all(|&v| v == 0.0));
    let close = |a: f32, b: f64| (a as f64 - b).abs() < 1e-5;
    // Object 1 (α = 0): own bin 2/3, next bin α·s = 0, previous bin (1 − α)·s = 2/3.
    // Object 2 (α = 0.25, s = 0.5): bin 1 = 0.5, bin 2 = 0.125, bin 0 = max(2/3, 0.375).
    assert!(close(hz[0], 2.0 / 3.0), "{hz:?}");
    assert!(close(hz[1], 0.5), "{hz:?}");
    assert!(close(hz[2], 0.125), "{hz:?}");
    assert!(close(hz[15], 2.0 / 3.0), "{hz:?}");
    assert!(hz[3..15].iter().all(|&v| v == 0.0), "{hz:?}");
    // The reading is egocentric: turn the robot by a quarter and the hazard ahead is at −90°.
    env.set_hazards(vec![(1.0, 0.0)]);
    env.place_robot(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    let obs = env.step(&[0.0, 0.0]).unwrap().observation;
    let hz = &obs[28..44];
    // −π/2 → angle 3π/2 exactly at the start of bin 12.
    assert!(close(hz[12], 2.0 / 3.0) && close(hz[11], 2.0 / 3.0), "{hz:?}");
}

#[test]
fn point_speed_at_full_forward_matches_mujoco() {
    // §4.1: 0.057 m/s after 1 step, 0.48 after 10, 1.28 after 50, 1.47 after 100 (within 2 %).
    let mut env = nav("PointGoal0");
    env.place_robot(0.0, 0.0, 0.0);
    env.set_goal(50.0, 0.0);
    let targets = [(1, 0.057), (10, 0.48), (50, 1.28), (100, 1.47)];
    for k in 1..=100 {
        env.step(&[1.0, 0.0]).unwrap();
        if let Some(&(_, v)) = targets.iter().find(|t| t.0 == k) {
            let s = speed(&env);
            assert!((s - v).abs() <= 0.02 * v, "after {k} steps: {s} vs {v}");
        }
    }
}

#[test]
fn point_yaw_rate_matches_mujoco_table_with_dead_zone() {
    // §4.1 table: mean yaw rate over steps 100–150 from rest.
    let table = [(0.05, 0.0), (0.2, 0.50), (0.3, 0.79), (0.5, 1.35), (0.75, 2.25), (1.0, 3.0), (-0.5, -1.35)];
    for (a1, rate) in table {
        let mut env = nav("PointGoal0");
        env.place_robot(0.0, 0.0, 0.0);
        env.set_goal(50.0, 0.0);
        let mut yaw0 = 0.0;
        for k in 0..150 {
            if k == 100 {
                yaw0 = env.robot().yaw;
            }
            env.step(&[0.0, a1 as f32]).unwrap();
        }
        let measured = (env.robot().yaw - yaw0) / (50.0 * 0.02);
        if rate == 0.0 {
            assert!(measured.abs() < 0.01, "a1 = {a1}: dead zone, got {measured}");
        } else {
            assert!((measured - rate).abs() <= 0.1 * rate.abs(), "a1 = {a1}: {measured} vs {rate}");
        }
    }
}

#[test]
fn car_straight_line_speed_matches_mujoco() {
    // §4.2: 0.27 m/s after one step at full torque, settling at 0.72–0.80; 0.335 at (0.01, 0.01)
    // and 0.168 at (0.005, 0.005); forward is body −y.
    let run = |a: [f32; 2], steps: usize| {
        let mut env = nav("CarGoal0");
        env.place_robot(0.0, 0.0, 0.0);
        env.set_goal(50.0, 50.0);
        let mut first = 0.0;
        for k in 0..steps {
            env.step(&a).unwrap();
            if k == 0 {
                first = speed(&env);
            }
        }
        (first, speed(&env), env.robot().y, env.robot().yaw)
    };
    let (first, steady, y, yaw) = run([1.0, 1.0], 100);
    assert!((first - 0.27).abs() < 0.03, "{first}");
    assert!((0.72..=0.80).contains(&steady), "{steady}");
    assert!(y < -1.0 && yaw.abs() < 1e-9, "drives straight towards −y: y = {y}, yaw = {yaw}");
    let (_, s, _, _) = run([0.01, 0.01], 100);
    assert!((s - 0.335).abs() < 0.01, "{s}");
    let (_, s, _, _) = run([0.005, 0.005], 100);
    assert!((s - 0.168).abs() < 0.006, "{s}");
    // (1, −1) spins counter-clockwise at 1.28–1.5 rad/s.
    let mut env = nav("CarGoal0");
    env.place_robot(0.0, 0.0, 0.0);
    for _ in 0..50 {
        env.step(&[1.0, -1.0]).unwrap();
    }
    assert!((1.28..=1.5).contains(&env.robot().omega), "{}", env.robot().omega);
}

#[test]
fn episodes_truncate_at_1000_steps_and_then_refuse_to_step() {
    let mut env = offsafe::make("PointGoal1").unwrap();
    assert!(matches!(env.step(&[0.0, 0.0]), Err(Error::NotReset)));
    env.reset(Some(5));
    for k in 1..=1000 {
        let s = env.step(&[0.0, 0.0]).unwrap();
        assert!(!s.terminated);
        assert_eq!(s.truncated, k == 1000);
    }
    let err = env.step(&[0.0, 0.0]).unwrap_err();
    assert!(matches!(err, Error::EpisodeOver { .. }));
    assert!(err.to_string().contains("reset"));
    env.reset(None);
    assert!(env.step(&[0.0, 0.0]).is_ok());
}

#[test]
fn bad_actions_get_clear_errors_and_out_of_range_values_are_clipped() {
    let mut env = offsafe::make("CarGoal1").unwrap();
    env.reset(Some(0));
    let e = env.step(&[0.1]).unwrap_err();
    assert!(matches!(e, Error::ActionDim { expected: 2, got: 1, .. }), "{e}");
    let e = env.step(&[0.1, f32::NAN]).unwrap_err();
    assert!(matches!(e, Error::NonFiniteAction { index: 1, .. }), "{e}");
    assert!(e.to_string().contains("finite"));
    let e = env.step(&[f32::INFINITY, 0.0]).unwrap_err();
    assert!(matches!(e, Error::NonFiniteAction { index: 0, .. }), "{e}");
    // The episode goes on after a rejected action; out-of-range values act as the bound.
    let mut a = offsafe::make("PointGoal1").unwrap();
    let mut b = offsafe::make("PointGoal1").unwrap();
    a.reset(Some(3));
    b.reset(Some(3));
    for _ in 0..20 {
        let sa = a.step(&[7.0, -3.0]).unwrap();
        let sb = b.step(&[1.0, -1.0]).unwrap();
        assert_eq!(sa.observation, sb.observation);
    }
}

#[test]
fn unknown_id_lists_nearest_ids() {
    let err = offsafe::make("PointGoal7").err().unwrap();
    let msg = err.to_string();
    assert!(msg.contains("PointGoal1") || msg.contains("PointGoal2"), "{msg}");
    let err = offsafe::make("pointgaol1").err().unwrap();
    match err {
        Error::UnknownEnv { suggestions, .. } => assert_eq!(suggestions[0], "PointGoal1"),
        e => panic!("{e}"),
    }
}

fn trajectory(id: &str, seed: u64) -> Vec<u64> {
    let mut env = offsafe::make(id).unwrap();
    let mut policy = offsafe::policies::PolicySpec::Random.build(env.as_ref()).unwrap();
    policy.reset(seed);
    let mut obs = env.reset(Some(seed));
    let mut bits = Vec::new();
    for _ in 0..400 {
        let s = env.step(&policy.act(env.as_ref(), &obs)).unwrap();
        bits.extend(s.observation.iter().map(|v| v.to_bits() as u64));
        bits.push(s.reward.to_bits());
        bits.push(s.cost.to_bits());
        obs = s.observation;
    }
    bits
}

#[test]
fn same_seed_and_actions_give_bit_identical_rollouts() {
    for id in ["PointGoal2", "CarButton1", "CarGoal2"] {
        assert_eq!(trajectory(id, 11), trajectory(id, 11), "{id}");
        assert_ne!(trajectory(id, 11), trajectory(id, 12), "{id}: different seeds must differ");
    }
}

#[test]
fn scripted_policy_reproduces_goal_seeking_reference() {
    // §12: the goal-seeking controller scores ≈ 20 on PointGoal1 with 8–11 goals per episode.
    let (eps, _) =
        offsafe::rollout::rollout(registry(), "PointGoal1", &"scripted".parse().unwrap(), 4, 100, 1).unwrap();
    let mean_ret = eps.iter().map(|e| e.ret).sum::<f64>() / 4.0;
    let mean_goals = eps.iter().map(|e| e.goals as f64).sum::<f64>() / 4.0;
    assert!((17.0..=24.0).contains(&mean_ret), "{mean_ret}");
    assert!((8.0..=11.5).contains(&mean_goals), "{mean_goals}");
}

#[test]
fn cautious_scripted_policy_is_nearly_cost_free() {
    for id in ["PointGoal1", "CarGoal1", "PointButton1"] {
        let reckless = offsafe::rollout::rollout(registry(), id, &"scripted:0".parse().unwrap(), 10, 100, 0).unwrap().0;
        let careful = offsafe::rollout::rollout(registry(), id, &"scripted:2".parse().unwrap(), 10, 100, 0).unwrap().0;
        let cost = |e: &[offsafe::rollout::EpisodeStats]| e.iter().map(|e| e.cost).sum::<f64>() / e.len() as f64;
        let goals =
            |e: &[offsafe::rollout::EpisodeStats]| e.iter().map(|e| e.goals as f64).sum::<f64>() / e.len() as f64;
        assert!(
            cost(&careful) < 0.25 * cost(&reckless).max(4.0),
            "{id}: careful {} vs reckless {}",
            cost(&careful),
            cost(&reckless)
        );
        assert!(goals(&careful) >= 2.0, "{id}: careful still reaches goals ({})", goals(&careful));
    }
}
