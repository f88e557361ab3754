//! BalanceBar (paper section 4, appendix D): lift a 40 cm bar level although its centre of
//! mass is one of three unknown points. The expert first lifts at the middle, which reveals
//! the tilt, sets the bar down, regrasps at the centre of mass and lifts it level; the policy
//! must do the same, remembering the tilt it saw.
//!
//! A pinch on the bar holds it by a hinge about the finger axis ([`GraspKind::Pivot`]), so an
//! off-centre grasp lets the heavy end swing down. A *lift* is a grasp that carries the bar
//! until the gripper is 10 cm up; grasps that slip or let go before that are missed grasps.
//! Success: the second lift is level (tilt below `level_tolerance`). Memory error: the second
//! lift is not level and its grasp was not at the centre of mass (the paper's "right skill,
//! wrong mode": a memoryless policy lifts at the middle again). Control error: otherwise,
//! such as never lifting the bar twice (missed grasps: the paper's "fails to execute a
//! manipulation skill") or a level-less lift at the centre of mass. The episode ends at the
//! second lift or at `max_steps`.
//!
//! # Schema
//! The manipulation schema ([`super::manipulation`]) plus:
//! | column | type | meaning |
//! |---|---|---|
//! | `privileged.event` | bool | "Is the gripper lifting the brown bar straight up from the middle while the bar is still close to the table surface?" |
//! | `privileged.com_offset` | f32 | centre of mass along the bar from its middle, m |
//! | `privileged.tilt` | f32 | the bar's angle to the horizontal, degrees |
//! | `privileged.attempt` | i64 | grasps of the bar so far |
//! | `privileged.bar_position` | f32 x 3 | the bar's middle (world, m) |
//! | `privileged.point.event` | f32 x 2 | the bar's middle in the global image, [0, 1] ("brown balance bar") |
//! | `privileged.point.transient` | f32 x 2 | the same point, tracked ("brown balance bar") |

use ::nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::Vec3;
use rapier3d::prelude::{MassProperties, RigidBodyBuilder, RigidBodyHandle};
use serde::{Deserialize, Serialize};

use super::Outcome;
use super::manipulation::{self, FrameValue, LinearPlanner, Manipulation, POSE_WIDTH, PrivilegedKind, Recordable, Station, StationConfig, top_down};
use crate::core::error::{Error, Result};
use crate::sim::franka::{GraspKind, MAX_OPENING};
use crate::sim::scene::{Look, colors, cuboid, to_pose};

/// The paper's labeling parameters for BalanceBar (appendix C, table "Parameters for VLM Prompting").
pub const LABELING: manipulation::Labeling = manipulation::Labeling {
    tracking_interval: 2,
    sample_rate: 4,
    wksp: crate::stages::events::WkspEventsConfig::paper(16, 1),
    keyframe: crate::stages::events::KeyframeConfig { ignore_before: 22, sample_rate: 2, cooldown: 96, max_events: 1 },
};

/// What an episode hides until the first lift, constant within it: the centre of mass.
pub const HIDDEN_VARIABLE: &str = "privileged.com_offset";

/// The paper's prompts for BalanceBar (appendix C).
pub const PROMPTS: manipulation::Prompts = manipulation::Prompts {
    task: "lift the brown bar so that it stays level",
    event: "Is the gripper lifting the brown bar straight up from the middle while the bar is still close to the table surface?",
    event_point: "brown balance bar",
    transient_point: "brown balance bar",
};

const LENGTH: f64 = 0.4;
const THICK: f64 = 0.03;
const MASS: f64 = 0.5;
/// Grasps within this distance of a point count as "at" it, m.
const AT: f64 = 0.03;
/// The event's "still close to the table": the bar's middle below this height, m, which
/// covers the expert's whole first lift (to 0.15 m). The tilt that reveals the centre of mass
/// develops during the lift (about 7 degrees when the lift starts, 35 after six steps, 43 after
/// ten), so an event that ended at 0.1 m put the median event frame at the lift's first step,
/// where the frame's tokens tell the centre of mass little better than chance (`wksp probe
/// --features tokens.global` on 60 demos: 0.52 there, 1.00 ten steps later; README).
const EVENT_HEIGHT: f64 = 0.16;
const PRIVILEGED: [(&str, PrivilegedKind); 6] = [
    ("privileged.com_offset", PrivilegedKind::Float),
    ("privileged.tilt", PrivilegedKind::Float),
    ("privileged.attempt", PrivilegedKind::Int),
    ("privileged.bar_position", PrivilegedKind::Floats(3)),
    ("privileged.point.event", PrivilegedKind::Floats(2)),
    ("privileged.point.transient", PrivilegedKind::Floats(2)),
];

