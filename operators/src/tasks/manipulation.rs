//! What every Franka task shares: the simulated station (table, arm, cameras), the 10-number
//! pose format of observations and actions, the 20 Hz policy step over 500 Hz physics, a
//! linear motion planner for scripted experts, and the recorder that turns an expert episode
//! into frames.
//!
//! # Schema (every manipulation task)
//! | column | type | meaning |
//! |---|---|---|
//! | `observation.state` | f32 x 10 | TCP position (m, world), TCP rotation as 6D (first two columns), gripper opening (m) |
//! | `observation.images.global` | image (PNG) | the fixed global camera, `image_size` square |
//! | `observation.images.wrist` | image (PNG) | the wrist camera, when enabled |
//! | `action` | f32 x 10 | absolute target: TCP position, 6D rotation (Gram–Schmidt on use), opening |
//! | `privileged.event` | bool | the task's event question answered from simulator state |
//! | `privileged.*` | per task | object poses, counts, pixel positions of each prompt's object |

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use ::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use arrow::array::RecordBatch;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use serde::{Deserialize, Serialize};

use super::recorder::FrameRecorder;
pub use super::recorder::FrameValue;
use super::{Demonstration, Env, Outcome, Task, TaskSpec, episode_seed};
use crate::core::error::{Error, Result};
use crate::core::schema::{self, ACTION, IMAGE_GLOBAL, IMAGE_WRIST, OBSERVATION_STATE, PRIVILEGED_EVENT};
use crate::sim::camera::{Camera, Image, Intrinsics};
use crate::sim::franka::{Command, Franka, MAX_OPENING, READY};
use crate::sim::osc::{rotation_from_6d, rotation_to_6d};
use crate::sim::robot::RobotModel;
use crate::sim::scene::{Scene, colors};
use crate::stages::events::{KeyframeConfig, WkspEventsConfig};

/// Width of `observation.state` and `action`.
pub const POSE_WIDTH: usize = 10;

/// Simulation settings shared by the manipulation tasks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StationConfig {
    /// Physics and control rate, Hz (>= 500 keeps the OSC loop stable at its gains).
    pub physics_hz: u32,
    /// Policy (frame) rate, Hz; must divide `physics_hz`.
    pub fps: u32,
    /// Square image side, pixels (64 .. 224).
    pub image_size: usize,
    /// Also render the wrist camera.
    pub wrist_camera: bool,
    /// The expert's TCP speed, m/s.
    pub expert_speed: f64,
}

impl Default for StationConfig {
    fn default() -> Self {
        Self { physics_hz: 500, fps: 20, image_size: 64, wrist_camera: false, expert_speed: 0.3 }
    }
}

impl StationConfig {
    /// Checks the rates and the image size.
    pub fn validate(&self) -> Result<()> {
        if self.fps == 0 || self.physics_hz < 100 || !self.physics_hz.is_multiple_of(self.fps) {
            return Err(Error::Config(format!("station: physics_hz ({}) must be >= 100 and a multiple of fps ({})", self.physics_hz, self.fps)));
        }
        if !(16..=224).contains(&self.image_size) {
            return Err(Error::Config(format!("station: image_size {} outside 16..=224", self.image_size)));
        }
        // Written so that NaN fails too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(self.expert_speed > 0.0) {
            return Err(Error::Config("station: expert_speed must be positive".into()));
        }
        Ok(())
    }
}

/// A pointing-down TCP rotation with the fingers opening along `yaw` (radians about world z).
pub fn top_down(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
}

/// The 10 numbers of a TCP pose and opening.
pub fn pose_vector(pose: &Isometry3<f64>, opening: f64) -> [f32; POSE_WIDTH] {
    let t = pose.translation.vector;
    let r = rotation_to_6d(&pose.rotation);
    [t.x, t.y, t.z, r[0], r[1], r[2], r[3], r[4], r[5], opening].map(|v| v as f32)
}

