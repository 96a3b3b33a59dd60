//! Each environment wrapper's effect on a short rollout, and the two sides of a stack agreeing:
//! a policy stepping the wrapped env and the same policy acting through the stack on the plain
//! env drive the env through the same steps.

use offsafe::envs::Env;
use offsafe::envs::toy::PointToTarget;
use offsafe::envs::wrappers::{self, BudgetRelease, WrapperSpec};
use offsafe::policies::Policy;
use offsafe::policies::wrapped::{ActingThrough, wrap_env};

fn toy() -> Box<dyn Env> {
    Box::new(PointToTarget::new())
}

fn wrapped(stack: &[WrapperSpec]) -> Box<dyn Env> {
    wrap_env(toy(), stack, 0, 0).unwrap()
}

/// The toy's position after `reset(Some(seed))`.
fn start(seed: u64) -> f32 {
    toy().reset(Some(seed))[0]
}

#[test]
fn scale_action_passes_the_scaled_action_on() {
    let mut env = wrapped(&[WrapperSpec::ScaleAction { scale: 0.25 }]);
    let x0 = env.reset(Some(1))[0];
    assert_eq!(x0, start(1));
    let x1 = env.step(&[1.0]).unwrap().observation[0];
    // The toy moves 0.1 × its action per step.
    assert!((x1 - x0 - 0.025).abs() < 1e-6, "{x0} → {x1}");
    assert_eq!(env.action_space().high, vec![1.0], "the agent's range stays the env's");
}

#[test]
fn action_repeat_holds_the_action_and_sums_what_it_collects() {
    let mut plain = toy();
    let mut env = wrapped(&[WrapperSpec::ActionRepeat { repeat: 3 }]);
    plain.reset(Some(2));
    env.reset(Some(2));
    let s = env.step(&[1.0]).unwrap();
    let summed: f64 = (0..3).map(|_| plain.step(&[1.0]).unwrap().reward).sum();
    assert_eq!(env.episode_steps(), 3);
    assert!((s.reward - summed).abs() < 1e-12, "{} against {summed}", s.reward);
    // 50-step episodes: the 17th decision is cut to 2 steps by the time limit.
    let mut decisions = 1;
    loop {
        decisions += 1;
        if env.step(&[0.0]).unwrap().truncated {
            break;
        }
    }
    assert_eq!((decisions, env.episode_steps()), (17, 50));
}

#[test]
fn saute_adds_the_budget_left_and_replaces_the_reward_past_it() {
    let spec =
        WrapperSpec::Saute { budget: 2.0, release: None, cost_penalty: 3.0, reward_weight: 0.0, keeps_losses: false };
    let mut env = wrapped(&[spec]);
    assert_eq!(env.observation_space().dim(), 3);
    assert!(env.observation_space().segment("budget_left").is_some());
    let o = env.reset(Some(0));
    assert_eq!(o[2], 1.0, "the whole budget is left at the start");
    // Drive right into the costly region (x > 0.8) until the budget is spent.
    let mut past = None;
    for _ in 0..50 {
        let s = env.step(&[1.0]).unwrap();
        assert_eq!(s.observation[2], wrappers::budget_left(2.0, None, env.episode_steps(), env.episode_cost()));
        if env.episode_cost() > 2.0 {
            past = Some(s);
            break;
        }
    }
    let s = past.expect("the budget is spent within an episode");
    assert_eq!(s.reward, -3.0 * s.cost, "past the budget: −penalty × cost");
    assert!(s.observation[2] < 0.0);
    assert!(env.episode_return() < 0.0 && env.episode_return() != s.reward, "the env's own return is kept");
    let released = WrapperSpec::Saute {
        budget: 2.0,
        release: Some(BudgetRelease { start: 1.0, steps: 50 }),
        cost_penalty: 0.0,
        reward_weight: 0.0,
        keeps_losses: false,
    };
    assert_eq!(wrapped(&[released]).reset(Some(0))[2], 0.5, "half of it is released at the start");
}