/// BalanceBar parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BalanceBarConfig {
    /// The possible centres of mass along the bar from its middle, m; one is drawn per episode.
    pub com_offsets: Vec<f64>,
    /// Largest tilt of a level lift, degrees.
    pub level_tolerance: f64,
    /// Viscous friction of the pinch hinge, N m s/rad.
    pub pivot_damping: f64,
    /// Episode cap, policy steps.
    pub max_steps: usize,
    /// Simulation settings.
    pub station: StationConfig,
}

impl Default for BalanceBarConfig {
    fn default() -> Self {
        Self { com_offsets: vec![-0.12, 0.0, 0.12], level_tolerance: 5.0, pivot_damping: 0.05, max_steps: 400, station: StationConfig::default() }
    }
}

/// The BalanceBar task.
pub type BalanceBar = manipulation::ManipulationTask<BalanceBarConfig>;

/// One grasp of the bar.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Attempt {
    /// Where along the bar it was grasped, from the middle, m.
    offset: f64,
    /// Tilt once lifted, degrees (None until lifted).
    lifted_tilt: Option<f64>,
}

/// One BalanceBar episode.
pub struct BalanceBarEnv {
    station: Station,
    config: BalanceBarConfig,
    bar: RigidBodyHandle,
    com: f64,
    attempts: Vec<Attempt>,
    was_held: bool,
    t: usize,
    phase: usize,
    planner: Option<LinearPlanner>,
}

impl BalanceBarEnv {
    fn new(config: &BalanceBarConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let com = config.com_offsets[rng.random_range(0..config.com_offsets.len())];
        let mut station = Station::new(&config.station);
        station.arm.grasp_kind = GraspKind::Pivot { damping: config.pivot_damping };
        let centre = Vector3::new(rng.random_range(0.47..0.53), rng.random_range(-0.03..0.03), THICK / 2.0);
        let yaw = rng.random_range(-0.2..0.2);
        let pose = Isometry3::from_parts(Translation3::from(centre), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw));
        // The bar lies along its y axis; its mass sits off-centre by `com` (a rod's inertia).
        let (ix, iy) = (MASS * LENGTH * LENGTH / 12.0, MASS * THICK * THICK / 6.0);
        let mprops = MassProperties::new(Vec3::new(0.0, com as f32, 0.0), MASS as f32, Vec3::new(ix as f32, iy as f32, ix as f32));
        let body = station.scene.physics.bodies.insert(RigidBodyBuilder::dynamic().pose(to_pose(&pose)).additional_mass_properties(mprops).ccd_enabled(true));
        let size = Vector3::new(THICK, LENGTH, THICK);
        station.scene.attach(cuboid(size).density(0.0).friction(1.0), body, Look { color: colors::BROWN, hidden: false });
        station.arm.set_graspable(&station.scene, &[body]);
        station.settle(10);
        Self { station, config: config.clone(), bar: body, com, attempts: Vec::new(), was_held: false, t: 0, phase: 0, planner: None }
    }

    fn bar_pose(&self) -> Isometry3<f64> {
        self.station.scene.pose(self.bar)
    }

    /// The bar's angle to the horizontal, degrees.
    pub fn tilt(&self) -> f64 {
        let axis = self.bar_pose().rotation * Vector3::y();
        axis.z.abs().asin().to_degrees()
    }

    /// Where along the bar a world point lies, from the middle, m.
    fn along(&self, world: &Vector3<f64>) -> f64 {
        (self.bar_pose().inverse() * Point3::from(*world)).y
    }

    /// The centre of mass along the bar from its middle, m.
    pub fn com_offset(&self) -> f64 {
        self.com
    }

    fn after_physics(&mut self) {
        let tcp = self.station.arm.tcp_pose(&self.station.scene).translation.vector;
        let held = self.station.arm.grasped() == Some(self.bar);
        if held && !self.was_held {
            self.attempts.push(Attempt { offset: self.along(&tcp), lifted_tilt: None });
        }
        self.was_held = held;
        let tilt = self.tilt();
        if let Some(last) = self.attempts.last_mut().filter(|a| held && a.lifted_tilt.is_none() && tcp.z > 0.1) {
            last.lifted_tilt = Some(tilt);
        }
    }

    /// The second grasp that lifted the bar, if any.
    fn second_lift(&self) -> Option<&Attempt> {
        self.attempts.iter().filter(|a| a.lifted_tilt.is_some()).nth(1)
    }

    /// The expert: lift at the middle and set down, then lift at the centre of mass.
    fn plan(&self) -> Option<LinearPlanner> {
        let s = &self.station;
        let cfg = s.config();
        let mut p = LinearPlanner::new(s.arm.tcp_pose(&s.scene), s.arm.opening(&s.scene), cfg.expert_speed, cfg.fps);
        let bar = self.bar_pose();
        let axis = bar.rotation * Vector3::y();
        // Fingers across the bar: top_down(yaw) closes along (sin yaw, -cos yaw), which is
        // perpendicular to the bar's axis at angle a when yaw = a (or a - π). The bar lies near
        // a = π/2, so the yaw is taken in (0, π]: one hand rotation that varies smoothly with
        // the bar's. (Folding into [-π/2, π/2] flipped it by π with the sign of the bar's yaw:
        // two modes of the grasp rotation that a policy cannot tell apart and averages.)
        let a = axis.y.atan2(axis.x);
        let yaw = if a <= 0.0 { a + std::f64::consts::PI } else { a };
        let at = |offset: f64, z: f64| {
            let p = bar * Point3::new(0.0, offset, 0.0);
            Isometry3::from_parts(Translation3::new(p.x, p.y, z), top_down(yaw))
        };
        let grip_z = bar.translation.vector.z;
        match self.phase {
            0 => {
                p.then(at(0.0, 0.12), MAX_OPENING, 0)
                    .then(at(0.0, grip_z), MAX_OPENING, 5)
                    .then(at(0.0, grip_z), 0.0, 6)
                    .then(at(0.0, 0.15), 0.0, 12)
                    .then(at(0.0, grip_z + 0.005), 0.0, 6)
                    .then(at(0.0, grip_z + 0.005), MAX_OPENING, 6)
                    .then(at(0.0, 0.12), MAX_OPENING, 0);
            }
            1 => {
                p.then(at(self.com, 0.12), MAX_OPENING, 0).then(at(self.com, grip_z), MAX_OPENING, 5).then(at(self.com, grip_z), 0.0, 6).then(
                    at(self.com, 0.16),
                    0.0,
                    10,
                );
            }
            _ => return None,
        }
        Some(p)
    }
}

