//! DrawerRecall (paper section 4, appendix D): a second, scripted robot opens one of three
//! drawers, puts a yellow cube in, and closes it; then the policy's robot must open the drawer
//! that holds the cube. Closed drawers sit under the cabinet's lid, so once the drawer is
//! shut only memory of which one was opened tells them apart.
//!
//! Drawers slide along x on prismatic joints (0 closed, up to 0.15 m open toward the robot);
//! each has a handle post in front of the lid, grasped from above. Success: the cube's drawer
//! open by at least 8 cm, the others shut. Memory error: another drawer opened (5 cm).
//! Control error: the cap reached otherwise.
//!
//! # Schema
//! The manipulation schema ([`super::manipulation`]) plus:
//! | column | type | meaning |
//! |---|---|---|
//! | `privileged.event` | bool | "Is the left robot gripper grasping the yellow block with an open drawer in the scene?" |
//! | `privileged.drawer` | i64 | the drawer that holds the cube (0, 1, 2 from -y to +y) |
//! | `privileged.openings` | f32 x 3 | how far each drawer is open, m |
//! | `privileged.helper_done` | bool | the other robot has finished (the policy's turn) |
//! | `privileged.cube_position` | f32 x 3 | the cube (world, m) |
//! | `privileged.point.event` | f32 x 2 | the cube's drawer handle in the global image, [0, 1] |
//! | `privileged.point.transient` | f32 x 2 | the cube in the global image, [0, 1] |

use ::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use super::Outcome;
use super::manipulation::{self, FrameValue, LinearPlanner, Manipulation, POSE_WIDTH, PrivilegedKind, Recordable, Station, StationConfig, top_down};
use crate::core::error::{Error, Result};
use crate::sim::franka::{Command, Franka, MAX_OPENING, READY};
use crate::sim::robot::RobotModel;
use crate::sim::scene::{Look, colors, cuboid, to_pose};

/// What an episode hides once the drawer is closed, constant within it: the cube's drawer.
pub const HIDDEN_VARIABLE: &str = "privileged.drawer";

/// The paper's labeling parameters for DrawerRecall (appendix C, table "Parameters for VLM Prompting").
pub const LABELING: manipulation::Labeling = manipulation::Labeling {
    tracking_interval: 2,
    sample_rate: 5,
    wksp: crate::stages::events::WkspEventsConfig::paper(15, 1),
    keyframe: crate::stages::events::KeyframeConfig { ignore_before: 100, sample_rate: 15, cooldown: 1300, max_events: 1 },
};

/// The paper's prompts for DrawerRecall (appendix C).
pub const PROMPTS: manipulation::Prompts = manipulation::Prompts {
    task: "open the drawer in which the other robot put the yellow block",
    event: "Is the left robot gripper grasping the yellow block with an open drawer in the scene?",
    event_point: "the drawer that the left robot gripper is opening",
    transient_point: "yellow block",
};

const CUBE: f64 = 0.04;
/// y of the drawers' centres.
const DRAWER_Y: [f64; 3] = [-0.14, 0.0, 0.14];
/// x of a closed drawer's centre.
const DRAWER_X: f64 = 0.54;
const DRAWER_SIZE: f64 = 0.12;
const DRAWER_WALL: f64 = 0.05;
/// The handle post: x offset from the drawer centre, and the grasp height.
const HANDLE_DX: f64 = -(DRAWER_SIZE / 2.0 + 0.015);
const HANDLE_Z: f64 = 0.09;
/// How far the robots pull a drawer open, m.
const PULL: f64 = 0.12;
const OPEN: f64 = 0.08;
const AJAR: f64 = 0.05;
const PRIVILEGED: [(&str, PrivilegedKind); 6] = [
    ("privileged.drawer", PrivilegedKind::Int),
    ("privileged.openings", PrivilegedKind::Floats(3)),
    ("privileged.helper_done", PrivilegedKind::Bool),
    ("privileged.cube_position", PrivilegedKind::Floats(3)),
    ("privileged.point.event", PrivilegedKind::Floats(2)),
    ("privileged.point.transient", PrivilegedKind::Floats(2)),
];