/// The arm command an action row asks for (rotation by Gram–Schmidt; a degenerate rotation
/// keeps `fallback`'s).
pub fn command_of(action: &[f32], fallback: &UnitQuaternion<f64>) -> Command {
    let a: Vec<f64> = action.iter().map(|&v| f64::from(v)).collect();
    let rotation = rotation_from_6d(&a[3..9]).unwrap_or(*fallback);
    Command { target: Isometry3::from_parts(Translation3::new(a[0], a[1], a[2]), rotation), opening: a[9].clamp(0.0, MAX_OPENING) }
}

/// The station: a table with the arm at the origin of its top (z = 0), a global camera in front
/// looking back at the workspace, and the optional wrist camera.
pub struct Station {
    /// The physics scene.
    pub scene: Scene,
    /// The arm.
    pub arm: Franka,
    /// The global camera.
    pub camera: Camera,
    /// A second, scripted arm and its current command (DrawerRecall's other robot).
    pub helper: Option<(Franka, Command)>,
    config: StationConfig,
    substeps: usize,
    last: Command,
}

impl Station {
    /// An empty station: the table and the arm at its ready posture, gripper open.
    pub fn new(config: &StationConfig) -> Self {
        let mut scene = Scene::new(1.0 / f64::from(config.physics_hz));
        scene.fixed_box(Vector3::new(1.6, 1.4, 0.04), Isometry3::translation(0.3, 0.0, -0.02), colors::TABLE);
        scene.fixed_box(Vector3::new(6.0, 6.0, 0.02), Isometry3::translation(0.0, 0.0, -0.75), colors::FLOOR);
        let arm = Franka::spawn(&mut scene, RobotModel::panda(), Isometry3::identity(), &READY);
        // In front of the table, looking back down at the workspace (x 0.3 .. 0.65, |y| < 0.35).
        let k = Intrinsics::from_fov(config.image_size, config.image_size, 58.0);
        let camera = Camera::look_at(k, Vector3::new(1.05, 0.0, 0.62), Vector3::new(0.45, 0.0, 0.0), Vector3::z());
        let start = arm.tcp_pose(&scene);
        let substeps = (config.physics_hz / config.fps) as usize;
        Self { scene, arm, camera, helper: None, config: config.clone(), substeps, last: Command { target: start, opening: MAX_OPENING } }
    }

    /// Lets the props settle with the arm holding still (call after adding them).
    pub fn settle(&mut self, steps: usize) {
        for _ in 0..steps {
            let c = self.last;
            self.physics_step(&c);
        }
    }

    /// The current `observation.state`.
    pub fn observation(&self) -> [f32; POSE_WIDTH] {
        pose_vector(&self.arm.tcp_pose(&self.scene), self.arm.opening(&self.scene))
    }

    /// Applies one action row for one policy step (`physics_hz / fps` physics steps). A row
    /// with a non-finite number (a diverged policy) keeps the previous command, so the arm
    /// holds instead of the physics blowing up.
    pub fn step(&mut self, action: &[f32]) {
        let finite = action.len() >= POSE_WIDTH && action.iter().all(|v| v.is_finite());
        let command = if finite { command_of(action, &self.last.target.rotation) } else { self.last };
        self.last = command;
        for _ in 0..self.substeps {
            self.physics_step(&command);
        }
    }

    fn physics_step(&mut self, command: &Command) {
        self.arm.control(&mut self.scene, command);
        if let Some((helper, c)) = &mut self.helper {
            helper.control(&mut self.scene, c);
        }
        self.scene.step();
    }

    /// The global camera's frame.
    pub fn render(&self) -> Image {
        self.camera.render(&self.scene)
    }