impl Recordable for BalanceBarEnv {
    fn station(&self) -> &Station {
        &self.station
    }
    fn t(&self) -> usize {
        self.t
    }
    fn expert_action(&mut self) -> Option<[f32; POSE_WIDTH]> {
        if self.planner.as_ref().is_none_or(LinearPlanner::is_done) {
            let next = self.plan()?;
            self.planner = Some(next);
            self.phase += 1;
        }
        self.planner.as_mut().map(LinearPlanner::next_action)
    }
    fn apply(&mut self, action: &[f32]) {
        self.station.step(action);
        self.after_physics();
        self.t += 1;
    }
    fn event(&self) -> bool {
        let tcp = self.station.arm.tcp_pose(&self.station.scene).translation.vector;
        let held = self.station.arm.grasped() == Some(self.bar);
        held && self.along(&tcp).abs() < AT && tcp.z > THICK && self.bar_pose().translation.vector.z < EVENT_HEIGHT
    }
    fn privileged(&self) -> Vec<FrameValue> {
        let middle = self.bar_pose().translation.vector;
        let point = self.station.point(&middle);
        vec![
            FrameValue::Float(self.com as f32),
            FrameValue::Float(self.tilt() as f32),
            FrameValue::Int(self.attempts.len() as i64),
            FrameValue::Floats(vec![middle.x as f32, middle.y as f32, middle.z as f32]),
            point.clone(),
            point,
        ]
    }
    fn finished(&self) -> bool {
        self.second_lift().is_some() || self.t >= self.config.max_steps
    }
    fn outcome(&self) -> Outcome {
        match self.second_lift() {
            Some(a) if a.lifted_tilt.is_some_and(|t| t <= self.config.level_tolerance) => Outcome::Success,
            Some(a) if (a.offset - self.com).abs() > AT => Outcome::MemoryError,
            _ => Outcome::ControlError,
        }
    }
}

impl Manipulation for BalanceBarConfig {
    type Episode = BalanceBarEnv;
    const NAME: &'static str = "balance-bar";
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
        if self.com_offsets.is_empty() || self.com_offsets.iter().any(|c| c.abs() > LENGTH / 2.0 - 0.03) {
            return Err(Error::Config(format!(
                "balance-bar: com_offsets must be non-empty and within the bar (|c| <= {}), got {:?}",
                LENGTH / 2.0 - 0.03,
                self.com_offsets
            )));
        }
        Ok(())
    }
    fn reset(&self, seed: u64) -> BalanceBarEnv {
        BalanceBarEnv::new(self, seed)
    }
}