/// DrawerRecall parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DrawerRecallConfig {
    /// Episode cap, policy steps.
    pub max_steps: usize,
    /// Simulation settings.
    pub station: StationConfig,
}

impl Default for DrawerRecallConfig {
    fn default() -> Self {
        Self { max_steps: 700, station: StationConfig::default() }
    }
}

/// The DrawerRecall task.
pub type DrawerRecall = manipulation::ManipulationTask<DrawerRecallConfig>;

/// One DrawerRecall episode.
pub struct DrawerRecallEnv {
    station: Station,
    config: DrawerRecallConfig,
    drawers: [RigidBodyHandle; 3],
    cube: RigidBodyHandle,
    target: usize,
    helper_plan: LinearPlanner,
    helper_home: Isometry3<f64>,
    helper_phase: usize,
    helper_done: bool,
    t: usize,
    planner: Option<LinearPlanner>,
}

impl DrawerRecallEnv {
    fn new(config: &DrawerRecallConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let target = rng.random_range(0..3);
        let mut station = Station::new(&config.station);
        // The cabinet: a lid over the closed drawers and a back wall, fixed.
        let cabinet = station.scene.physics.bodies.insert(RigidBodyBuilder::fixed());
        let wood = Look { color: colors::WOOD, hidden: false };
        let lid_x0 = DRAWER_X - DRAWER_SIZE / 2.0 + 0.015;
        let lid_len = DRAWER_SIZE + 0.03;
        let lid = cuboid(Vector3::new(lid_len, 0.44, 0.015)).translation(Vec3::new((lid_x0 + lid_len / 2.0) as f32, 0.0, 0.068));
        station.scene.attach(lid, cabinet, wood);
        let back = cuboid(Vector3::new(0.015, 0.44, 0.075)).translation(Vec3::new((lid_x0 + lid_len) as f32, 0.0, 0.0375));
        station.scene.attach(back, cabinet, wood);
        let drawers = DRAWER_Y.map(|y| drawer(&mut station, cabinet, y));
        let cube_at = Vector3::new(rng.random_range(0.3..0.36), rng.random_range(-0.36..-0.3), CUBE / 2.0);
        let cube_pose = Isometry3::from_parts(Translation3::from(cube_at), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-0.3..0.3)));
        let cube = station.scene.dynamic_box(Vector3::repeat(CUBE), 0.05, cube_pose, colors::YELLOW).0;
        // The other robot stands to the right (-y), facing +y.
        let base = Isometry3::from_parts(Translation3::new(0.42, -0.58, 0.0), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2));
        let mut helper = Franka::spawn(&mut station.scene, RobotModel::panda(), base, &READY);
        let mut graspable = drawers.to_vec();
        graspable.push(cube);
        helper.set_graspable(&station.scene, &graspable);
        station.arm.set_graspable(&station.scene, &drawers);
        let start = helper.tcp_pose(&station.scene);
        let cfg = station.config().clone();
        let helper_plan = LinearPlanner::new(start, MAX_OPENING, cfg.expert_speed, cfg.fps);
        station.helper = Some((helper, Command { target: start, opening: MAX_OPENING }));
        station.settle(10);
        let mut env = Self {
            station,
            config: config.clone(),
            drawers,
            cube,
            target,
            helper_plan,
            helper_home: start,
            helper_phase: 0,
            helper_done: false,
            t: 0,
            planner: None,
        };
        env.plan_helper();
        env
    }

    /// How far each drawer is open, m.
    pub fn openings(&self) -> [f64; 3] {
        self.drawers.map(|d| DRAWER_X - self.station.scene.pose(d).translation.vector.x)
    }

    /// The drawer holding the cube.
    pub fn target(&self) -> usize {
        self.target
    }

    fn handle(&self, drawer: usize) -> Vector3<f64> {
        let c = self.station.scene.pose(self.drawers[drawer]).translation.vector;
        Vector3::new(c.x + HANDLE_DX, c.y, HANDLE_Z)
    }

    /// Appends the other robot's next phase: open the drawer, put the cube in, close it.
    fn plan_helper(&mut self) {
        let h = self.handle(self.target);
        let at = |x: f64, y: f64, z: f64| Isometry3::from_parts(Translation3::new(x, y, z), top_down(std::f64::consts::FRAC_PI_2));
        let p = &mut self.helper_plan;
        match self.helper_phase {
            0 => {
                pull(p, h, -PULL);
            }
            1 => {
                let cube = self.station.scene.pose(self.cube);
                let centre = self.station.scene.pose(self.drawers[self.target]).translation.vector;
                manipulation::pick_and_place(p, &cube, Vector3::new(centre.x, centre.y, 0.0), 0.15);
                p.then(at(centre.x, centre.y, 0.2), MAX_OPENING, 0);
            }
            2 => {
                pull(p, h, PULL);
                // Back to where it started, out of the policy robot's way.
                p.then(self.helper_home, MAX_OPENING, 0);
            }
            _ => {
                self.helper_done = true;
                if let Some((helper, _)) = self.station.helper.take() {
                    helper.freeze(&mut self.station.scene);
                }
            }
        }
        self.helper_phase += 1;
    }

    fn step_helper(&mut self) {
        if self.helper_done {
            return;
        }
        if self.helper_plan.is_done() {
            self.plan_helper();
            if self.helper_done {
                return;
            }
        }
        let a = self.helper_plan.next_action();
        if let Some((_, command)) = &mut self.station.helper {
            *command = manipulation::command_of(&a, &command.target.rotation);
        }
    }
}

