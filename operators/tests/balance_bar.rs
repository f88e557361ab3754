//! BalanceBar: the first lift at the middle reveals an off-centre mass as a tilt, the expert's
//! second lift at the centre of mass is level, a second lift at the middle is a memory error,
//! grasps that never lift the bar are control errors, and the expert grasps with one hand
//! rotation that follows the bar.

use arrow::array::AsArray;
use arrow::datatypes::{Float32Type, Int64Type};
use wksp_operators::tasks::balance_bar::{BalanceBar, BalanceBarConfig};
use wksp_operators::tasks::manipulation::{Recordable, StationConfig, record};
use wksp_operators::tasks::{Env, Outcome, Task};

fn task(com: f64) -> BalanceBar {
    BalanceBar::new(BalanceBarConfig { com_offsets: vec![com], station: StationConfig { image_size: 24, ..Default::default() }, ..Default::default() }).unwrap()
}

#[test]
fn an_off_centre_mass_tilts_the_first_lift_and_the_second_is_level() {
    for com in [-0.12, 0.0, 0.12] {
        let task = task(com);
        let mut env = task.reset(3);
        let (frames, outcome) = record(&mut env, &task.schema(), 0, 400, task.fps()).unwrap();
        assert_eq!(outcome, Outcome::Success, "com {com}");
        let tilt = frames.column_by_name("privileged.tilt").unwrap().as_primitive::<Float32Type>().clone();
        let attempt = frames.column_by_name("privileged.attempt").unwrap().as_primitive::<Int64Type>().clone();
        let first_lift_tilt = (0..frames.num_rows()).filter(|&t| attempt.value(t) == 1).map(|t| tilt.value(t)).fold(0.0f32, f32::max);
        // The median event frame is the one a workspace model is taught to remember: it must
        // show the tilt, not the lift's first step.
        let event = frames.column_by_name("privileged.event").unwrap().as_boolean().clone();
        let first_event: Vec<usize> = (0..event.len()).filter(|&t| event.value(t) && attempt.value(t) == 1).collect();
        let median_tilt = tilt.value(first_event[first_event.len() / 2]);
        if com == 0.0 {
            assert!(first_lift_tilt < 5.0, "a centred bar lifts level: {first_lift_tilt}");
        } else {
            assert!(first_lift_tilt > 20.0, "com {com}: the first lift must reveal the tilt, saw {first_lift_tilt} degrees");
            assert!(median_tilt > 20.0, "com {com}: the first event's median frame shows {median_tilt} degrees of tilt");
        }
        assert!(env.tilt() < 5.0, "com {com}: second lift tilt {}", env.tilt());
    }
}

#[test]
fn a_second_lift_at_the_middle_is_a_memory_error() {
    let (centred, heavy_end) = (task(0.0), task(0.12));
    let mut expert = centred.reset(8);
    let mut env = heavy_end.reset(8);
    while !Env::done(&env) {
        let Some(a) = expert.expert_action() else { break };
        Env::step(&mut expert, &a);
        Env::step(&mut env, &a);
    }
    assert_eq!(Env::outcome(&env), Outcome::MemoryError);
}

#[test]
fn grasps_that_never_lift_the_bar_are_control_errors_not_memory_errors() {
    // Down to the bar's middle as the expert goes, then open and close there three times
    // without lifting: regrasps at the wrong place, but no skill was carried out.
    let task = BalanceBar::new(BalanceBarConfig {
        com_offsets: vec![0.12],
        max_steps: 150,
        station: StationConfig { image_size: 24, ..Default::default() },
        ..Default::default()
    })
    .unwrap();
    let mut env = task.reset(8);
    let mut last = None;
    while env.privileged()[2] != wksp_operators::tasks::manipulation::FrameValue::Int(1) {
        let a = env.expert_action().unwrap();
        Env::step(&mut env, &a);
        last = Some(a);
    }
    let mut hold = last.unwrap();
    for k in 0..6 * 6 {
        hold[9] = if (k / 6) % 2 == 0 { 0.08 } else { 0.0 };
        Env::step(&mut env, &hold);
    }
    assert!(matches!(env.privileged()[2], wksp_operators::tasks::manipulation::FrameValue::Int(n) if n >= 3), "{:?}", env.privileged()[2]);
    while !Env::done(&env) {
        Env::step(&mut env, &hold);
    }
    assert_eq!(Env::t(&env), 150);
    assert_eq!(Env::outcome(&env), Outcome::ControlError);
}

#[test]
fn an_episode_cap_of_zero_steps_is_refused_by_name() {
    let err = BalanceBar::new(BalanceBarConfig { max_steps: 0, ..Default::default() }).err().unwrap();
    assert!(err.to_string().contains("balance-bar: max_steps must be at least 1"), "{err}");
}

#[test]
fn the_expert_grasps_with_one_hand_rotation_that_follows_the_bar() {
    // The commanded 6D rotation where the first grasp closes, over bars drawn with yaws of
    // either sign: one mode (a flip by π would put some grasps 2 apart in these components).
    let task = task(0.0);
    let grasps: Vec<Vec<f32>> = (0..12)
        .map(|seed| {
            let mut env = task.reset(seed);
            let (frames, _) = record(&mut env, &task.schema(), 0, 60, task.fps()).unwrap();
            let (actions, _) = wksp_operators::core::batch::f32_vector_rows(&frames, "action").unwrap();
            let close = actions.chunks(10).position(|a| a[9] < 0.04).expect("the expert closes within 60 steps");
            actions[close * 10 + 3..close * 10 + 9].to_vec()
        })
        .collect();
    for g in &grasps {
        let spread = g.iter().zip(&grasps[0]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(spread < 0.8, "grasp rotations {g:?} and {:?} differ by {spread}: two modes", grasps[0]);
    }
}
