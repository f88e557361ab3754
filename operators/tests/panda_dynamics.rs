//! The Panda's dynamics against pinocchio (golden file made by
//! `data/golden/make_panda_dynamics_golden.py`): M(q), g(q), C(q, q̇) q̇, the TCP Jacobian and
//! pose at 20 random states, relative error <= 1e-4 (measured: 4e-14, printed with --nocapture).

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3};
use serde_json::Value;
use wksp_operators::sim::dynamics::{GRAVITY, Kinematics};
use wksp_operators::sim::robot::RobotModel;

fn vector(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn matrix(v: &Value) -> DMatrix<f64> {
    let rows: Vec<Vec<f64>> = v.as_array().unwrap().iter().map(vector).collect();
    DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

fn assert_close(what: &str, state: usize, ours: &DMatrix<f64>, theirs: &DMatrix<f64>) -> f64 {
    let err = (ours - theirs).norm() / theirs.norm().max(1e-9);
    assert!(err <= 1e-4, "state {state}: {what} relative error {err:e}\nours {ours}\npinocchio {theirs}");
    err
}

#[test]
fn panda_dynamics_match_pinocchio() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../data/golden/panda_dynamics.json")).unwrap();
    let golden: Value = serde_json::from_str(&text).unwrap();
    let model = RobotModel::panda();
    let tcp = model.frame("panda_tcp").unwrap().clone();
    let states = golden["states"].as_array().unwrap();
    assert_eq!(states.len(), 20);
    let mut worst = 0.0f64;
    for (s, state) in states.iter().enumerate() {
        let (q, qd) = (vector(&state["q"]), vector(&state["qd"]));
        let kin = Kinematics::new(&model, Isometry3::identity(), &q);
        let col = |v: DVector<f64>| DMatrix::from_column_slice(v.len(), 1, v.as_slice());
        worst = worst.max(assert_close("M(q)", s, &kin.mass_matrix(), &matrix(&state["mass_matrix"])));
        worst = worst.max(assert_close("g(q)", s, &col(kin.gravity_torques(GRAVITY)), &col(DVector::from_vec(vector(&state["gravity"])))));
        worst = worst.max(assert_close("C(q, qd) qd", s, &col(kin.coriolis_torques(&qd)), &col(DVector::from_vec(vector(&state["coriolis"])))));
        let jac = kin.jacobian(&tcp);
        worst = worst.max(assert_close("J_tcp", s, &DMatrix::from_iterator(6, model.dof(), jac.iter().copied()), &matrix(&state["tcp_jacobian"])));
        let pose = kin.frame_pose(&tcp);
        let p = DMatrix::from_column_slice(3, 1, pose.translation.vector.as_slice());
        worst = worst.max(assert_close("tcp position", s, &p, &DMatrix::from_column_slice(3, 1, &vector(&state["tcp_position"]))));
        let r: Matrix3<f64> = *pose.rotation.to_rotation_matrix().matrix();
        worst = worst.max(assert_close("tcp rotation", s, &DMatrix::from_iterator(3, 3, r.iter().copied()), &matrix(&state["tcp_rotation"])));
    }
    eprintln!("worst relative error against pinocchio: {worst:e}");
}