/// Grasp the handle at `handle` from above, move it by `dx` along x, let go and rise.
fn pull(p: &mut LinearPlanner, handle: Vector3<f64>, dx: f64) {
    let at = |x: f64, z: f64| Isometry3::from_parts(Translation3::new(x, handle.y, z), top_down(std::f64::consts::FRAC_PI_2));
    p.then(at(handle.x, 0.2), MAX_OPENING, 0)
        .then(at(handle.x, handle.z), MAX_OPENING, 4)
        .then(at(handle.x, handle.z), 0.0, 6)
        .then(at(handle.x + dx, handle.z), 0.0, 3)
        .then(at(handle.x + dx, handle.z), MAX_OPENING, 5)
        .then(at(handle.x + dx, 0.2), MAX_OPENING, 0);
}

/// A drawer: an open-top tray with a handle post in front, on a prismatic joint to the cabinet.
fn drawer(station: &mut Station, cabinet: RigidBodyHandle, y: f64) -> RigidBodyHandle {
    let pose = Isometry3::translation(DRAWER_X, y, 0.003);
    let body = station.scene.physics.bodies.insert(RigidBodyBuilder::dynamic().pose(to_pose(&pose)).linear_damping(2.0));
    let wood = Look { color: colors::WOOD, hidden: false };
    let (s, w, th) = (DRAWER_SIZE, DRAWER_WALL, 0.01);
    let mut part = |size: Vector3<f64>, at: Vector3<f64>, look: Look| {
        let c = cuboid(size).translation(Vec3::new(at.x as f32, at.y as f32, at.z as f32)).mass(0.1).friction(0.6);
        station.scene.attach(c, body, look);
    };
    part(Vector3::new(s, s, 0.006), Vector3::new(0.0, 0.0, 0.003), wood);
    for sign in [-1.0, 1.0] {
        part(Vector3::new(th, s, w), Vector3::new(sign * (s - th) / 2.0, 0.0, w / 2.0), wood);
        part(Vector3::new(s - 2.0 * th, th, w), Vector3::new(0.0, sign * (s - th) / 2.0, w / 2.0), wood);
    }
    part(Vector3::new(0.02, 0.04, 0.09), Vector3::new(HANDLE_DX, 0.0, 0.075), Look { color: colors::GRAY, hidden: false });
    let mut joint = GenericJointBuilder::new(JointAxesMask::all() ^ JointAxesMask::LIN_X)
        .local_frame1(to_pose(&pose))
        .contacts_enabled(false)
        .limits(JointAxis::LinX, [-0.15, 0.0])
        .build();
    // Sliding friction: a velocity motor toward rest.
    joint.set_motor_velocity(JointAxis::LinX, 0.0, 5.0);
    station.scene.physics.impulse_joints.insert(cabinet, body, joint, true);
    body
}