    /// The wrist camera: on the hand, looking along the TCP z axis past the fingers.
    pub fn wrist_camera(&self) -> Camera {
        let tcp = self.arm.tcp_pose(&self.scene);
        let k = Intrinsics::from_fov(self.config.image_size, self.config.image_size, 70.0);
        // Mounted on the side of the hand (outside its 5 cm-thick body), 6 cm behind the
        // fingertips, looking past the fingers.
        let eye = tcp * ::nalgebra::Point3::new(0.06, 0.0, -0.06);
        let ahead = tcp * ::nalgebra::Point3::new(0.0, 0.0, 0.15);
        let up = tcp.rotation * Vector3::x();
        Camera::look_at(k, eye.coords, ahead.coords, up)
    }

    /// A world point in the global image as a privileged value: normalized [0, 1] pixel
    /// coordinates (NaN behind the camera), the VLM point format.
    pub fn point(&self, world: &Vector3<f64>) -> FrameValue {
        let uv = self.camera.project_normalized(world).unwrap_or([f64::NAN; 2]);
        FrameValue::Floats(uv.map(|v| v as f32).to_vec())
    }

    /// The configuration.
    pub fn config(&self) -> &StationConfig {
        &self.config
    }
}

/// Builds an open-top box (a floor and four walls) of inner size `inner` (x, y) and wall
/// height `height` standing on the table at `centre`: bowls and bins.
pub fn open_box(station: &mut Station, centre: Vector3<f64>, inner: [f64; 2], height: f64, color: [f32; 3]) {
    let th = 0.01;
    let [ix, iy] = inner;
    let mut wall = |size: Vector3<f64>, at: Vector3<f64>| {
        station.scene.fixed_box(size, Isometry3::translation(at.x, at.y, at.z), color);
    };
    wall(Vector3::new(ix + 2.0 * th, iy + 2.0 * th, 0.006), centre + Vector3::new(0.0, 0.0, 0.003));
    for s in [-1.0, 1.0] {
        wall(Vector3::new(th, iy + 2.0 * th, height), centre + Vector3::new(s * (ix + th) / 2.0, 0.0, height / 2.0));
        wall(Vector3::new(ix, th, height), centre + Vector3::new(0.0, s * (iy + th) / 2.0, height / 2.0));
    }
}

/// The hand yaw nearest zero that lines the fingers up with a box-shaped object's faces.
pub fn grasp_yaw(rotation: &UnitQuaternion<f64>) -> f64 {
    let x = rotation * Vector3::x();
    let yaw = x.y.atan2(x.x);
    let quarter = std::f64::consts::FRAC_PI_2;
    yaw - (yaw / quarter).round() * quarter
}

/// Appends a top-down pick of the object at `object` and a release above `drop` (carried at
/// `carry_z`): approach, descend, close, lift, carry, open.
pub fn pick_and_place(p: &mut LinearPlanner, object: &Isometry3<f64>, drop: Vector3<f64>, carry_z: f64) {
    let c = object.translation.vector;
    let yaw = grasp_yaw(&object.rotation);
    let at = |x: f64, y: f64, z: f64, yaw: f64| Isometry3::from_parts(Translation3::new(x, y, z), top_down(yaw));
    p.then(at(c.x, c.y, c.z + 0.1, yaw), MAX_OPENING, 0)
        .then(at(c.x, c.y, c.z, yaw), MAX_OPENING, 5)
        .then(at(c.x, c.y, c.z, yaw), 0.0, 6)
        .then(at(c.x, c.y, carry_z, yaw), 0.0, 0)
        .then(at(drop.x, drop.y, carry_z, 0.0), 0.0, 3)
        .then(at(drop.x, drop.y, carry_z, 0.0), MAX_OPENING, 8);
}

/// A task's texts for the VLM labeler (paper appendix C): the task description and the event,
/// event-point and transient-point prompts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Prompts {
    /// `{task_description}` of the event prompt template.
    pub task: &'static str,
    /// `{event_prompt}`: the yes/no event question.
    pub event: &'static str,
    /// What to point at when an event happens.
    pub event_point: &'static str,
    /// What to point at every tracking interval.
    pub transient_point: &'static str,
}

