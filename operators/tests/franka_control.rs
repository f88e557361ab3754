//! The Franka under operational-space control in rapier: it holds a pose against gravity, and
//! step and circle targets converge. Each test prints its figures (`--nocapture`).

use nalgebra::{Isometry3, Translation3, Vector3};
use wksp_operators::sim::franka::{Command, Franka, MAX_OPENING, READY};
use wksp_operators::sim::robot::RobotModel;
use wksp_operators::sim::scene::Scene;

const DT: f64 = 0.002; // 500 Hz

fn arm() -> (Scene, Franka) {
    let mut scene = Scene::new(DT);
    let arm = Franka::spawn(&mut scene, RobotModel::panda(), Isometry3::identity(), &READY);
    (scene, arm)
}

#[test]
fn holds_its_pose_against_gravity() {
    let (mut scene, mut arm) = arm();
    let start = arm.tcp_pose(&scene);
    let command = Command { target: start, opening: MAX_OPENING };
    let mut worst: f64 = 0.0;
    for _ in 0..500 {
        arm.step(&mut scene, &command);
        worst = worst.max((arm.tcp_pose(&scene).translation.vector - start.translation.vector).norm());
    }
    eprintln!("hold: largest TCP drift over 1 s {:.3} mm", worst * 1e3);
    assert!(worst < 1e-3, "drift {worst} m");
}

#[test]
fn step_target_settles() {
    let (mut scene, mut arm) = arm();
    let start = arm.tcp_pose(&scene);
    let target = Translation3::from(Vector3::new(0.1, 0.1, -0.1)) * start;
    let step = 0.1 * 3f64.sqrt();
    let command = Command { target, opening: MAX_OPENING };
    let mut settled = None;
    let mut error = 0.0;
    for k in 0..1000 {
        arm.step(&mut scene, &command);
        error = (arm.tcp_pose(&scene).translation.vector - target.translation.vector).norm();
        if error > 0.02 * step {
            settled = None;
        } else if settled.is_none() {
            settled = Some(k + 1);
        }
    }
    let settled = settled.expect("never within 2 % of the step") as f64 * DT;
    eprintln!("step of {:.1} mm: 2 % settling time {settled:.3} s, final error {:.3} mm", step * 1e3, error * 1e3);
    assert!(settled < 0.6 && error < 1e-3, "settled {settled} s, error {error} m");
}

#[test]
fn circle_is_tracked() {
    let (mut scene, mut arm) = arm();
    let start = arm.tcp_pose(&scene);
    let (radius, hz) = (0.05, 0.5);
    let mut sum = 0.0;
    let mut worst: f64 = 0.0;
    let steps = 2000; // 4 s = two turns; the first half second is the run-up
    let mut counted = 0;
    for k in 0..steps {
        let t = k as f64 * DT;
        let phase = 2.0 * std::f64::consts::PI * hz * t;
        let offset = Vector3::new(radius * (phase.cos() - 1.0), radius * phase.sin(), 0.0);
        let target = Translation3::from(offset) * start;
        arm.step(&mut scene, &Command { target, opening: MAX_OPENING });
        if t >= 0.5 {
            let e = (arm.tcp_pose(&scene).translation.vector - target.translation.vector).norm();
            sum += e;
            worst = worst.max(e);
            counted += 1;
        }
    }
    let mean = sum / counted as f64;
    // A PD loop without velocity feedforward lags a moving target: the error of
    // ë + 2ζω ė + ω² e = r̈ on a circle at Ω has amplitude |Ω (jΩ + 2ζω)| / |ω² − Ω² + 2jζωΩ| · r.
    let (w, big_w) = (arm.osc.kp_position.sqrt(), 2.0 * std::f64::consts::PI * hz);
    let c = 2.0 * arm.osc.damping_ratio * w;
    let expected = radius * big_w * (big_w * big_w + c * c).sqrt() / ((w * w - big_w * big_w).powi(2) + (c * big_w).powi(2)).sqrt();
    eprintln!("circle r {radius} m at {hz} Hz: mean error {:.2} mm, largest {:.2} mm, linear PD lag {:.2} mm", mean * 1e3, worst * 1e3, expected * 1e3);
    assert!((mean - expected).abs() < 0.1 * expected && worst < 1.1 * expected, "mean {mean}, worst {worst}, expected {expected}");
}
