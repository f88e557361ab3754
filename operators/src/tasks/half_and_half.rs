//! HalfAndHalf (paper section 4, the real task rebuilt in sim): split N ∈ {2, 4} black 4 cm
//! cubes equally into two brown boxes whose walls are too tall for the global camera to see
//! into (a cube inside a box is hidden from the cameras), following the teleoperator's pattern.
//!
//! The pattern makes the next box depend on the start: with 4 cubes the two side cubes go
//! left then right, then the two middle cubes right then left; with 2 cubes (only the middle
//! column) the middle cubes go left then right. Once the side cubes are gone the table looks
//! the same in both starts, so which box comes next is only in the past: a memoryless policy
//! is right half the time, as the paper observes on hardware.
//!
//! Success: every cube in a box and the boxes hold N/2 each. Memory error: a box holds more
//! than N/2 (the wrong box chosen). Control error: the cap reached otherwise (a missed grasp).
//!
//! # Schema
//! The manipulation schema ([`super::manipulation`]) plus:
//! | column | type | meaning |
//! |---|---|---|
//! | `privileged.event` | bool | "Is the black robot gripper above the brown box?" |
//! | `privileged.cubes` | i64 | N, the cubes at the start |
//! | `privileged.in_left` | i64 | cubes in the left box |
//! | `privileged.in_right` | i64 | cubes in the right box |
//! | `privileged.next_box` | i64 | the box the pattern asks for next (0 left, 1 right; -1 when done) |
//! | `privileged.point.event` | f32 x 2 | the gripper (TCP) in the global image, [0, 1] (the event point prompt "robot gripper") |
//! | `privileged.point.transient` | f32 x 2 | the next cube's start position in the image (the paper uses constant start positions) |

use ::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::RigidBodyHandle;
use serde::{Deserialize, Serialize};

use super::Outcome;
use super::manipulation::{self, FrameValue, LinearPlanner, Manipulation, POSE_WIDTH, PrivilegedKind, Recordable, Station, StationConfig};
use crate::core::error::{Error, Result};
use crate::sim::scene::colors;

/// The paper's labeling parameters for HalfAndHalf (appendix C, table "Parameters for VLM Prompting").
pub const LABELING: manipulation::Labeling = manipulation::Labeling {
    tracking_interval: 0,
    sample_rate: 5,
    wksp: crate::stages::events::WkspEventsConfig::paper(75, 4),
    keyframe: crate::stages::events::KeyframeConfig { ignore_before: 50, sample_rate: 5, cooldown: 300, max_events: 4 },
};

/// The paper's prompts for HalfAndHalf (appendix C).
pub const PROMPTS: manipulation::Prompts = manipulation::Prompts {
    task: "split the black cubes equally between the two brown boxes, following the pattern",
    event: "Is the black robot gripper above the brown box?",
    event_point: "robot gripper",
    transient_point: "black cubes",
};

const CUBE: f64 = 0.04;
const BOX_INNER: f64 = 0.14;
const BOX_WALL: f64 = 0.15;
const PRIVILEGED: [(&str, PrivilegedKind); 6] = [
    ("privileged.cubes", PrivilegedKind::Int),
    ("privileged.in_left", PrivilegedKind::Int),
    ("privileged.in_right", PrivilegedKind::Int),
    ("privileged.next_box", PrivilegedKind::Int),
    ("privileged.point.event", PrivilegedKind::Floats(2)),
    ("privileged.point.transient", PrivilegedKind::Floats(2)),
];

/// HalfAndHalf parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HalfAndHalfConfig {
    /// Starts to draw from, uniformly: 2 (middle column) and/or 4 (plus the side cubes).
    pub starts: Vec<usize>,
    /// Episode cap, policy steps.
    pub max_steps: usize,
    /// Simulation settings.
    pub station: StationConfig,
}

impl Default for HalfAndHalfConfig {
    fn default() -> Self {
        Self { starts: vec![2, 4], max_steps: 700, station: StationConfig::default() }
    }
}

/// The HalfAndHalf task.
pub type HalfAndHalf = manipulation::ManipulationTask<HalfAndHalfConfig>;

/// One cube of the pattern: its body, its start, and the box it belongs in (0 left, 1 right).
#[derive(Debug, Clone, Copy)]
struct Slot {
    body: RigidBodyHandle,
    start: Vector3<f64>,
    goal_box: usize,
}

/// One HalfAndHalf episode.
pub struct HalfAndHalfEnv {
    station: Station,
    config: HalfAndHalfConfig,
    boxes: [Vector3<f64>; 2],
    slots: Vec<Slot>,
    /// Box of each placed cube, by slot (None: not in a box yet).
    placed: Vec<Option<usize>>,
    t: usize,
    planner: Option<LinearPlanner>,
}

