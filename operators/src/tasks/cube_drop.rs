//! CubeDrop (paper section 4, appendix D): put exactly `target` (5) cubes into a bowl, then
//! press the green button. A cube in the bowl vanishes from the cameras, and a new cube
//! appears on the table after each placement, so the running count is only in the past.
//!
//! Scene (table top at z = 0, arm base at the origin, x forward): a gray square bowl on the
//! left (+y), a green button near the robot on the left, cubes spawned on the right half.
//! Success iff the button is pressed with exactly `target` cubes in the bowl. Failure classes:
//! memory error = the button pressed with another count, or a cube beyond `target` placed;
//! control error = the episode cap reached otherwise (a missed grasp or drop).
//!
//! # Schema
//! The manipulation schema ([`super::manipulation`]) plus:
//! | column | type | meaning |
//! |---|---|---|
//! | `privileged.event` | bool | "Is the black gripper above the gray bowl?" |
//! | `privileged.cubes_in_bowl` | i64 | cubes placed so far |
//! | `privileged.button_pressed` | bool | the button is pressed this frame |
//! | `privileged.cube_position` | f32 x 3 | the cube on the table (world, m) |
//! | `privileged.bowl_position` | f32 x 3 | the bowl's centre on the table |
//! | `privileged.point.event` | f32 x 2 | the bowl in the global image, [0, 1] (the event point prompt) |
//! | `privileged.point.transient` | f32 x 2 | the table cube in the global image, [0, 1] |

use ::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::RigidBodyHandle;
use serde::{Deserialize, Serialize};

use super::Outcome;
use super::manipulation::{self, FrameValue, LinearPlanner, Manipulation, POSE_WIDTH, PrivilegedKind, Recordable, Station, StationConfig, top_down};
use crate::core::error::{Error, Result};
use crate::sim::scene::colors;

/// The paper's labeling parameters for CubeDrop (appendix C, table "Parameters for VLM Prompting").
pub const LABELING: manipulation::Labeling = manipulation::Labeling {
    tracking_interval: 2,
    sample_rate: 5,
    wksp: crate::stages::events::WkspEventsConfig::paper(20, 5),
    keyframe: crate::stages::events::KeyframeConfig { ignore_before: 0, sample_rate: 5, cooldown: 30, max_events: 5 },
};

/// The paper's prompts for CubeDrop (appendix C).
pub const PROMPTS: manipulation::Prompts = manipulation::Prompts {
    task: "put exactly 5 yellow blocks into the gray bowl, then press the green button",
    event: "Is the black gripper above the gray bowl?",
    event_point: "gray bowl",
    transient_point: "yellow block",
};

const CUBE: f64 = 0.04;
const BOWL_INNER: f64 = 0.16;
const BOWL_WALL: f64 = 0.05;
const BUTTON: [f64; 3] = [0.07, 0.07, 0.02];
const PRIVILEGED: [(&str, PrivilegedKind); 6] = [
    ("privileged.cubes_in_bowl", PrivilegedKind::Int),
    ("privileged.button_pressed", PrivilegedKind::Bool),
    ("privileged.cube_position", PrivilegedKind::Floats(3)),
    ("privileged.bowl_position", PrivilegedKind::Floats(3)),
    ("privileged.point.event", PrivilegedKind::Floats(2)),
    ("privileged.point.transient", PrivilegedKind::Floats(2)),
];

/// CubeDrop parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CubeDropConfig {
    /// Cubes to put in the bowl (the paper: 5).
    pub target: usize,
    /// Episode cap, policy steps.
    pub max_steps: usize,
    /// Simulation settings.
    pub station: StationConfig,
}

impl Default for CubeDropConfig {
    fn default() -> Self {
        Self { target: 5, max_steps: 900, station: StationConfig::default() }
    }
}

/// The CubeDrop task.
pub type CubeDrop = manipulation::ManipulationTask<CubeDropConfig>;

/// One CubeDrop episode.
pub struct CubeDropEnv {
    station: Station,
    config: CubeDropConfig,
    rng: ChaCha8Rng,
    bowl: Vector3<f64>,
    button: Vector3<f64>,
    cube: RigidBodyHandle,
    placed: Vec<RigidBodyHandle>,
    pressed: bool,
    pressed_with: Option<usize>,
    t: usize,
    planner: Option<LinearPlanner>,
}

impl CubeDropEnv {
    fn new(config: &CubeDropConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut station = Station::new(&config.station);
        let bowl = Vector3::new(rng.random_range(0.5..0.58), rng.random_range(0.2..0.26), 0.0);
        let button = Vector3::new(rng.random_range(0.3..0.36), rng.random_range(0.3..0.36), 0.0);
        manipulation::open_box(&mut station, bowl, [BOWL_INNER; 2], BOWL_WALL, colors::GRAY);
        station.scene.fixed_box(Vector3::from(BUTTON), Isometry3::translation(button.x, button.y, BUTTON[2] / 2.0), colors::GREEN);
        let cube = spawn_cube(&mut station, &mut rng);
        station.arm.set_graspable(&station.scene, &[cube]);
        station.settle(10);
        Self { station, config: config.clone(), rng, bowl, button, cube, placed: Vec::new(), pressed: false, pressed_with: None, t: 0, planner: None }
    }

    /// Cubes in the bowl.
    pub fn count(&self) -> usize {
        self.placed.len()
    }

    /// The cubes in the bowl (hidden from the cameras).
    pub fn placed(&self) -> &[RigidBodyHandle] {
        &self.placed
    }

    /// The station, mutable (tests and tools that change what the camera sees).
    pub fn station_mut(&mut self) -> &mut Station {
        &mut self.station
    }

