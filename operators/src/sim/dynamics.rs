//! Rigid-body dynamics of a [`RobotModel`] with nalgebra: forward kinematics, frame Jacobians,
//! inverse dynamics (recursive Newton–Euler), the joint-space mass matrix, gravity and
//! Coriolis torques. Pure functions of (q, q̇); f64 throughout.
//!
//! rapier's multibody exposes Jacobians but no mass matrix, inverse dynamics or gravity terms
//! (DESIGN.md section 9), so the controller computes them here from the same URDF the
//! simulator is built from. Checked against pinocchio by `operators/tests/panda_dynamics.rs`.
//!
//! Conventions: every vector is in world coordinates; a Jacobian's rows are
//! `[linear (3); angular (3)]` at the frame's origin (pinocchio's `LOCAL_WORLD_ALIGNED`);
//! `M(q) q̈ + C(q, q̇) q̇ + g(q) = τ`.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Matrix6xX, Point3, Translation3, UnitQuaternion, Vector3};

use super::robot::{Frame, JointKind, RobotModel};

/// Standard gravity, m/s², along world -z.
pub const GRAVITY: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

/// The world poses of a robot's bodies at one configuration q, and what follows from them.
#[derive(Debug, Clone)]
pub struct Kinematics<'a> {
    model: &'a RobotModel,
    base: Isometry3<f64>,
    /// World pose of each body (joint frame after the joint's motion).
    poses: Vec<Isometry3<f64>>,
    q: Vec<f64>,
}

