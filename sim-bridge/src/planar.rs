//! `PlanarEnv`: the embedded planar world stepping both tasks — joint model, grasping, the
//! wall blocking a held peg, success/failure checks, observations and the top-down camera.

use crate::contact::{
    chamfer_guide, peg_grasp_ok, peg_grasp_pose, peg_hits_wall, peg_in_slot_frame, peg_inserted,
    puck_grasp_ok, GRIP_HOLD,
};
use crate::env::{Env, FailureKind, Observation, StepInfo, StepResult, WorldView};
use crate::error::{Result, SimError};
use crate::geom::{wrap_angle, Pose2};
use crate::joints::{ArmState, CONTROL_HZ};
use crate::kinematics::{tool_pose, NUM_JOINTS};
use crate::render::Canvas;
use crate::rng::SplitMix64;
use crate::tasks::{TaskKind, CUE_STEPS, NUM_ZONES, ZONE_RADIUS};
use crosta_core::{CameraSpec, EnvSpec, TensorU8};

/// Name of the top-down camera.
pub const CAMERA_NAME: &str = "top";

/// A planar task instance.
pub struct PlanarEnv {
    spec: EnvSpec,
    task: TaskKind,
    arm: ArmState,
    object: Pose2,
    /// Object pose in the tool frame while held.
    held: Option<Pose2>,
    goals: Vec<Pose2>,
    target: usize,
    cue_left: usize,
    cue_visible: bool,
    t: usize,
    done: bool,
    canvas: Option<Canvas>,
}

impl PlanarEnv {
    /// A new environment (reset with seed 0); `image_size` is used only when `camera` is on.
    pub fn new(task: TaskKind, camera: bool, image_size: usize, max_steps: usize) -> Self {
        let cameras = if camera {
            vec![CameraSpec {
                name: CAMERA_NAME.into(),
                height: image_size,
                width: image_size,
            }]
        } else {
            vec![]
        };
        let spec = EnvSpec {
            task: task.id().into(),
            backend: "embedded".into(),
            control_mode: "pd_joint_delta_pos".into(),
            proprio_dim: NUM_JOINTS + 1,
            extero_dim: task.extero_dim(),
            cameras,
            action_dim: NUM_JOINTS + 1,
            control_hz: CONTROL_HZ,
            max_episode_steps: max_steps,
        };
        let mut env = PlanarEnv {
            spec,
            task,
            arm: ArmState {
                q: [0.0; NUM_JOINTS],
                grip: 0.0,
            },
            object: Pose2::default(),
            held: None,
            goals: vec![],
            target: 0,
            cue_left: 0,
            cue_visible: false,
            t: 0,
            done: false,
            canvas: camera.then(|| Canvas::new(image_size)),
        };
        env.reset(0);
        env
    }

    /// The task.
    pub fn task(&self) -> TaskKind {
        self.task
    }

    /// The cued zone of `planar-recall` (ground truth; 0 for the peg task).
    pub fn target(&self) -> usize {
        self.target
    }

    /// Overwrite the object pose (tests and debugging; releases any grasp).
    pub fn set_object(&mut self, pose: Pose2) {
        self.object = pose;
        self.held = None;
    }

    /// Render the current scene into a fresh `[size, size, 3]` canvas (camera on or off).
    pub fn render(&self, size: usize) -> Canvas {
        let mut c = Canvas::new(size);
        self.draw(&mut c);
        c
    }

    fn draw(&self, c: &mut Canvas) {
        c.clear();
        match self.task {
            TaskKind::Peg => {
                c.draw_slot(&self.goals[0]);
                c.draw_peg(&self.object);
            }
            TaskKind::Recall => {
                for (k, z) in self.goals.iter().enumerate() {
                    c.draw_zone(z.pos(), ZONE_RADIUS, self.cue_visible && k == self.target);
                }
                c.draw_puck(self.object.pos());
            }
        }
        c.draw_arm(&self.arm.q, self.arm.grip);
    }

    fn observe(&mut self) -> Observation {
        self.cue_visible = self.cue_left > 0;
        let mut proprio = Vec::with_capacity(NUM_JOINTS + 1);
        proprio.extend_from_slice(&self.arm.q);
        proprio.push(self.arm.grip);
        let mut extero = Vec::with_capacity(self.task.extero_dim());
        let o = &self.object;
        // The tool pose and tool/object offsets follow ManiSkill's state convention (its state
        // observations carry `tcp_pose` and `tcp_to_obj_pos`): the precision the task needs
        // (a few mm) is then an input, not a forward-kinematics function to be learned.
        let tool = tool_pose(&self.arm.q);
        match self.task {
            TaskKind::Peg => {
                let s = &self.goals[0];
                extero.extend_from_slice(&[o.x, o.y, o.theta.cos(), o.theta.sin()]);
                extero.extend_from_slice(&[s.x, s.y, s.theta.cos(), s.theta.sin()]);
                extero.extend_from_slice(&[tool.x, tool.y, tool.theta.cos(), tool.theta.sin()]);
                let g = peg_grasp_pose(o);
                let l = g.to_local(tool.pos());
                extero.extend_from_slice(&[l.x, l.y, wrap_angle(tool.theta - g.theta)]);
                let (d, v, e) = peg_in_slot_frame(o, s);
                extero.extend_from_slice(&[d, v, e]);
            }
            TaskKind::Recall => {
                extero.extend_from_slice(&[o.x, o.y]);
                for z in &self.goals {
                    extero.extend_from_slice(&[z.x, z.y]);
                }
                for k in 0..NUM_ZONES {
                    extero.push(if self.cue_visible && k == self.target {
                        1.0
                    } else {
                        0.0
                    });
                }
                extero.extend_from_slice(&[tool.x, tool.y, o.x - tool.x, o.y - tool.y]);
            }
        }
        let mut rgb = Vec::new();
        if let Some(mut c) = self.canvas.take() {
            self.draw(&mut c);
            let n = c.size;
            rgb.push((
                CAMERA_NAME.to_string(),
                TensorU8::from_vec(c.data.clone(), &[n, n, 3]),
            ));
            self.canvas = Some(c);
        }
        Observation {
            proprio,
            extero,
            rgb,
        }
    }

