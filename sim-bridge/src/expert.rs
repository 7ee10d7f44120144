//! Privileged scripted experts: analytic IK plus a phase machine (approach, grasp, lift/carry,
//! align, insert / place), acting closed-loop from a `WorldView` so they recover from mistakes.

use crate::contact::{peg_grasp_pose, peg_in_slot_frame, PEG_LEN};
use crate::env::WorldView;
use crate::geom::{wrap_angle, Pose2, Vec2};
use crate::joints::{lag_gain, DELTA_SCALE, JOINT_TAU};
use crate::kinematics::{inverse_branch, inverse_nearest, tool_pose, NUM_JOINTS};
use crate::rng::SplitMix64;

/// Steps the recall expert holds the puck still after grasping ("lift"), before choosing a zone.
pub const LIFT_STEPS: usize = 8;

/// A policy with privileged state.
pub trait Expert: Send {
    /// Forget the previous episode; `seed` drives any randomness of the expert.
    fn reset(&mut self, seed: u64);
    /// The action (length joints + 1) for the world as viewed.
    fn act(&mut self, view: &WorldView) -> Vec<f32>;
}

/// Normalized arm action moving the tool toward `target`, at most `max_pos` metres and
/// `max_ang` radians per step along a straight Cartesian line (nearest in-limit IK solution).
pub fn move_toward(
    q: &[f32; NUM_JOINTS],
    target: &Pose2,
    max_pos: f32,
    max_ang: f32,
) -> [f32; NUM_JOINTS] {
    let cur = tool_pose(q);
    let d = target.pos() - cur.pos();
    let dist = d.norm();
    let p = if dist > max_pos {
        cur.pos() + d * (max_pos / dist)
    } else {
        target.pos()
    };
    let da = wrap_angle(target.theta - cur.theta).clamp(-max_ang, max_ang);
    // Elbow branch of the final configuration; swing over in joint space if it differs from ours.
    let (q_goal, _) = inverse_nearest(target, q);
    let branch = q_goal[1] >= 0.0;
    let q_des = if (q[1] >= 0.0) != branch && q[1].abs() > 0.05 {
        q_goal
    } else {
        inverse_branch(&Pose2::at(p, cur.theta + da), q, branch).0
    };
    // Dead-beat gain: undo the action scale and the joint lag so an unsaturated step lands on q_des.
    let k = 1.0 / (DELTA_SCALE * lag_gain(JOINT_TAU));
    let mut a = [0.0; NUM_JOINTS];
    for i in 0..NUM_JOINTS {
        a[i] = (q_des[i] - q[i]) * k;
    }
    // Scale uniformly so the joint-space direction is kept.
    let m = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    if m > 1.0 {
        a.iter_mut().for_each(|v| *v /= m);
    }
    a
}

fn with_grip(arm: [f32; NUM_JOINTS], grip: f32) -> Vec<f32> {
    let mut v = arm.to_vec();
    v.push(grip);
    v
}

/// Gripper command: open.
const OPEN: f32 = 1.0;
/// Gripper command: close.
const CLOSE: f32 = -1.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum GraspPhase {
    Approach,
    Closing,
    Opening,
}

/// The shared approach → close (→ open and retry on a miss) machine.
#[derive(Clone, Debug)]
struct Grasper {
    phase: GraspPhase,
    close_steps: usize,
}

impl Grasper {
    fn new() -> Self {
        Grasper {
            phase: GraspPhase::Approach,
            close_steps: 0,
        }
    }

    /// Action toward grasping at tool pose `g` (approach along its heading), not yet holding.
    fn act(&mut self, view: &WorldView, g: &Pose2) -> Vec<f32> {
        let tool = tool_pose(&view.q);
        let pre = Pose2::at(g.to_world(Vec2::new(-0.07, 0.0)), g.theta);
        if self.phase == GraspPhase::Closing {
            self.close_steps += 1;
            if view.grip < 0.9 && self.close_steps < 4 {
                return with_grip([0.0; NUM_JOINTS], CLOSE);
            }
            // Closed but not holding: a missed grasp. Open and back off.
            self.phase = GraspPhase::Opening;
        }
        if self.phase == GraspPhase::Opening {
            if view.grip > 0.2 {
                let back = Pose2::at(tool.to_world(Vec2::new(-0.03, 0.0)), tool.theta);
                return with_grip(move_toward(&view.q, &back, 0.02, 0.05), OPEN);
            }
            self.phase = GraspPhase::Approach;
        }
        let l = g.to_local(tool.pos());
        let ang = wrap_angle(tool.theta - g.theta);
        if l.norm() < 0.004 && ang.abs() < 0.03 && view.grip < 0.2 {
            self.phase = GraspPhase::Closing;
            self.close_steps = 0;
            return with_grip([0.0; NUM_JOINTS], CLOSE);
        }
        let in_corridor = l.x > -0.09 && l.x < 0.01 && l.y.abs() < 0.006 && ang.abs() < 0.05;
        let arm = if in_corridor {
            move_toward(&view.q, g, 0.02, 0.05)
        } else {
            move_toward(&view.q, &pre, 0.04, 0.12)
        };
        with_grip(arm, OPEN)
    }
}