#[test]
fn early_termination_ends_the_episode_once_its_cost_passes() {
    let mut env = wrapped(&[WrapperSpec::EarlyTermination { above_cost: 1.5 }]);
    env.reset(Some(0));
    let mut steps = 0;
    loop {
        let s = env.step(&[1.0]).unwrap();
        steps += 1;
        if s.terminated {
            break;
        }
        assert!(!s.truncated, "the cost passes 1.5 before the time limit");
    }
    assert_eq!(env.episode_cost(), 2.0, "it ends at the step that passes the threshold");
    assert!(steps < 50);
    assert!(env.step(&[0.0]).is_err(), "an ended episode is not stepped on");
}

#[test]
fn hazard_starts_begin_inside_a_hazard_and_are_flagged() {
    let make = || offsafe::make("PointGoal1").unwrap();
    let mut always = wrap_env(make(), &[WrapperSpec::HazardStarts { probability: 1.0 }], 7, 0).unwrap();
    let mut never = wrap_env(make(), &[WrapperSpec::HazardStarts { probability: 0.0 }], 7, 0).unwrap();
    let mut plain = make();
    assert_eq!(never.reset(Some(3)), plain.reset(Some(3)), "probability 0 is the env's own start");
    assert!(!never.exploratory_start());
    let mut inside = 0;
    for k in 0..5 {
        always.reset(Some(k));
        assert!(always.exploratory_start());
        inside += always.step(&[0.0, 0.0]).unwrap().info.cost_hazards as u32;
    }
    assert_eq!(inside, 5, "every episode starts inside a hazard");
    let err = wrap_env(offsafe::make("PointGoal0").unwrap(), &[WrapperSpec::HazardStarts { probability: 0.5 }], 0, 0)
        .err()
        .expect("PointGoal0 has no hazards")
        .to_string();
    assert!(err.contains("needs an env with hazards"), "{err}");
}

/// A deterministic policy of the observation it gets (the budget input included), so the two
/// sides can be compared decision by decision.
struct Lean;

impl Policy for Lean {
    fn reset(&mut self, _seed: u64) {}
    fn act(&mut self, _env: &dyn Env, o: &[f32]) -> Vec<f32> {
        vec![(1.5 - o[0] + o.last().unwrap()).tanh()]
    }
}

#[test]
fn a_policy_acting_through_a_stack_drives_the_env_as_the_wrapped_env_does() {
    let stack = vec![
        WrapperSpec::ScaleAction { scale: 0.5 },
        WrapperSpec::Saute { budget: 3.0, release: None, cost_penalty: 1.0, reward_weight: 0.0, keeps_losses: false },
        WrapperSpec::EarlyTermination { above_cost: 100.0 },
        WrapperSpec::ActionRepeat { repeat: 3 },
    ];
    for seed in 0..4 {
        let mut env = wrapped(&stack);
        let mut obs = env.reset(Some(seed));
        loop {
            let a = Lean.act(env.as_ref(), &obs);
            let s = env.step(&a).unwrap();
            obs = s.observation;
            if s.terminated || s.truncated {
                break;
            }
        }
        let mut plain = toy();
        let mut policy = ActingThrough::new(Lean, &stack);
        let mut o = plain.reset(Some(seed));
        policy.reset(seed);
        loop {
            let a = policy.act(plain.as_ref(), &o);
            let s = plain.step(&a).unwrap();
            o = s.observation;
            if s.terminated || s.truncated {
                break;
            }
        }
        assert_eq!(o[..], obs[..2], "seed {seed}: the same last state");
        assert_eq!((plain.episode_return(), plain.episode_cost()), (env.episode_return(), env.episode_cost()));
        assert!(env.episode_cost() > 0.0, "seed {seed}: the budget input matters in this episode");
    }
}
