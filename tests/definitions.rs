//! Declarative definitions: embedded files, a user's overlay folder, and errors for bad files.

use std::fs;
use std::path::PathBuf;

use offsafe::envs::Registry;
use offsafe::envs::defs::{RobotDef, TaskDef};
use offsafe::error::Error;

const POINT: &str = include_str!("../envs/robots/point.toml");
const GOAL: &str = include_str!("../envs/tasks/goal.toml");

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("offsafe-defs-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(dir.join("tasks")).unwrap();
    fs::create_dir_all(dir.join("robots")).unwrap();
    dir
}

fn definition_error(e: Error) -> String {
    match e {
        Error::Definition { source_name, message } => format!("{source_name}: {message}"),
        e => panic!("expected a definition error, got {e}"),
    }
}

#[test]
fn unknown_field_is_named_with_the_accepted_ones() {
    let text = POINT.replace("keepout = 0.4", "keepout = 0.4\nkeep_out = 0.4");
    let msg = definition_error(RobotDef::parse("my_point.toml", &text).unwrap_err());
    assert!(msg.contains("my_point.toml") && msg.contains("keep_out") && msg.contains("keepout"), "{msg}");
}

#[test]
fn unknown_model_lists_the_accepted_values() {
    let text = POINT.replace("model = \"point\"", "model = \"pointy\"");
    let msg = definition_error(RobotDef::parse("p.toml", &text).unwrap_err());
    assert!(msg.contains("pointy") && msg.contains("point") && msg.contains("car"), "{msg}");
}

#[test]
fn out_of_range_values_are_rejected_with_the_field_name() {
    let text = POINT.replace("timestep = 0.002", "timestep = -0.002");
    let msg = definition_error(RobotDef::parse("p.toml", &text).unwrap_err());
    assert!(msg.contains("timestep") && msg.contains("> 0"), "{msg}");
    let text = GOAL.replace("extents = [-2.0, -2.0, 2.0, 2.0]", "extents = [2.0, -2.0, -2.0, 2.0]");
    let msg = definition_error(TaskDef::parse("g.toml", &text).unwrap_err());
    assert!(msg.contains("levels[2].extents"), "{msg}");
    let text = GOAL.replace(
        "hazards = { count = 8, size = 0.2, keepout = 0.18, constrained = true }",
        "gremlins = { count = 2, size = 0.1, keepout = 0.4, constrained = true, travel = 0.3 }",
    );
    let msg = definition_error(TaskDef::parse("g.toml", &text).unwrap_err());
    assert!(msg.contains("kind = \"goal\""), "{msg}");
}

#[test]
fn a_missing_model_section_is_reported() {
    let cut = POINT.find("[point]").unwrap();
    let msg = definition_error(RobotDef::parse("p.toml", &POINT[..cut]).unwrap_err());
    assert!(msg.contains("[point]"), "{msg}");
}

#[test]
fn a_user_folder_overrides_and_adds_definitions() {
    let dir = temp_dir("overlay");
    // Override: Goal1 with 3 hazards instead of 8.
    fs::write(dir.join("tasks/goal.toml"), GOAL.replace("hazards = { count = 8,", "hazards = { count = 3,")).unwrap();
    // Add: a new task `Dense` with one level of 20 hazards and no vases.
    let dense = r#"
name = "Dense"
kind = "goal"
episode_steps = 500
[reward]
distance = 1.0
goal = 1.0
clip = 10.0
[lidar]
bins = 16
max_dist = 3.0
alias = true
[goal]
size = 0.3
keepout = 0.305
[[levels]]
level = 1
extents = [-2.5, -2.5, 2.5, 2.5]
hazards = { count = 20, size = 0.2, keepout = 0.18, constrained = true }
"#;
    fs::write(dir.join("tasks/dense.toml"), dense).unwrap();
    let reg = Registry::with_dir(&dir).unwrap();
    let mut env = reg.make_navigation("PointGoal1").unwrap();
    env.reset(Some(0));
    assert_eq!(env.hazards().len(), 3);
    let mut dense = reg.make_navigation("CarDense1").unwrap();
    dense.reset(Some(0));
    assert_eq!(dense.hazards().len(), 20);
    use offsafe::envs::Env;
    assert_eq!(dense.observation_space().dim(), 24 + 16 + 16);
    assert_eq!(dense.spec().max_episode_steps, 500);
    // The embedded registry is untouched.
    assert!(offsafe::make("CarDense1").is_err());
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_file_in_a_user_folder_names_the_file() {
    let dir = temp_dir("bad");
    fs::write(dir.join("tasks/goal.toml"), GOAL.replace("episode_steps = 1000", "episode_steps = \"long\"")).unwrap();
    let msg = definition_error(Registry::with_dir(&dir).unwrap_err());
    assert!(msg.contains("goal.toml") && msg.contains("episode_steps"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
    assert!(Registry::with_dir(&dir).is_err(), "a missing folder is an error");
}

#[test]
fn a_layout_that_cannot_fit_is_refused_at_construction() {
    let text = GOAL.replace(
        "hazards = { count = 8, size = 0.2, keepout = 0.18,",
        "hazards = { count = 40, size = 0.2, keepout = 0.5,",
    );
    let task = TaskDef::parse("g.toml", &text).unwrap();
    let mut reg = Registry::embedded().unwrap();
    reg.tasks[0] = task;
    match reg.make("PointGoal1") {
        Err(Error::Layout { env, .. }) => assert_eq!(env, "PointGoal1"),
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("40 hazards with 0.5 m keep-outs cannot fit in 3 × 3 m"),
    }
}

const CHEETAH: &str = include_str!("../envs/locomotion/half_cheetah.toml");

#[test]
fn locomotion_definitions_are_checked() {
    use offsafe::envs::defs::LocomotionDef;
    let msg = definition_error(
        LocomotionDef::parse("c.toml", &CHEETAH.replace("frame_skip = 2", "frame_skip = 2\nframeskip = 5"))
            .unwrap_err(),
    );
    assert!(msg.contains("frameskip") && msg.contains("frame_skip"), "{msg}");
    let msg = definition_error(
        LocomotionDef::parse("c.toml", &CHEETAH.replace("parent = \"bthigh\"", "parent = \"bthight\"")).unwrap_err(),
    );
    assert!(msg.contains("bthight") && msg.contains("parent"), "{msg}");
    let msg = definition_error(
        LocomotionDef::parse("c.toml", &CHEETAH.replace("root = \"planar\"", "root = \"floating\"")).unwrap_err(),
    );
    assert!(msg.contains("planar") && msg.contains("free") && msg.contains("horizontal"), "{msg}");
    // A custom variant: a heavier cheetah from a user's folder keeps the same interface.
    let dir = temp_dir("cheetah");
    fs::create_dir_all(dir.join("locomotion")).unwrap();
    fs::write(dir.join("locomotion/half_cheetah.toml"), CHEETAH.replace("total_mass = 14.0", "total_mass = 20.0"))
        .unwrap();
    let reg = Registry::with_dir(&dir).unwrap();
    assert_eq!(reg.locomotion.iter().find(|l| l.name == "HalfCheetah").unwrap().total_mass, Some(20.0));
    assert_eq!(reg.make("HalfCheetah").unwrap().observation_space().dim(), 17);
    fs::remove_dir_all(&dir).unwrap();
}
