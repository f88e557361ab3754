//! CubeDrop: the scripted expert succeeds, placed cubes vanish from the camera, the event
//! question fires once per placement, episodes are pure functions of their seed, and the
//! failure classifier calls an early button press a memory error.

use arrow::array::AsArray;
use arrow::datatypes::Int64Type;
use wksp_operators::tasks::cube_drop::{CubeDrop, CubeDropConfig};
use wksp_operators::tasks::manipulation::{Recordable, StationConfig, record};
use wksp_operators::tasks::{Env, Outcome, Task};

fn task(target: usize) -> CubeDrop {
    CubeDrop::new(CubeDropConfig { target, max_steps: 400, station: StationConfig { image_size: 24, ..Default::default() } }).unwrap()
}

#[test]
fn the_expert_fills_the_bowl_and_presses_the_button() {
    let task = task(2);
    for seed in 0..3 {
        let mut env = task.reset(seed);
        let (frames, outcome) = record(&mut env, &task.schema(), 0, 400, task.fps()).unwrap();
        assert_eq!(outcome, Outcome::Success, "seed {seed}");
        assert_eq!(env.count(), 2);
        let counts = frames.column_by_name("privileged.cubes_in_bowl").unwrap().as_primitive::<Int64Type>();
        assert_eq!(counts.value(frames.num_rows() - 1), 2);
        // "Is the gripper above the bowl?" rises once per placement.
        let events = frames.column_by_name("privileged.event").unwrap().as_boolean();
        let rises = (1..frames.num_rows()).filter(|&t| events.value(t) && !events.value(t - 1)).count();
        assert_eq!(rises, 2, "seed {seed}");
    }
}

#[test]
fn placed_cubes_are_hidden_from_the_camera() {
    let task = CubeDrop::new(CubeDropConfig { target: 1, max_steps: 400, station: StationConfig { image_size: 96, ..Default::default() } }).unwrap();
    let mut env = task.reset(4);
    while env.count() == 0 {
        let a = env.expert_action().unwrap();
        Env::step(&mut env, &a);
    }
    let yellow =
        |env: &wksp_operators::tasks::cube_drop::CubeDropEnv| env.station().render().rgb.chunks(3).filter(|p| p[0] > 150 && p[1] > 120 && p[2] < 60).count();
    let hidden = yellow(&env);
    let placed = env.placed()[0];
    env.station_mut().scene.set_hidden(placed, false);
    let shown = yellow(&env);
    assert!(shown > hidden, "the cube in the bowl adds yellow pixels once un-hidden: {hidden} -> {shown}");
}

#[test]
fn episodes_are_pure_functions_of_their_seed() {
    let task = task(1);
    let a = task.demonstrate(7, 3).unwrap();
    let b = task.demonstrate(7, 3).unwrap();
    assert_eq!(a.frames, b.frames);
    assert!(a.success);
}

#[test]
fn pressing_the_button_early_is_a_memory_error() {
    // The target-1 expert's actions in a target-2 episode with the same layout press the
    // button with one cube in the bowl.
    let (one, two) = (task(1), task(2));
    let mut expert = one.reset(5);
    let mut env = two.reset(5);
    while !Env::done(&env) {
        let Some(a) = expert.expert_action() else { break };
        Env::step(&mut expert, &a);
        Env::step(&mut env, &a);
    }
    assert_eq!(env.count(), 1);
    assert_eq!(Env::outcome(&env), Outcome::MemoryError);
}

#[test]
fn a_non_finite_or_short_action_holds_the_arm() {
    let task = task(1);
    let mut env = task.reset(0);
    let before = env.station().observation();
    Env::step(&mut env, &[f32::NAN; 10]);
    Env::step(&mut env, &[0.5; 3]);
    let after = env.station().observation();
    assert!(after.iter().zip(before).all(|(a, b)| (a - b).abs() < 1e-3), "{before:?} -> {after:?}");
}
