//! DrawerRecall: the other robot hides the cube in the drawer drawn for the episode and shuts
//! it, the expert then opens that drawer, and opening another one is a memory error.

use wksp_operators::tasks::drawer_recall::{DrawerRecall, DrawerRecallConfig};
use wksp_operators::tasks::manipulation::{Recordable, StationConfig};
use wksp_operators::tasks::{Env, Outcome};

fn task() -> DrawerRecall {
    DrawerRecall::new(DrawerRecallConfig { station: StationConfig { image_size: 16, ..Default::default() }, ..Default::default() }).unwrap()
}

#[test]
fn the_cube_is_hidden_in_a_drawer_and_the_expert_opens_that_one() {
    let task = task();
    let mut env = task.reset(1);
    let mut shut_with_cube = false;
    while !Env::done(&env) {
        let Some(a) = env.expert_action() else { break };
        Env::step(&mut env, &a);
        let p = env.privileged();
        // Once the other robot is done, every drawer is shut and the cube sits in its drawer.
        if matches!(p[2], wksp_operators::tasks::manipulation::FrameValue::Bool(true)) && !shut_with_cube {
            assert!(env.openings().iter().all(|&o| o < 0.01), "drawers shut: {:?}", env.openings());
            shut_with_cube = true;
        }
    }
    assert!(shut_with_cube);
    assert_eq!(Env::outcome(&env), Outcome::Success, "openings {:?}, target {}", env.openings(), env.target());
}

#[test]
fn opening_another_drawer_is_a_memory_error() {
    // Find two seeds whose cube goes to different drawers, then replay one's expert in the other.
    let task = task();
    let target = |seed| task.reset(seed).target();
    let a = 0;
    let b = (1..20).find(|&s| target(s) != target(a)).unwrap();
    let mut env = task.reset(a);
    let mut other = task.reset(b);
    // Let the episode's own robot hide the cube first, then act out the other episode's opening.
    while !Env::done(&env) {
        let Some(own) = env.expert_action() else { break };
        let Some(foreign) = other.expert_action() else { break };
        let done = matches!(env.privileged()[2], wksp_operators::tasks::manipulation::FrameValue::Bool(true));
        Env::step(&mut other, &foreign);
        Env::step(&mut env, if done { &foreign } else { &own });
    }
    assert_eq!(Env::outcome(&env), Outcome::MemoryError, "openings {:?}, target {}", env.openings(), env.target());
}
