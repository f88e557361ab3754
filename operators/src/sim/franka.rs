//! The Franka Panda in a rapier3d [`Scene`]: a reduced-coordinate multibody built from the
//! URDF model, driven by joint torques from the operational-space controller, with a
//! parallel-jaw gripper.
//!
//! rapier gives the multibody no joint-torque input, so a joint torque τ is applied as +τ about
//! the joint axis on the child link and −τ on the parent (DESIGN.md section 9). M(q), J(q),
//! g(q) and C(q, q̇) q̇ come from [`super::dynamics`] on the same model: rapier builds the links
//! with exactly the model's inertias. Self-contacts are off (adjacent links would collide and
//! freeze the arm); rapier's default joint damping is removed so the model is exact.
//!
//! The fingers are prismatic joints driven by rapier joint motors (implicit, so the 15 g
//! fingers stay stable at 500 Hz) toward half the commanded opening, with at most
//! [`Gripper::max_force`] each. A grasp is physical (finger contacts and friction); because a
//! friction grasp in rapier slips under fast motion, a grasped object is also welded to the
//! hand by a fixed joint while both fingers touch it and the gripper is closing
//! ([`Franka::grasped`]); opening releases it. [`GraspKind::Pivot`] makes that constraint a
//! hinge about the finger axis instead, as a pinch grasp on a long object is: the object can
//! swing under its own weight (BalanceBar's tilt).

use ::nalgebra::{DVector, Isometry3, Matrix6xX, UnitQuaternion, Vector3};
use rapier3d::glamx::Mat3;
use rapier3d::prelude::*;

use super::dynamics::{GRAVITY, Kinematics};
use super::osc::{ArmState, Osc};
use super::robot::{Frame, Geometry, JointKind, RobotModel};
use super::scene::{Look, Scene, colors, from_pose, to_pose, to_vec};

/// Arm joints (the last two of the model's nine are the fingers).
pub const ARM_DOF: usize = 7;
/// The "ready" posture (Franka's default), also the nullspace rest posture.
pub const READY: [f64; ARM_DOF] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];
/// Largest gripper opening (both fingers), m.
pub const MAX_OPENING: f64 = 0.08;

/// Finger motor gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Motor stiffness, N/m.
    pub stiffness: f64,
    /// Motor damping, N s/m.
    pub damping: f64,
    /// Largest force per finger, N (Franka Hand: 70 N continuous).
    pub max_force: f64,
}

impl Default for Gripper {
    fn default() -> Self {
        Self { stiffness: 2000.0, damping: 100.0, max_force: 70.0 }
    }
}

/// The constraint that holds a pinched object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GraspKind {
    /// Fixed to the hand.
    Weld,
    /// Free to turn about the finger axis through the TCP, with viscous friction
    /// `damping` N m s/rad.
    Pivot {
        /// N m s/rad.
        damping: f64,
    },
}

/// What the arm is asked to do: an end-effector (TCP) pose and a gripper opening.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Target TCP pose in the world.
    pub target: Isometry3<f64>,
    /// Target opening between the fingers, m, in [0, MAX_OPENING].
    pub opening: f64,
}

/// The arm in a scene.
pub struct Franka {
    model: RobotModel,
    base: Isometry3<f64>,
    tcp: Frame,
    links: Vec<RigidBodyHandle>,
    /// The arm's multibody and each joint's link id in it, looked up once (every physics step
    /// reads and drives them).
    multibody: MultibodyIndex,
    link_ids: Vec<usize>,
    base_body: RigidBodyHandle,
    fingers: [ColliderHandle; 2],
    /// Controller gains.
    pub osc: Osc,
    /// Gripper gains.
    pub gripper: Gripper,
    /// How a pinched object is held.
    pub grasp_kind: GraspKind,
    grasp: Option<(RigidBodyHandle, ImpulseJointHandle)>,
    graspable: Vec<(RigidBodyHandle, ColliderHandle)>,
}

