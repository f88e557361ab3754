//! BalanceBar: the first lift at the middle reveals an off-centre mass as a tilt, the expert's
//! second lift at the centre of mass is level, and a second grasp at the middle is a memory
//! error.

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
fn a_second_grasp_at_the_middle_is_a_memory_error() {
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