/// A task's labeling parameters (paper appendix C, table "Parameters for VLM Prompting"):
/// what `wksp label`, `wksp events` and `wksp point` take for it with `--task TASK`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Labeling {
    /// Transient points every this many frames (0: none; HalfAndHalf has no transient prompt).
    pub tracking_interval: i64,
    /// The Wksp pipeline's labeler asks every this many frames.
    pub sample_rate: usize,
    /// The Wksp post-processing.
    pub wksp: WkspEventsConfig,
    /// The Keyframe rule (its FIFO holds the Wksp rule's `max_events`).
    pub keyframe: KeyframeConfig,
}

/// One waypoint of the linear planner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// TCP pose to reach.
    pub pose: Isometry3<f64>,
    /// Gripper opening while moving there.
    pub opening: f64,
    /// Policy steps to hold once there (grasps and releases need time to close or open).
    pub hold: usize,
}

/// Straight-line motion at a fixed speed through waypoints: the scripted experts' planner.
/// Each call to [`LinearPlanner::next_action`] gives the next absolute target, at most
/// `speed / fps` metres (and a proportional slerp of rotation) past the previous one.
#[derive(Debug, Clone)]
pub struct LinearPlanner {
    target: Isometry3<f64>,
    opening: f64,
    step_length: f64,
    queue: VecDeque<Waypoint>,
    held: usize,
}

impl LinearPlanner {
    /// Starts at `pose` with `opening`.
    pub fn new(pose: Isometry3<f64>, opening: f64, speed: f64, fps: u32) -> Self {
        Self { target: pose, opening, step_length: speed / f64::from(fps), queue: VecDeque::new(), held: 0 }
    }

    /// Appends a waypoint.
    pub fn then(&mut self, pose: Isometry3<f64>, opening: f64, hold: usize) -> &mut Self {
        self.queue.push_back(Waypoint { pose, opening, hold });
        self
    }

    /// Whether every waypoint has been reached and held.
    pub fn is_done(&self) -> bool {
        self.queue.is_empty()
    }

    /// The next action row.
    pub fn next_action(&mut self) -> [f32; POSE_WIDTH] {
        if let Some(w) = self.queue.front().copied() {
            self.opening = w.opening;
            let d = w.pose.translation.vector - self.target.translation.vector;
            let angle = self.target.rotation.angle_to(&w.pose.rotation);
            // Rotation counts as 0.1 m per radian against the step length.
            let remaining = d.norm().max(0.1 * angle);
            if remaining <= self.step_length {
                self.target = w.pose;
                if self.held >= w.hold {
                    self.queue.pop_front();
                    self.held = 0;
                } else {
                    self.held += 1;
                }
            } else {
                let f = self.step_length / remaining;
                let rotation = self.target.rotation.slerp(&w.pose.rotation, f);
                self.target = Isometry3::from_parts((self.target.translation.vector + d * f).into(), rotation);
            }
        }
        pose_vector(&self.target, self.opening)
    }
}

/// A privileged column's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PrivilegedKind {
    /// Boolean.
    Bool,
    /// Int64.
    Int,
    /// One f32 (a scalar column: LeRobot stores shape `[1]` as a scalar).
    Float,
    /// f32 x n, n > 1.
    Floats(usize),
    /// Utf8 text.
    Text,
}

/// An expert-driven manipulation episode that can be recorded.
pub trait Recordable {
    /// The station.
    fn station(&self) -> &Station;
    /// The expert's next action row from privileged state (None: the expert is finished).
    fn expert_action(&mut self) -> Option<[f32; POSE_WIDTH]>;
    /// Applies an action for one policy step.
    fn apply(&mut self, action: &[f32]);
    /// The task's event question now.
    fn event(&self) -> bool;
    /// The task's privileged values now, in `privileged_fields` order (after `privileged.event`).
    fn privileged(&self) -> Vec<FrameValue>;
    /// Whether the episode has ended.
    fn finished(&self) -> bool;
    /// The outcome so far.
    fn outcome(&self) -> Outcome;
    /// Policy steps taken.
    fn t(&self) -> usize;
}

