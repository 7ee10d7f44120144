//! Environment specs: what an environment observes and how it is actuated. Shared by
//! environments (`crosta-sim`), datasets and models, so it lives at the bottom of the stack.

use serde::{Deserialize, Serialize};

/// One RGB camera: images are `[height, width, 3]` u8.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Camera name (dataset field `rgb.<name>`).
    pub name: String,
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
}

/// Observation and action spaces of an environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// Task id, e.g. `planar-peg` or `maniskill:StackCube-v1`.
    pub task: String,
    /// `embedded` or `maniskill`.
    pub backend: String,
    /// Control mode of the actions, e.g. `pd_joint_delta_pos`.
    pub control_mode: String,
    /// Length of the proprioceptive vector (joint positions).
    pub proprio_dim: usize,
    /// Length of the exteroceptive state vector (object/goal poses); 0 when absent.
    pub extero_dim: usize,
    /// Cameras (empty in state-observation mode).
    pub cameras: Vec<CameraSpec>,
    /// Action dimension (one per joint, gripper included); actions lie in [-1, 1].
    pub action_dim: usize,
    /// Control frequency in Hz.
    pub control_hz: f32,
    /// Episode step limit.
    pub max_episode_steps: usize,
}

impl EnvSpec {
    /// The paper's state-observation shape (`paper-state`: proprio 9, extero 30, 8 actions, as
    /// ManiSkill's StackCube with a Panda), used by benchmarks and tests that need no real task.
    pub fn paper_state(task: &str) -> EnvSpec {
        EnvSpec {
            task: task.into(),
            backend: "embedded".into(),
            control_mode: "pd_joint_delta_pos".into(),
            proprio_dim: 9,
            extero_dim: 30,
            cameras: Vec::new(),
            action_dim: 8,
            control_hz: 20.0,
            max_episode_steps: 200,
        }
    }

    /// Human-readable differences that make data or a model of `self` unusable with `other`
    /// (task, control mode, dimensions, cameras); empty when compatible.
    pub fn incompatibilities(&self, other: &EnvSpec) -> Vec<String> {
        let mut d = Vec::new();
        let mut check = |what: &str, a: String, b: String| {
            if a != b {
                d.push(format!("{what}: {a} vs {b}"));
            }
        };
        check("task", self.task.clone(), other.task.clone());
        check(
            "control_mode",
            self.control_mode.clone(),
            other.control_mode.clone(),
        );
        check(
            "proprio_dim",
            self.proprio_dim.to_string(),
            other.proprio_dim.to_string(),
        );
        check(
            "extero_dim",
            self.extero_dim.to_string(),
            other.extero_dim.to_string(),
        );
        check(
            "action_dim",
            self.action_dim.to_string(),
            other.action_dim.to_string(),
        );
        check(
            "cameras",
            format!("{:?}", self.cameras),
            format!("{:?}", other.cameras),
        );
        d
    }
}