impl HalfAndHalfEnv {
    fn new(config: &HalfAndHalfConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = config.starts[rng.random_range(0..config.starts.len())];
        let mut station = Station::new(&config.station);
        let jitter = |rng: &mut ChaCha8Rng| Vector3::new(rng.random_range(-0.01..0.01), rng.random_range(-0.01..0.01), 0.0);
        // Left box at +y, right box at -y (as the camera, facing the robot, sees them mirrored).
        let boxes = [Vector3::new(0.5, 0.33, 0.0) + jitter(&mut rng), Vector3::new(0.5, -0.33, 0.0) + jitter(&mut rng)];
        for b in boxes {
            manipulation::open_box(&mut station, b, [BOX_INNER; 2], BOX_WALL, colors::BROWN);
        }
        // Middle column (x 0.42 and 0.56 at y 0) and, with 4 cubes, the side column (y 0.09; the hand is 20 cm wide along its fingers, so the boxes stand clear of it).
        let middle = [Vector3::new(0.42, 0.0, CUBE / 2.0), Vector3::new(0.56, 0.0, CUBE / 2.0)];
        let side = [Vector3::new(0.42, 0.09, CUBE / 2.0), Vector3::new(0.56, 0.09, CUBE / 2.0)];
        let plan: Vec<(Vector3<f64>, usize)> =
            if n == 4 { vec![(side[0], 0), (side[1], 1), (middle[0], 1), (middle[1], 0)] } else { vec![(middle[0], 0), (middle[1], 1)] };
        let slots: Vec<Slot> = plan
            .into_iter()
            .map(|(at, goal_box)| {
                let start = at + jitter(&mut rng);
                let yaw = rng.random_range(-0.3..0.3);
                let pose = Isometry3::from_parts(Translation3::from(start), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw));
                let body = station.scene.dynamic_box(Vector3::repeat(CUBE), 0.05, pose, colors::BLACK).0;
                Slot { body, start, goal_box }
            })
            .collect();
        let bodies: Vec<RigidBodyHandle> = slots.iter().map(|s| s.body).collect();
        station.arm.set_graspable(&station.scene, &bodies);
        station.settle(10);
        Self { station, config: config.clone(), boxes, placed: vec![None; slots.len()], slots, t: 0, planner: None }
    }

    /// N, the cubes at the start.
    pub fn cubes(&self) -> usize {
        self.slots.len()
    }

    /// Cubes in the left and the right box.
    pub fn in_boxes(&self) -> [usize; 2] {
        let count = |b: usize| self.placed.iter().filter(|p| **p == Some(b)).count();
        [count(0), count(1)]
    }

    /// The next slot of the pattern still on the table.
    fn next_slot(&self) -> Option<usize> {
        self.placed.iter().position(Option::is_none)
    }

    fn after_physics(&mut self) {
        for (i, slot) in self.slots.iter().enumerate() {
            if self.placed[i].is_some() || self.station.arm.grasped() == Some(slot.body) {
                continue;
            }
            let p = self.station.scene.pose(slot.body).translation.vector;
            let inside = self.boxes.iter().position(|b| (p.x - b.x).abs() < BOX_INNER / 2.0 && (p.y - b.y).abs() < BOX_INNER / 2.0 && p.z < BOX_WALL);
            if let Some(b) = inside {
                self.placed[i] = Some(b);
                self.station.scene.set_hidden(slot.body, true);
            }
        }
    }

    fn plan(&self) -> Option<LinearPlanner> {
        let i = self.next_slot()?;
        let s = &self.station;
        let cfg = s.config();
        let mut p = LinearPlanner::new(s.arm.tcp_pose(&s.scene), s.arm.opening(&s.scene), cfg.expert_speed, cfg.fps);
        let slot = &self.slots[i];
        // Two drop spots per box so the cubes lie side by side.
        let k = self.in_boxes()[slot.goal_box] as f64;
        let drop = self.boxes[slot.goal_box] + Vector3::new(if k == 0.0 { -CUBE } else { CUBE }, 0.0, 0.0);
        manipulation::pick_and_place(&mut p, &s.scene.pose(slot.body), drop, BOX_WALL + 0.08);
        Some(p)
    }
}

impl Recordable for HalfAndHalfEnv {
    fn station(&self) -> &Station {
        &self.station
    }
    fn t(&self) -> usize {
        self.t
    }
    fn expert_action(&mut self) -> Option<[f32; POSE_WIDTH]> {
        if self.planner.as_ref().is_none_or(LinearPlanner::is_done) {
            self.planner = Some(self.plan()?);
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
        let over = BOX_INNER / 2.0 + 0.01;
        self.boxes.iter().any(|b| (tcp.x - b.x).abs() < over && (tcp.y - b.y).abs() < over && tcp.z > BOX_WALL)
    }
    fn privileged(&self) -> Vec<FrameValue> {
        let point = |p: &Vector3<f64>| self.station.point(p);
        let tcp = self.station.arm.tcp_pose(&self.station.scene).translation.vector;
        let next = self.next_slot();
        let [left, right] = self.in_boxes();
        vec![
            FrameValue::Int(self.cubes() as i64),
            FrameValue::Int(left as i64),
            FrameValue::Int(right as i64),
            FrameValue::Int(next.map_or(-1, |i| self.slots[i].goal_box as i64)),
            point(&tcp),
            point(&next.map_or(self.slots[self.slots.len() - 1].start, |i| self.slots[i].start)),
        ]
    }
    fn finished(&self) -> bool {
        let half = self.cubes() / 2;
        let [l, r] = self.in_boxes();
        l + r == self.cubes() || l > half || r > half || self.t >= self.config.max_steps
    }
    fn outcome(&self) -> Outcome {
        let half = self.cubes() / 2;
        match self.in_boxes() {
            [l, r] if l == half && r == half => Outcome::Success,
            [l, r] if l > half || r > half => Outcome::MemoryError,
            _ => Outcome::ControlError,
        }
    }
}

impl Manipulation for HalfAndHalfConfig {
    type Episode = HalfAndHalfEnv;
    const NAME: &'static str = "half-and-half";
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
        if self.starts.is_empty() || self.starts.iter().any(|n| ![2, 4].contains(n)) {
            return Err(Error::Config(format!("half-and-half: starts must be a non-empty subset of [2, 4], got {:?}", self.starts)));
        }
        Ok(())
    }
    fn reset(&self, seed: u64) -> HalfAndHalfEnv {
        HalfAndHalfEnv::new(self, seed)
    }
}