impl Recordable for DrawerRecallEnv {
    fn station(&self) -> &Station {
        &self.station
    }
    fn t(&self) -> usize {
        self.t
    }
    fn expert_action(&mut self) -> Option<[f32; POSE_WIDTH]> {
        if !self.helper_done {
            // The policy's robot waits at its start while the other robot works.
            let hold = self.planner.get_or_insert_with(|| {
                let s = &self.station;
                LinearPlanner::new(s.arm.tcp_pose(&s.scene), MAX_OPENING, s.config().expert_speed, s.config().fps)
            });
            return Some(hold.next_action());
        }
        if self.helper_phase == 4 {
            let s = &self.station;
            let mut p = LinearPlanner::new(s.arm.tcp_pose(&s.scene), MAX_OPENING, s.config().expert_speed, s.config().fps);
            pull(&mut p, self.handle(self.target), -PULL);
            self.planner = Some(p);
            self.helper_phase += 1;
        }
        let p = self.planner.as_mut()?;
        if p.is_done() {
            return None;
        }
        Some(p.next_action())
    }
    fn apply(&mut self, action: &[f32]) {
        self.step_helper();
        self.station.step(action);
        self.t += 1;
    }
    fn event(&self) -> bool {
        let holding = self.station.helper.as_ref().is_some_and(|(h, _)| h.grasped() == Some(self.cube));
        holding && self.openings().iter().any(|&o| o > AJAR)
    }
    fn privileged(&self) -> Vec<FrameValue> {
        let point = |p: &Vector3<f64>| self.station.point(p);
        let cube = self.station.scene.pose(self.cube).translation.vector;
        vec![
            FrameValue::Int(self.target as i64),
            FrameValue::Floats(self.openings().map(|o| o as f32).to_vec()),
            FrameValue::Bool(self.helper_done),
            FrameValue::Floats(vec![cube.x as f32, cube.y as f32, cube.z as f32]),
            point(&self.handle(self.target)),
            point(&cube),
        ]
    }
    fn finished(&self) -> bool {
        self.t >= self.config.max_steps || (self.helper_done && Recordable::outcome(self) != Outcome::ControlError)
    }
    fn outcome(&self) -> Outcome {
        if !self.helper_done {
            return Outcome::ControlError;
        }
        let o = self.openings();
        let others_ajar = (0..3).any(|d| d != self.target && o[d] > AJAR);
        if others_ajar {
            Outcome::MemoryError
        } else if o[self.target] >= OPEN {
            Outcome::Success
        } else {
            Outcome::ControlError
        }
    }
}

impl Manipulation for DrawerRecallConfig {
    type Episode = DrawerRecallEnv;
    const NAME: &'static str = "drawer-recall";
    const PROMPTS: manipulation::Prompts = PROMPTS;
    const LABELING: manipulation::Labeling = LABELING;
    const HIDDEN_VARIABLE: Option<&'static str> = Some(HIDDEN_VARIABLE);
    const PRIVILEGED: &'static [(&'static str, PrivilegedKind)] = &PRIVILEGED;
    fn station(&self) -> &StationConfig {
        &self.station
    }
    fn max_steps(&self) -> usize {
        self.max_steps
    }
    fn validate(&self) -> Result<()> {
        if self.max_steps == 0 {
            return Err(Error::Config("drawer-recall: max_steps must be positive".into()));
        }
        Ok(())
    }
    fn reset(&self, seed: u64) -> DrawerRecallEnv {
        DrawerRecallEnv::new(self, seed)
    }
}