impl Franka {
    /// Builds the arm with its base at `base` and joints at `q0` (arm) with the gripper open.
    pub fn spawn(scene: &mut Scene, model: RobotModel, base: Isometry3<f64>, q0: &[f64; ARM_DOF]) -> Self {
        let arm_look = Look { color: colors::ARM, hidden: false };
        let hand_look = Look { color: colors::GRIPPER, hidden: false };
        let base_body = scene.physics.bodies.insert(RigidBodyBuilder::fixed().pose(to_pose(&base)));
        for s in &model.base_shapes {
            scene.attach(collider(&s.geometry, &s.pose), base_body, arm_look);
        }
        let mut q = q0.to_vec();
        q.extend([MAX_OPENING / 2.0; 2]);
        let kin = Kinematics::new(&model, base, &q);
        let mut links = Vec::with_capacity(model.dof());
        let mut fingers = Vec::new();
        for (i, j) in model.joints.iter().enumerate() {
            let inertia = &j.inertia;
            let r = inertia.rotational;
            let mat =
                Mat3::from_cols_array(&[r[(0, 0)], r[(1, 0)], r[(2, 0)], r[(0, 1)], r[(1, 1)], r[(2, 1)], r[(0, 2)], r[(1, 2)], r[(2, 2)]].map(|v| v as f32));
            let mprops = MassProperties::with_inertia_matrix(to_vec(&inertia.com), inertia.mass as f32, mat);
            let body =
                scene.physics.bodies.insert(RigidBodyBuilder::dynamic().pose(to_pose(&kin.body_pose(i))).additional_mass_properties(mprops).can_sleep(false));
            let is_hand = i >= ARM_DOF - 1;
            for s in &j.shapes {
                let c = scene.attach(collider(&s.geometry, &s.pose).density(0.0).friction(1.2), body, if is_hand { hand_look } else { arm_look });
                if j.kind == JointKind::Prismatic {
                    fingers.push(c);
                }
            }
            let parent = j.parent.map_or(base_body, |p| links[p]);
            // rapier moves a joint along/about its frame's x axis: turn x onto the URDF axis.
            let align = UnitQuaternion::rotation_between(&Vector3::x(), &j.axis)
                .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI));
            let align = Isometry3::from_parts(Default::default(), align);
            let free = if j.kind == JointKind::Revolute { JointAxesMask::ANG_X } else { JointAxesMask::LIN_X };
            let mut joint = GenericJointBuilder::new(JointAxesMask::all() ^ free)
                .local_frame1(to_pose(&(j.origin * align)))
                .local_frame2(to_pose(&align))
                .contacts_enabled(false)
                .build();
            if j.kind == JointKind::Prismatic {
                let g = Gripper::default();
                joint
                    .set_motor_position(JointAxis::LinX, (MAX_OPENING / 2.0) as f32, g.stiffness as f32, g.damping as f32)
                    .set_motor_max_force(JointAxis::LinX, g.max_force as f32);
                joint.set_limits(JointAxis::LinX, [j.lower as f32, j.upper as f32]);
            }
            scene.physics.multibody_joints.insert(parent, body, joint, true).expect("a tree joint");
            links.push(body);
        }
        let multibody = scene.physics.multibody_joints.rigid_body_link(links[0]).expect("link").multibody;
        let link_ids = links.iter().map(|&h| scene.physics.multibody_joints.rigid_body_link(h).expect("link").id).collect();
        let mut arm = Self {
            tcp: model.frame("panda_tcp").expect("panda_tcp").clone(),
            model,
            base,
            links,
            multibody,
            link_ids,
            base_body,
            fingers: [fingers[0], fingers[1]],
            osc: Osc::default(),
            gripper: Gripper::default(),
            grasp_kind: GraspKind::Weld,
            grasp: None,
            graspable: Vec::new(),
        };
        arm.set_joint_positions(scene, &q);
        let mb = scene.physics.multibody_joints.get_multibody_mut(arm.multibody).expect("multibody");
        mb.set_self_contacts_enabled(false);
        mb.damping_mut().fill(0.0);
        arm
    }

    /// Turns the arm into fixed bodies where it stands and removes its multibody: a scripted
    /// arm that has finished still renders and collides but costs nothing to simulate.
    pub fn freeze(self, scene: &mut Scene) {
        if let Some((_, joint)) = self.grasp {
            scene.physics.impulse_joints.remove(joint, true);
        }
        scene.physics.multibody_joints.remove_multibody_articulations(self.links[0], true);
        for &b in &self.links {
            scene.physics.bodies[b].set_body_type(RigidBodyType::Fixed, true);
        }
    }

    /// The model the arm was built from.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// Base pose.
    pub fn base(&self) -> Isometry3<f64> {
        self.base
    }

    /// Declares bodies the hand may weld to when both fingers touch them.
    pub fn set_graspable(&mut self, scene: &Scene, bodies: &[RigidBodyHandle]) {
        self.graspable = bodies.iter().flat_map(|&b| scene.physics.bodies[b].colliders().iter().map(move |&c| (b, c))).collect();
    }

    /// Joint positions and velocities (9 each: arm, then fingers).
    pub fn joint_state(&self, scene: &Scene) -> (Vec<f64>, Vec<f64>) {
        let mut q = Vec::with_capacity(self.links.len());
        let mut qd = Vec::with_capacity(self.links.len());
        let mb = scene.physics.multibody_joints.get_multibody(self.multibody).expect("multibody");
        for (i, &id) in self.link_ids.iter().enumerate() {
            let link = mb.link(id).expect("link");
            let coords = link.joint().coords();
            q.push(f64::from(if self.model.joints[i].kind == JointKind::Revolute { coords[3] } else { coords[0] }));
            qd.push(f64::from(mb.joint_velocity(link)[0]));
        }
        (q, qd)
    }

    fn set_joint_positions(&mut self, scene: &mut Scene, q: &[f64]) {
        let mb = scene.physics.multibody_joints.get_multibody_mut(self.multibody).expect("multibody");
        // Settles the root type (fixed base: no root dofs) before addressing dofs.
        mb.forward_kinematics(&scene.physics.bodies, true);
        let mut disp = vec![0.0f32; mb.ndofs()];
        for (i, &link_id) in self.link_ids.iter().enumerate() {
            let link = mb.link(link_id).expect("link");
            let coords = link.joint().coords();
            let now = if self.model.joints[i].kind == JointKind::Revolute { coords[3] } else { coords[0] };
            disp[link.assembly_id()] = q[i] as f32 - now;
        }
        mb.apply_displacements(&disp);
        mb.forward_kinematics(&scene.physics.bodies, true);
        mb.update_rigid_bodies(&mut scene.physics.bodies, true);
    }

    /// The TCP pose (between the fingertips; z points out of the hand).
    pub fn tcp_pose(&self, scene: &Scene) -> Isometry3<f64> {
        let (q, _) = self.joint_state(scene);
        Kinematics::new(&self.model, self.base, &q).frame_pose(&self.tcp)
    }

    /// Current opening between the fingers, m.
    pub fn opening(&self, scene: &Scene) -> f64 {
        let (q, _) = self.joint_state(scene);
        q[ARM_DOF] + q[ARM_DOF + 1]
    }

    /// The body welded to the hand, if any.
    pub fn grasped(&self) -> Option<RigidBodyHandle> {
        self.grasp.map(|(b, _)| b)
    }

    /// Whether both fingers touch `collider`.
    pub fn pinching(&self, scene: &Scene, collider: ColliderHandle) -> bool {
        self.fingers.iter().all(|&f| scene.touching(f, collider))
    }

    /// One control step followed by one physics step (a scene with one arm).
    pub fn step(&mut self, scene: &mut Scene, command: &Command) {
        self.control(scene, command);
        scene.step();
    }

    /// One control step without stepping the physics (scenes with several arms control each,
    /// then step once): OSC torques toward `command.target`, finger motors toward
    /// `command.opening`, grasp constraint engaged or released.
    pub fn control(&mut self, scene: &mut Scene, command: &Command) {
        let (q, qd) = self.joint_state(scene);
        let kin = Kinematics::new(&self.model, self.base, &q);
        let tau = self.arm_torques(&kin, &qd, &command.target);
        // Apply τ_i as +τ on link i and −τ on its parent, about the joint's world axis.
        for b in self.links.iter().chain([&self.base_body]) {
            let body = &mut scene.physics.bodies[*b];
            body.reset_forces(false);
            body.reset_torques(false);
        }
        for (i, &t) in tau.iter().enumerate() {
            let j = &self.model.joints[i];
            let axis = to_vec(&(kin.body_pose(i).rotation * j.axis.into_inner())) * t as f32;
            scene.physics.bodies[self.links[i]].add_torque(axis, true);
            let parent = j.parent.map_or(self.base_body, |p| self.links[p]);
            scene.physics.bodies[parent].add_torque(-axis, true);
        }
        let half = (command.opening.clamp(0.0, MAX_OPENING) / 2.0) as f32;
        let mb = scene.physics.multibody_joints.get_multibody_mut(self.multibody).expect("multibody");
        for &id in &self.link_ids[ARM_DOF..] {
            let link = mb.link_mut(id).expect("finger link");
            link.joint.data.set_motor_position(JointAxis::LinX, half, self.gripper.stiffness as f32, self.gripper.damping as f32);
            link.joint.data.set_motor_max_force(JointAxis::LinX, self.gripper.max_force as f32);
        }
        self.update_grasp(scene, command.opening, q[ARM_DOF] + q[ARM_DOF + 1]);
    }

    /// The arm's joint torques (7) at the configuration of `kin` and velocity `qd` (all 9
    /// joints), clamped to the URDF effort limits.
    pub fn arm_torques(&self, kin: &Kinematics, qd: &[f64], target: &Isometry3<f64>) -> Vec<f64> {
        let mass = kin.mass_matrix_block(ARM_DOF);
        let jac_full = kin.jacobian(&self.tcp);
        let jacobian = Matrix6xX::from_iterator(ARM_DOF, jac_full.columns(0, ARM_DOF).iter().copied());
        // g(q) + C(q, q̇) q̇ in one pass: inverse dynamics at zero acceleration under gravity.
        let bias_full = kin.inverse_dynamics(qd, &vec![0.0; qd.len()], GRAVITY);
        let bias = DVector::from_iterator(ARM_DOF, bias_full.iter().take(ARM_DOF).copied());
        let q = kin.positions();
        let state = ArmState { q: &q[..ARM_DOF], qd: &qd[..ARM_DOF], mass: &mass, jacobian: &jacobian, pose: kin.frame_pose(&self.tcp), bias: &bias };
        let tau = self.osc.torques(&state, target, &READY);
        tau.iter().zip(&self.model.joints).map(|(t, j)| t.clamp(-j.effort, j.effort)).collect()
    }

    fn update_grasp(&mut self, scene: &mut Scene, commanded: f64, opening: f64) {
        let closing = commanded + 1e-3 < opening;
        match self.grasp {
            Some((_, joint)) if !closing => {
                scene.physics.impulse_joints.remove(joint, true);
                self.grasp = None;
            }
            None if closing => {
                let hit = self.graspable.iter().find(|(_, c)| self.pinching(scene, *c)).map(|(b, _)| *b);
                if let Some(object) = hit {
                    let hand = self.links[ARM_DOF - 1];
                    let hand_pose = from_pose(scene.physics.bodies[hand].position());
                    let object_pose = from_pose(scene.physics.bodies[object].position());
                    let joint = match self.grasp_kind {
                        GraspKind::Weld => {
                            FixedJointBuilder::new().local_frame1(to_pose(&(hand_pose.inverse() * object_pose))).contacts_enabled(false).build().into()
                        }
                        GraspKind::Pivot { damping } => {
                            // A joint frame at the TCP with x along the finger axis (the TCP's y).
                            let (q, _) = self.joint_state(scene);
                            let tcp = Kinematics::new(&self.model, self.base, &q).frame_pose(&self.tcp);
                            let align =
                                Isometry3::from_parts(Default::default(), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2));
                            let frame = tcp * align;
                            let mut j = GenericJointBuilder::new(JointAxesMask::all() ^ JointAxesMask::ANG_X)
                                .local_frame1(to_pose(&(hand_pose.inverse() * frame)))
                                .local_frame2(to_pose(&(object_pose.inverse() * frame)))
                                .contacts_enabled(false)
                                .build();
                            j.set_motor_velocity(JointAxis::AngX, 0.0, damping as f32);
                            j
                        }
                    };
                    let h = scene.physics.impulse_joints.insert(hand, object, joint, true);
                    self.grasp = Some((object, h));
                }
            }
            _ => {}
        }
    }
}

fn collider(g: &Geometry, pose: &Isometry3<f64>) -> ColliderBuilder {
    match *g {
        Geometry::Box { size } => super::scene::cuboid(size).position(to_pose(pose)),
        // A capsule of the cylinder's radius and overall length: analytic ray casts and
        // contacts (a cylinder goes through GJK in parry), rounded ends on arm links.
        Geometry::Cylinder { radius, length } => {
            let half = ((length / 2.0 - radius).max(0.0)) as f32;
            ColliderBuilder::capsule_z(half, radius as f32).position(to_pose(pose))
        }
        Geometry::Sphere { radius } => ColliderBuilder::ball(radius as f32).position(to_pose(pose)),
    }
}