    /// Object pose if the arm were at `q` while holding with relative pose `rel`.
    fn held_pose(q: &[f32; NUM_JOINTS], rel: &Pose2) -> Pose2 {
        tool_pose(q).compose(rel)
    }

    /// Index of the zone containing the puck, if any.
    fn zone_of_puck(&self) -> Option<usize> {
        self.goals
            .iter()
            .position(|z| (z.pos() - self.object.pos()).norm() <= ZONE_RADIUS)
    }
}

impl Env for PlanarEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Observation {
        let mut rng = SplitMix64::stream(seed, self.task as u64 + 1);
        let l = self.task.sample_layout(&mut rng);
        self.arm = ArmState { q: l.q, grip: 0.0 };
        self.object = l.object;
        self.goals = l.goals;
        self.target = l.target;
        self.held = None;
        self.cue_left = 0;
        self.t = 0;
        self.done = false;
        self.observe()
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        let a_dim = self.spec.action_dim;
        if action.len() != a_dim {
            return Err(SimError::ActionLength {
                expected: a_dim,
                got: action.len(),
            });
        }
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index });
        }
        if self.done {
            return Err(SimError::EpisodeOver);
        }
        let mut failures = Vec::new();
        let prev = self.arm;
        let mut next = prev.advanced(action);
        // A held peg may not enter the wall: keep the largest collision-free fraction of the move.
        if let (TaskKind::Peg, Some(rel)) = (self.task, self.held) {
            let slot = self.goals[0];
            let proposed = Self::held_pose(&next.q, &rel);
            if peg_hits_wall(&proposed, &slot) {
                if let Some(guided) = chamfer_guide(&proposed, &slot) {
                    // The chamfer slides the peg in the fingers onto the channel axis.
                    self.held = Some(tool_pose(&next.q).inverse().compose(&guided));
                }
            }
            let rel = self.held.unwrap_or(rel);
            if peg_hits_wall(&Self::held_pose(&next.q, &rel), &slot) {
                failures.push(FailureKind::Collision);
                let mut q_ok = prev.q;
                for frac in [0.5f32, 0.25, 0.125] {
                    let mut q = prev.q;
                    for (v, n) in q.iter_mut().zip(next.q) {
                        *v += frac * (n - *v);
                    }
                    if !peg_hits_wall(&Self::held_pose(&q, &rel), &slot) {
                        q_ok = q;
                        break;
                    }
                }
                next.q = q_ok;
            }
        }
        self.arm = next;
        let tool = tool_pose(&self.arm.q);
        let mut terminated = false;
        let mut success = false;
        if let Some(rel) = self.held {
            self.object = tool.compose(&rel);
            if self.arm.grip < GRIP_HOLD {
                self.held = None;
                if self.task == TaskKind::Recall {
                    match self.zone_of_puck() {
                        Some(k) if k == self.target => success = true,
                        Some(_) => {
                            failures.push(FailureKind::WrongTarget);
                            terminated = true;
                        }
                        None => failures.push(FailureKind::Dropped),
                    }
                } else if !peg_inserted(&self.object, &self.goals[0]) {
                    failures.push(FailureKind::Dropped);
                }
            }
        } else if prev.grip < GRIP_HOLD && self.arm.grip >= GRIP_HOLD {
            let caught = match self.task {
                TaskKind::Peg => peg_grasp_ok(&tool, &self.object),
                TaskKind::Recall => puck_grasp_ok(&tool, &self.object),
            };
            if caught {
                self.held = Some(tool.inverse().compose(&self.object));
                if self.task == TaskKind::Recall {
                    self.cue_left = CUE_STEPS;
                }
            } else {
                failures.push(FailureKind::MissedGrasp);
            }
        }
        if self.task == TaskKind::Peg {
            success = peg_inserted(&self.object, &self.goals[0]);
        }
        terminated |= success;
        self.t += 1;
        let truncated = !terminated && self.t >= self.spec.max_episode_steps;
        self.done = terminated || truncated;
        let obs = self.observe();
        self.cue_left = self.cue_left.saturating_sub(1);
        Ok(StepResult {
            obs,
            reward: if success { 1.0 } else { 0.0 },
            terminated,
            truncated,
            success,
            info: StepInfo {
                elapsed_steps: self.t,
                holding: self.held.is_some(),
                failures,
            },
        })
    }

    fn world_view(&self) -> Option<WorldView> {
        Some(WorldView {
            t: self.t,
            q: self.arm.q,
            grip: self.arm.grip,
            holding: self.held.is_some(),
            object: self.object,
            goals: self.goals.clone(),
            cue: (self.task == TaskKind::Recall && self.cue_visible).then_some(self.target),
        })
    }
}
