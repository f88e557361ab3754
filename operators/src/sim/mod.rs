//! The simulator: a Franka Panda in a rapier3d world under operational-space control, a
//! ray-cast camera, and the manipulation tasks' scenes.
//!
//! - [`robot`]: the URDF as a kinematic tree (fixed links merged).
//! - [`dynamics`]: forward kinematics, Jacobians, inverse dynamics, M(q), g(q), C(q, q̇) q̇.
//! - [`osc`]: the operational-space controller (gains, pure torque function) and 6D rotations.
//! - [`scene`]: the rapier world, props and the camera's looks.
//! - [`franka`]: the arm as a rapier multibody under torque control, with the gripper.
//! - [`camera`]: the pinhole camera: ray-cast RGB and depth, projection to pixels, PNG.

pub mod camera;
pub mod dynamics;
pub mod franka;
pub mod osc;
pub mod robot;
pub mod scene;