    fn cube_pose(&self) -> Isometry3<f64> {
        self.station.scene.pose(self.cube)
    }

    /// Counts a released cube that came to rest inside the bowl, hides it and spawns the next.
    fn after_physics(&mut self) {
        let p = self.cube_pose().translation.vector;
        // Inside the bowl's walls (possibly resting on an earlier cube).
        let inside = (p.x - self.bowl.x).abs() < BOWL_INNER / 2.0 && (p.y - self.bowl.y).abs() < BOWL_INNER / 2.0 && p.z < BOWL_WALL + CUBE;
        if inside && self.station.arm.grasped() != Some(self.cube) {
            self.station.scene.set_hidden(self.cube, true);
            self.placed.push(self.cube);
            self.cube = spawn_cube(&mut self.station, &mut self.rng);
            self.station.arm.set_graspable(&self.station.scene, &[self.cube]);
        }
        let tcp = self.station.arm.tcp_pose(&self.station.scene).translation.vector;
        let on_button = (tcp.x - self.button.x).abs() < BUTTON[0] / 2.0 && (tcp.y - self.button.y).abs() < BUTTON[1] / 2.0;
        self.pressed = on_button && tcp.z < BUTTON[2] + 0.012;
        if self.pressed && self.pressed_with.is_none() {
            self.pressed_with = Some(self.count());
        }
    }

    /// The expert's plan for what is left: the next cube, or the button.
    fn plan(&self) -> LinearPlanner {
        let s = &self.station;
        let cfg = s.config();
        let start = s.arm.tcp_pose(&s.scene);
        let mut p = LinearPlanner::new(start, s.arm.opening(&s.scene), cfg.expert_speed, cfg.fps);
        let at = |x: f64, y: f64, z: f64, yaw: f64| Isometry3::from_parts(Translation3::new(x, y, z), top_down(yaw));
        if self.count() < self.config.target {
            // Drop spots spread over the bowl so that cubes do not stack.
            let spots = [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0), (0.0, 0.0)];
            let (sx, sy) = spots[self.count() % spots.len()];
            manipulation::pick_and_place(&mut p, &self.cube_pose(), self.bowl + Vector3::new(sx * CUBE, sy * CUBE, 0.0), 0.13);
        } else {
            let b = self.button;
            p.then(at(b.x, b.y, 0.12, 0.0), 0.0, 0).then(at(b.x, b.y, BUTTON[2] - 0.01, 0.0), 0.0, 6).then(at(b.x, b.y, 0.12, 0.0), 0.0, 0);
        }
        p
    }
}

fn spawn_cube(station: &mut Station, rng: &mut ChaCha8Rng) -> RigidBodyHandle {
    let x = rng.random_range(0.38..0.6);
    let y = rng.random_range(-0.25..-0.02);
    let yaw = rng.random_range(-0.7..0.7);
    let pose = Isometry3::from_parts(Translation3::new(x, y, CUBE / 2.0), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw));
    station.scene.dynamic_box(Vector3::repeat(CUBE), 0.05, pose, colors::YELLOW).0
}

impl Recordable for CubeDropEnv {
    fn station(&self) -> &Station {
        &self.station
    }
    fn t(&self) -> usize {
        self.t
    }
    fn expert_action(&mut self) -> Option<[f32; POSE_WIDTH]> {
        if self.planner.as_ref().is_none_or(LinearPlanner::is_done) {
            if self.pressed_with.is_some() {
                return None;
            }
            self.planner = Some(self.plan());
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
        let over = BOWL_INNER / 2.0 + 0.01;
        (tcp.x - self.bowl.x).abs() < over && (tcp.y - self.bowl.y).abs() < over && tcp.z > BOWL_WALL
    }
    fn privileged(&self) -> Vec<FrameValue> {
        let cube = self.cube_pose().translation.vector;
        let point = |p: &Vector3<f64>| self.station.point(p);
        let v3 = |p: &Vector3<f64>| FrameValue::Floats(vec![p.x as f32, p.y as f32, p.z as f32]);
        vec![
            FrameValue::Int(self.count() as i64),
            FrameValue::Bool(self.pressed),
            v3(&cube),
            v3(&self.bowl),
            point(&(self.bowl + Vector3::new(0.0, 0.0, BOWL_WALL / 2.0))),
            point(&cube),
        ]
    }
    fn finished(&self) -> bool {
        self.pressed_with.is_some() || self.count() > self.config.target || self.t >= self.config.max_steps
    }
    fn outcome(&self) -> Outcome {
        match self.pressed_with {
            Some(n) if n == self.config.target => Outcome::Success,
            Some(_) => Outcome::MemoryError,
            None if self.count() > self.config.target => Outcome::MemoryError,
            None => Outcome::ControlError,
        }
    }
}

impl Manipulation for CubeDropConfig {
    type Episode = CubeDropEnv;
    const NAME: &'static str = "cube-drop";
    const PROMPTS: manipulation::Prompts = PROMPTS;
    const LABELING: manipulation::Labeling = LABELING;
    const PRIVILEGED: &'static [(&'static str, PrivilegedKind)] = &PRIVILEGED;
    fn station(&self) -> &StationConfig {
        &self.station
    }
    fn max_steps(&self) -> usize {
        self.max_steps
    }
    fn validate(&self) -> Result<()> {
        if self.target == 0 || self.max_steps == 0 {
            return Err(Error::Config("cube-drop: target and max_steps must be positive".into()));
        }
        Ok(())
    }
    fn reset(&self, seed: u64) -> CubeDropEnv {
        CubeDropEnv::new(self, seed)
    }
    fn description(&self) -> String {
        PROMPTS.task.replace("5", &self.target.to_string())
    }
}
