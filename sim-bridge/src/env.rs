//! The `Env` trait every environment implements (embedded planar tasks, later ManiSkill), with
//! its observation, step result and the privileged `WorldView` that scripted experts act from.

use crate::error::Result;
use crate::geom::Pose2;
use crosta_core::{EnvSpec, TensorU8};

/// What a policy observes at one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Proprioception (joint positions, then gripper closure).
    pub proprio: Vec<f32>,
    /// Exteroceptive state (object/goal poses, task-specific order; see the task docs).
    pub extero: Vec<f32>,
    /// One `[H, W, 3]` image per enabled camera, named as in the spec; empty without cameras.
    pub rgb: Vec<(String, TensorU8)>,
}

/// A failure event an environment detected during a step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum FailureKind {
    /// The gripper closed without catching the object.
    MissedGrasp,
    /// A held object was blocked by a wall or slot edge.
    Collision,
    /// The object was released away from any goal.
    Dropped,
    /// The object was placed at a wrong target (ends the episode).
    WrongTarget,
}

/// Extra information about a step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// Steps taken in this episode, this one included.
    pub elapsed_steps: usize,
    /// Whether the gripper holds the object after this step.
    pub holding: bool,
    /// Failure events detected during this step.
    pub failures: Vec<FailureKind>,
}

/// The outcome of one `step`.
#[derive(Clone, Debug, PartialEq)]
pub struct StepResult {
    /// Observation after the step.
    pub obs: Observation,
    /// Reward (1 on success, else 0).
    pub reward: f32,
    /// The episode ended (success or unrecoverable failure).
    pub terminated: bool,
    /// The step limit was reached.
    pub truncated: bool,
    /// The task is solved.
    pub success: bool,
    /// Events and counters.
    pub info: StepInfo,
}

impl StepResult {
    /// Whether the episode is over.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Privileged world state as an expert sees it (perturbations edit a copy of it).
#[derive(Clone, Debug, PartialEq)]
pub struct WorldView {
    /// Step index within the episode.
    pub t: usize,
    /// Joint angles (rad).
    pub q: [f32; 3],
    /// Gripper closure in [0, 1].
    pub grip: f32,
    /// Whether the object is held.
    pub holding: bool,
    /// The manipulated object: peg (centre, heading tail → head) or puck (centre).
    pub object: Pose2,
    /// Goals: the slot entrance (heading = insertion direction) or the target zone centres.
    pub goals: Vec<Pose2>,
    /// The goal cue visible right now (history tasks), if any.
    pub cue: Option<usize>,
}

/// An environment: reset by seed, stepped with normalized actions in [-1, 1].
pub trait Env: Send {
    /// Observation/action spaces, cameras, control rate and step limit.
    fn spec(&self) -> &EnvSpec;
    /// Start a new episode, fully determined by `seed`.
    fn reset(&mut self, seed: u64) -> Observation;
    /// Apply one action of length `spec().action_dim`.
    fn step(&mut self, action: &[f32]) -> Result<StepResult>;
    /// Privileged state for scripted experts; `None` for environments without one.
    fn world_view(&self) -> Option<WorldView> {
        None
    }
}

/// A stack of images from one camera, row-major `[N, H, W, 3]` (N = steps or batch).
#[derive(Clone, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Frames {
    /// Camera name.
    pub name: String,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// `N·H·W·3` bytes.
    pub data: Vec<u8>,
}

impl Frames {
    /// Empty frames for `camera`.
    pub fn for_camera(camera: &crosta_core::CameraSpec) -> Self {
        Frames {
            name: camera.name.clone(),
            height: camera.height,
            width: camera.width,
            data: vec![],
        }
    }

    /// Number of images held.
    pub fn count(&self) -> usize {
        self.data
            .len()
            .checked_div(self.height * self.width * 3)
            .unwrap_or(0)
    }
}