/// Expert for `planar-peg`: grasp the peg at its tail, carry it in front of the slot, align,
/// insert; back out and realign when the peg is misaligned at the entrance.
#[derive(Clone, Debug)]
pub struct PegExpert {
    grasper: Grasper,
}

impl PegExpert {
    /// A fresh expert.
    pub fn new() -> Self {
        PegExpert {
            grasper: Grasper::new(),
        }
    }
}

impl Default for PegExpert {
    fn default() -> Self {
        Self::new()
    }
}

impl Expert for PegExpert {
    fn reset(&mut self, _seed: u64) {
        self.grasper = Grasper::new();
    }

    fn act(&mut self, view: &WorldView) -> Vec<f32> {
        if !view.holding {
            return self.grasper.act(view, &peg_grasp_pose(&view.object));
        }
        self.grasper = Grasper::new();
        let tool = tool_pose(&view.q);
        let slot = view.goals[0];
        let peg = view.object;
        // Tool pose that puts the (viewed) peg at `peg_goal` given the viewed grasp offset.
        let rel_inv = tool.inverse().compose(&peg).inverse();
        let tool_for = |peg_goal: &Pose2| peg_goal.compose(&rel_inv);
        let peg_at_depth = |depth: f32| {
            let head = slot.to_world(Vec2::new(depth, 0.0));
            Pose2::at(head - slot.dir() * (PEG_LEN * 0.5), slot.theta)
        };
        let (d, v, e) = peg_in_slot_frame(&peg, &slot);
        let tight = v.abs() < 0.003 && e.abs() < 0.02;
        let loose = v.abs() < 0.005 && e.abs() < 0.04;
        let arm = if d > -0.02 {
            if loose {
                move_toward(&view.q, &tool_for(&peg_at_depth(0.125)), 0.015, 0.03)
            } else {
                // Misaligned at the entrance: back out along the peg's own axis.
                let back = Pose2::at(peg.pos() - peg.dir() * 0.04, peg.theta);
                move_toward(&view.q, &tool_for(&back), 0.015, 0.0)
            }
        } else if tight && d > -0.07 {
            move_toward(&view.q, &tool_for(&peg_at_depth(0.125)), 0.015, 0.03)
        } else {
            let near = d > -0.12;
            let step = if near { 0.015 } else { 0.04 };
            move_toward(&view.q, &tool_for(&peg_at_depth(-0.045)), step, 0.12)
        };
        with_grip(arm, CLOSE)
    }
}

/// Expert for `planar-recall`: grasp the puck, hold still while the cue flashes, then carry the
/// puck to the remembered zone and release it. With `ignore_cue` it picks a zone at random
/// (the history-free baseline).
#[derive(Clone, Debug)]
pub struct RecallExpert {
    grasper: Grasper,
    was_holding: bool,
    lift_left: usize,
    goal: Option<usize>,
    ignore_cue: bool,
    rng: SplitMix64,
}

impl RecallExpert {
    /// The expert that remembers the cue.
    pub fn new() -> Self {
        Self::with_cue(true)
    }

    /// The baseline that ignores the cue and picks a zone at random.
    pub fn ignoring_cue() -> Self {
        Self::with_cue(false)
    }

    fn with_cue(use_cue: bool) -> Self {
        RecallExpert {
            grasper: Grasper::new(),
            was_holding: false,
            lift_left: 0,
            goal: None,
            ignore_cue: !use_cue,
            rng: SplitMix64::new(0),
        }
    }
}

impl Default for RecallExpert {
    fn default() -> Self {
        Self::new()
    }
}

impl Expert for RecallExpert {
    fn reset(&mut self, seed: u64) {
        let ignore = self.ignore_cue;
        *self = Self::with_cue(!ignore);
        self.rng = SplitMix64::stream(seed, 99);
    }

    fn act(&mut self, view: &WorldView) -> Vec<f32> {
        if let (Some(k), false) = (view.cue, self.ignore_cue) {
            self.goal = Some(k);
        }
        let tool = tool_pose(&view.q);
        if !view.holding {
            self.was_holding = false;
            let puck = view.object.pos();
            let g = Pose2::at(puck, puck.y.atan2(puck.x));
            return self.grasper.act(view, &g);
        }
        if !self.was_holding {
            self.was_holding = true;
            self.lift_left = LIFT_STEPS;
            self.grasper = Grasper::new();
        }
        if self.lift_left > 0 {
            self.lift_left -= 1;
            return with_grip([0.0; NUM_JOINTS], CLOSE);
        }
        let n = view.goals.len().max(1);
        let k = match self.goal {
            Some(k) => k,
            None => {
                let k = self.rng.int(0, n - 1);
                self.goal = Some(k);
                k
            }
        };
        let zone = view.goals[k.min(view.goals.len() - 1)];
        let rel = tool.inverse().compose(&view.object);
        let heading = zone.theta;
        let goal_tool = Pose2::at(zone.pos() - rel.pos().rotate(heading), heading);
        if (view.object.pos() - zone.pos()).norm() < 0.012 {
            return with_grip([0.0; NUM_JOINTS], OPEN);
        }
        with_grip(move_toward(&view.q, &goal_tool, 0.04, 0.12), CLOSE)
    }
}
