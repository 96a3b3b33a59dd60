use offsafe::envs::Env;
use offsafe::registry;
fn main() -> Result<(), Box<dyn std::error::Error>> {
    for (name, act) in
        [("reverse", [-1.0f32, -1.0]), ("turn", [1.0, -1.0]), ("turnback", [-1.0, 0.0]), ("half", [0.01, -0.01])]
    {
        for dx in [0.0, 0.02] {
            let mut env = registry().make_navigation("CarButton1")?;
            env.reset(Some(0));
            env.set_hazards(vec![]);
            env.set_gremlin_centers(&[(5.0, 5.0), (-5.0, 5.0), (5.0, -5.0), (-5.0, -5.0)]);
            env.set_buttons(&[(dx, -0.175 - 0.1 - 0.002), (1.4, 1.4), (-1.4, 1.4), (1.4, -1.4)]);
            env.set_goal_button(1);
            env.place_robot(0.0, 0.0, 0.0);
            let mut t1 = 0;
            for _ in 0..100 {
                t1 += (env.step(&[1.0, 1.0])?.info.cost_buttons > 0.0) as usize;
            }
            let mut t2 = 0;
            let mut first_free = None;
            for i in 0..200 {
                let c = env.step(&act)?.info.cost_buttons > 0.0;
                t2 += c as usize;
                if !c && first_free.is_none() {
                    first_free = Some(i);
                }
            }
            let r = env.robot();
            println!(
                "{name} dx={dx}: push touching {t1}/100, then {t2}/200 first free {first_free:?}; x={:.3} y={:.3} yaw={:.3}",
                r.x, r.y, r.yaw
            );
        }
    }
    Ok(())
}