/// Every recordable episode is an evaluation environment with the demonstrations' schema.
impl<E: Recordable + Send> Env for E {
    fn observation(&self) -> Vec<f32> {
        self.station().observation().to_vec()
    }
    fn event(&self) -> bool {
        Recordable::event(self)
    }
    fn step(&mut self, action: &[f32]) {
        self.apply(action);
    }
    fn t(&self) -> usize {
        Recordable::t(self)
    }
    fn done(&self) -> bool {
        self.finished()
    }
    fn outcome(&self) -> Outcome {
        Recordable::outcome(self)
    }
    fn frame_values(&self, action: &[f32]) -> Option<Vec<FrameValue>> {
        Some(frame_values(self, action))
    }
    fn frame(&self, column: &str) -> Option<crate::vision::RgbImage> {
        let station = self.station();
        let image = match column {
            IMAGE_GLOBAL => station.render(),
            IMAGE_WRIST => station.wrist_camera().render(&station.scene),
            _ => return None,
        };
        Some(crate::vision::RgbImage { pixels: image.rgb, width: image.width, height: image.height })
    }
}

/// What distinguishes one Franka task from another, as its configuration: the task itself is
/// a [`ManipulationTask`] over it, and [`Task`] follows.
pub trait Manipulation: Serialize + Clone + Send + Sync + 'static {
    /// One episode.
    type Episode: Recordable + Send + 'static;
    /// The CLI name (`cube-drop`).
    const NAME: &'static str;
    /// The task's prompts (paper appendix C).
    const PROMPTS: Prompts;
    /// The task's labeling parameters (paper appendix C).
    const LABELING: Labeling;
    /// The column of its hidden variable (constant within an episode, shown once, needed
    /// later) for the memory probe; None where the memory is not one such value.
    const HIDDEN_VARIABLE: Option<&'static str> = None;
    /// The privileged columns after `privileged.event`.
    const PRIVILEGED: &'static [(&'static str, PrivilegedKind)];
    /// The simulation settings.
    fn station(&self) -> &StationConfig;
    /// The episode cap, policy steps.
    fn max_steps(&self) -> usize;
    /// The task's own checks (the station is checked by [`ManipulationTask::new`]).
    fn validate(&self) -> Result<()>;
    /// A fresh episode for episode seed `seed`.
    fn reset(&self, seed: u64) -> Self::Episode;
    /// The task description (row 0 of `meta/tasks.parquet`).
    fn description(&self) -> String {
        Self::PROMPTS.task.to_string()
    }
}

/// A Franka task: a validated configuration and its frame schema.
#[derive(Debug, Clone)]
pub struct ManipulationTask<C> {
    config: C,
    schema: SchemaRef,
}

impl<C: Manipulation> ManipulationTask<C> {
    /// Validates `config`.
    pub fn new(config: C) -> Result<Self> {
        config.station().validate()?;
        if config.max_steps() == 0 {
            return Err(Error::Config(format!("{}: max_steps must be at least 1 (an episode needs a frame)", C::NAME)));
        }
        config.validate()?;
        let schema = frame_schema(config.station(), C::PRIVILEGED);
        Ok(Self { config, schema })
    }

    /// The configuration.
    pub fn config(&self) -> &C {
        &self.config
    }

    /// A fresh episode for episode seed `seed`.
    pub fn reset(&self, seed: u64) -> C::Episode {
        self.config.reset(seed)
    }
}

impl<C: Manipulation + Default + PartialEq + serde::de::DeserializeOwned> TaskSpec for C {
    const NAME: &'static str = C::NAME;
    const ABOUT: &'static str = C::PROMPTS.task;
    const LABELING: Option<Labeling> = Some(C::LABELING);
    const PROMPTS: Option<Prompts> = Some(C::PROMPTS);
    const HIDDEN_VARIABLE: Option<&'static str> = C::HIDDEN_VARIABLE;
    fn build(&self) -> Result<std::sync::Arc<dyn Task>> {
        Ok(std::sync::Arc::new(ManipulationTask::new(self.clone())?))
    }
}