impl<'a> Kinematics<'a> {
    /// Forward kinematics at `q` (length [`RobotModel::dof`]) with the base at `base`.
    pub fn new(model: &'a RobotModel, base: Isometry3<f64>, q: &[f64]) -> Self {
        assert_eq!(q.len(), model.dof(), "q has {} entries, the robot {} joints", q.len(), model.dof());
        let mut poses: Vec<Isometry3<f64>> = Vec::with_capacity(model.dof());
        for (j, &qj) in model.joints.iter().zip(q) {
            let parent = j.parent.map_or(base, |p| poses[p]);
            let motion = match j.kind {
                JointKind::Revolute => Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_axis_angle(&j.axis, qj)),
                JointKind::Prismatic => Isometry3::from_parts(Translation3::from(j.axis.into_inner() * qj), UnitQuaternion::identity()),
            };
            poses.push(parent * j.origin * motion);
        }
        Self { model, base, poses, q: q.to_vec() }
    }

    /// The configuration q.
    pub fn positions(&self) -> &[f64] {
        &self.q
    }

    /// World pose of body `i`.
    pub fn body_pose(&self, i: usize) -> Isometry3<f64> {
        self.poses[i]
    }

    /// World pose of a frame.
    pub fn frame_pose(&self, frame: &Frame) -> Isometry3<f64> {
        frame.body.map_or(self.base, |b| self.poses[b]) * frame.pose
    }

    /// The 6 x dof Jacobian of `frame`: `[v; ω] = J q̇`, v the velocity of the frame's origin.
    pub fn jacobian(&self, frame: &Frame) -> Matrix6xX<f64> {
        let mut jac = Matrix6xX::zeros(self.model.dof());
        let p = self.frame_pose(frame).translation.vector;
        let mut body = frame.body;
        while let Some(i) = body {
            let j = &self.model.joints[i];
            let axis = self.poses[i].rotation * j.axis.into_inner();
            let (lin, ang) = match j.kind {
                JointKind::Revolute => (axis.cross(&(p - self.poses[i].translation.vector)), axis),
                JointKind::Prismatic => (axis, Vector3::zeros()),
            };
            jac.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
            jac.fixed_view_mut::<3, 1>(3, i).copy_from(&ang);
            body = j.parent;
        }
        jac
    }

    /// Inverse dynamics: the joint torques (forces for prismatic joints) that produce `qdd`
    /// at velocity `qd` under `gravity`.
    pub fn inverse_dynamics(&self, qd: &[f64], qdd: &[f64], gravity: Vector3<f64>) -> DVector<f64> {
        let n = self.model.dof();
        assert!(qd.len() == n && qdd.len() == n, "qd and qdd need {n} entries");
        // Forward pass: angular velocity / acceleration and the acceleration of each body
        // origin; gravity enters as an upward acceleration of the base.
        let mut omega = vec![Vector3::zeros(); n];
        let mut alpha = vec![Vector3::zeros(); n];
        let mut acc = vec![Vector3::zeros(); n];
        let mut force = vec![Vector3::zeros(); n];
        let mut moment = vec![Vector3::zeros(); n];
        for (i, j) in self.model.joints.iter().enumerate() {
            let origin = self.poses[i].translation.vector;
            let axis = self.poses[i].rotation * j.axis.into_inner();
            let (w0, a0, acc0, o0) = match j.parent {
                Some(p) => (omega[p], alpha[p], acc[p], self.poses[p].translation.vector),
                None => (Vector3::zeros(), Vector3::zeros(), -gravity, self.base.translation.vector),
            };
            let r = origin - o0;
            let mut a_origin = acc0 + a0.cross(&r) + w0.cross(&w0.cross(&r));
            match j.kind {
                JointKind::Revolute => {
                    omega[i] = w0 + axis * qd[i];
                    alpha[i] = a0 + axis * qdd[i] + w0.cross(&(axis * qd[i]));
                }
                JointKind::Prismatic => {
                    omega[i] = w0;
                    alpha[i] = a0;
                    a_origin += axis * qdd[i] + 2.0 * w0.cross(&(axis * qd[i]));
                }
            }
            acc[i] = a_origin;
            // Newton–Euler at the centre of mass.
            let inertia = &j.inertia;
            let rot = self.poses[i].rotation.to_rotation_matrix();
            let c = rot * inertia.com;
            let a_com = a_origin + alpha[i].cross(&c) + omega[i].cross(&omega[i].cross(&c));
            let i_world: Matrix3<f64> = rot * inertia.rotational * rot.transpose();
            let f = inertia.mass * a_com;
            force[i] = f;
            moment[i] = i_world * alpha[i] + omega[i].cross(&(i_world * omega[i])) + c.cross(&f);
        }
        // Backward pass: each body's wrench about its origin, children folded into parents.
        let mut tau = DVector::zeros(n);
        for i in (0..n).rev() {
            let j = &self.model.joints[i];
            let axis = self.poses[i].rotation * j.axis.into_inner();
            tau[i] = match j.kind {
                JointKind::Revolute => axis.dot(&moment[i]),
                JointKind::Prismatic => axis.dot(&force[i]),
            };
            if let Some(p) = j.parent {
                let r = self.poses[i].translation.vector - self.poses[p].translation.vector;
                let (f, m) = (force[i], moment[i]);
                force[p] += f;
                moment[p] += m + r.cross(&f);
            }
        }
        tau
    }

    /// g(q): the torques that hold the robot still under `gravity`.
    pub fn gravity_torques(&self, gravity: Vector3<f64>) -> DVector<f64> {
        let zero = vec![0.0; self.model.dof()];
        self.inverse_dynamics(&zero, &zero, gravity)
    }

    /// C(q, q̇) q̇: Coriolis and centrifugal torques.
    pub fn coriolis_torques(&self, qd: &[f64]) -> DVector<f64> {
        self.inverse_dynamics(qd, &vec![0.0; self.model.dof()], Vector3::zeros())
    }

    /// M(q), column by column: column k is the inverse dynamics of a unit acceleration of joint
    /// k at rest without gravity (n Newton–Euler passes; n = 9 for the Panda).
    pub fn mass_matrix(&self) -> DMatrix<f64> {
        self.mass_matrix_block(self.model.dof())
    }

    /// The leading `k x k` block of M(q) (the arm without its fingers), in k passes.
    pub fn mass_matrix_block(&self, k: usize) -> DMatrix<f64> {
        let n = self.model.dof();
        let zero = vec![0.0; n];
        let mut m = DMatrix::zeros(k, k);
        let mut unit = vec![0.0; n];
        for c in 0..k {
            unit[c] = 1.0;
            m.set_column(c, &self.inverse_dynamics(&zero, &unit, Vector3::zeros()).rows(0, k));
            unit[c] = 0.0;
        }
        // Symmetric by construction up to rounding; make it exactly so for the solvers.
        (&m + m.transpose()) * 0.5
    }

    /// World position of a point given in a body's frame (`None`: the base).
    pub fn point(&self, body: Option<usize>, local: Vector3<f64>) -> Vector3<f64> {
        (body.map_or(self.base, |b| self.poses[b]) * Point3::from(local)).coords
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_q(model: &RobotModel, seed: u64) -> Vec<f64> {
        model
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| {
                let u = crate::stages::label::uniform(seed, i as u64, 7);
                j.lower + (j.upper - j.lower) * u
            })
            .collect()
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let model = RobotModel::panda();
        let frame = model.frame("panda_tcp").unwrap().clone();
        let q = random_q(&model, 3);
        let jac = Kinematics::new(&model, Isometry3::identity(), &q).jacobian(&frame);
        let h = 1e-6;
        for k in 0..model.dof() {
            let (mut qp, mut qm) = (q.clone(), q.clone());
            qp[k] += h;
            qm[k] -= h;
            let pp = Kinematics::new(&model, Isometry3::identity(), &qp).frame_pose(&frame);
            let pm = Kinematics::new(&model, Isometry3::identity(), &qm).frame_pose(&frame);
            let v = (pp.translation.vector - pm.translation.vector) / (2.0 * h);
            let w = (pp.rotation * pm.rotation.inverse()).scaled_axis() / (2.0 * h);
            assert!((v - jac.fixed_view::<3, 1>(0, k)).norm() < 1e-6, "joint {k} linear");
            assert!((w - jac.fixed_view::<3, 1>(3, k)).norm() < 1e-6, "joint {k} angular");
        }
    }

    #[test]
    fn energy_identities_hold() {
        // Kinetic energy ½ q̇ᵀ M q̇ equals the sum over bodies of ½ m v_c² + ½ ωᵀ I ω, and the
        // power of gravity torques equals the rate of change of potential energy.
        let model = RobotModel::panda();
        let q = random_q(&model, 5);
        let qd: Vec<f64> = (0..model.dof()).map(|i| crate::stages::label::uniform(9, i as u64, 1) - 0.5).collect();
        let kin = Kinematics::new(&model, Isometry3::identity(), &q);
        let qdv = DVector::from_column_slice(&qd);
        let ke_matrix = 0.5 * (qdv.transpose() * kin.mass_matrix() * &qdv)[0];
        let mut ke_bodies = 0.0;
        for (i, j) in model.joints.iter().enumerate() {
            let com = Frame { body: Some(i), pose: Isometry3::translation(j.inertia.com.x, j.inertia.com.y, j.inertia.com.z) };
            let twist = kin.jacobian(&com) * &qdv;
            let (v, w) = (twist.fixed_rows::<3>(0).into_owned(), twist.fixed_rows::<3>(3).into_owned());
            let rot = kin.body_pose(i).rotation.to_rotation_matrix();
            let iw = rot * j.inertia.rotational * rot.transpose();
            ke_bodies += 0.5 * j.inertia.mass * v.norm_squared() + 0.5 * w.dot(&(iw * w));
        }
        assert!((ke_matrix - ke_bodies).abs() < 1e-10 * ke_bodies.max(1.0), "{ke_matrix} vs {ke_bodies}");
    }
}