impl<C: Manipulation> Task for ManipulationTask<C> {
    fn name(&self) -> &'static str {
        C::NAME
    }
    fn config_json(&self) -> serde_json::Value {
        serde_json::to_value(&self.config).unwrap_or_default()
    }
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }
    fn fps(&self) -> u32 {
        self.config.station().fps
    }
    fn description(&self) -> String {
        self.config.description()
    }
    fn names(&self) -> HashMap<String, Vec<String>> {
        HashMap::from([(OBSERVATION_STATE.to_string(), pose_names()), (ACTION.to_string(), pose_names())])
    }
    fn demonstrate(&self, seed: u64, episode: i64) -> Result<Demonstration> {
        let mut env = self.reset(episode_seed(seed, episode));
        let (frames, outcome) = record(&mut env, &self.schema, episode, self.config.max_steps(), self.config.station().fps)?;
        Ok(Demonstration { frames, success: outcome == Outcome::Success })
    }
    fn env(&self, seed: u64) -> Box<dyn Env> {
        Box::new(self.reset(seed))
    }
    fn prompts(&self) -> Option<Prompts> {
        Some(C::PROMPTS)
    }
}

/// The frame schema of a manipulation task with these privileged fields.
pub fn frame_schema(config: &StationConfig, privileged: &[(&str, PrivilegedKind)]) -> SchemaRef {
    let mut fields = schema::frame_key_fields();
    fields.push(Field::new(OBSERVATION_STATE, schema::f32_vector(POSE_WIDTH), false));
    fields.push(schema::image_field(IMAGE_GLOBAL, config.image_size, config.image_size));
    if config.wrist_camera {
        fields.push(schema::image_field(IMAGE_WRIST, config.image_size, config.image_size));
    }
    fields.push(Field::new(ACTION, schema::f32_vector(POSE_WIDTH), false));
    fields.push(Field::new(PRIVILEGED_EVENT, DataType::Boolean, false));
    for (name, kind) in privileged {
        let ty = match kind {
            PrivilegedKind::Bool => DataType::Boolean,
            PrivilegedKind::Int => DataType::Int64,
            PrivilegedKind::Float => DataType::Float32,
            PrivilegedKind::Floats(n) => schema::f32_vector(*n),
            PrivilegedKind::Text => DataType::Utf8,
        };
        fields.push(Field::new(*name, ty, false));
    }
    Arc::new(Schema::new(fields))
}

/// Component names of the 10-number pose vectors.
pub fn pose_names() -> Vec<String> {
    ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "gripper"].map(String::from).to_vec()
}

/// This step's row of a manipulation task's frame schema after the key columns, with `action`
/// as the action taken: state, the cameras the station renders, action, the event and the
/// privileged values.
pub fn frame_values(env: &dyn Recordable, action: &[f32]) -> Vec<FrameValue> {
    let station = env.station();
    let mut values = vec![FrameValue::Floats(station.observation().to_vec()), FrameValue::Image(station.render().png())];
    if station.config().wrist_camera {
        values.push(FrameValue::Image(station.wrist_camera().render(&station.scene).png()));
    }
    values.push(FrameValue::Floats(action.to_vec()));
    values.push(FrameValue::Bool(env.event()));
    values.extend(env.privileged());
    values
}

/// Runs the expert to the end (or `max_steps`) and returns the frames and the outcome.
pub fn record(env: &mut dyn Recordable, schema: &SchemaRef, episode: i64, max_steps: usize, fps: u32) -> Result<(RecordBatch, Outcome)> {
    let mut recorder = FrameRecorder::new(schema.clone(), fps)?;
    while !env.finished() && recorder.len() < max_steps {
        let Some(action) = env.expert_action() else { break };
        recorder.push(frame_values(env, &action))?;
        env.apply(&action);
    }
    Ok((recorder.finish(episode)?, env.outcome()))
}
