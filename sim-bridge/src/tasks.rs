//! The embedded planar tasks: ids, descriptions, randomized layouts and observation layouts.
//! `planar-peg` (precision insertion) and `planar-recall` (goal known only from history).

use crate::geom::{Pose2, Vec2};
use crate::kinematics::{inverse, NUM_JOINTS};
use crate::rng::SplitMix64;
use std::f32::consts::FRAC_PI_2;

/// Number of target zones in `planar-recall`.
pub const NUM_ZONES: usize = 3;
/// Radius of a target zone (m).
pub const ZONE_RADIUS: f32 = 0.07;
/// Observations in which the cue is visible after each grasp of the puck.
pub const CUE_STEPS: usize = 3;

/// Which planar task.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskKind {
    /// Grasp a peg and insert it head-first into a tight slot.
    Peg,
    /// Carry a puck to the zone that lit up when it was grasped.
    Recall,
}

/// A sampled episode layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Initial joint angles.
    pub q: [f32; NUM_JOINTS],
    /// Object pose.
    pub object: Pose2,
    /// Goal poses (slot, or zone centres).
    pub goals: Vec<Pose2>,
    /// Index of the cued zone (recall); 0 for the peg task.
    pub target: usize,
}

impl TaskKind {
    /// All tasks.
    pub const ALL: [TaskKind; 2] = [TaskKind::Peg, TaskKind::Recall];

    /// The registry id.
    pub fn id(self) -> &'static str {
        match self {
            TaskKind::Peg => "planar-peg",
            TaskKind::Recall => "planar-recall",
        }
    }

    /// `precision` or `history`.
    pub fn kind(self) -> &'static str {
        match self {
            TaskKind::Peg => "precision",
            TaskKind::Recall => "history",
        }
    }

    /// One-line description.
    pub fn description(self) -> &'static str {
        match self {
            TaskKind::Peg => {
                "grasp a randomly placed peg at its tail and insert it head-first into a slot with 6 mm clearance behind a chamfered entrance"
            }
            TaskKind::Recall => {
                "carry a puck to the one of 3 zones that lights up for 3 steps only when the puck is grasped"
            }
        }
    }

    /// Length of the extero vector.
    /// Peg: `[peg_x, peg_y, cos θ, sin θ, slot_x, slot_y, cos φ, sin φ, tool_x, tool_y, cos ψ,
    /// sin ψ, gx, gy, gψ, d, v, e]` (peg centre, tail → head heading; slot entrance centre,
    /// insertion direction; tool pose; the tool in the peg's grasp frame (along, lateral, angle);
    /// the peg head in the slot frame (depth, lateral, angle)). Recall: `[puck_x, puck_y,
    /// zone0_x, zone0_y, zone1_x, zone1_y, zone2_x, zone2_y, cue0, cue1, cue2, tool_x, tool_y,
    /// puck_x − tool_x, puck_y − tool_y]` (cue one-hot only while visible, zeros otherwise).
    pub fn extero_dim(self) -> usize {
        match self {
            TaskKind::Peg => 18,
            TaskKind::Recall => 2 + 2 * NUM_ZONES + NUM_ZONES + 4,
        }
    }

    /// Default step limit.
    pub fn max_episode_steps(self) -> usize {
        match self {
            TaskKind::Peg => 150,
            TaskKind::Recall => 120,
        }
    }

    /// A random layout.
    pub fn sample_layout(self, rng: &mut SplitMix64) -> Layout {
        let home = Pose2::new(rng.range(-0.03, 0.03), rng.range(0.38, 0.42), FRAC_PI_2);
        let mut q = inverse(&home, &[FRAC_PI_2, 1.2, -1.2]).unwrap_or([FRAC_PI_2, 1.2, -1.2]);
        for v in q.iter_mut() {
            *v += rng.range(-0.03, 0.03);
        }
        match self {
            TaskKind::Peg => {
                let c = loop {
                    let r = rng.range(0.47, 0.6);
                    let a = rng.range(0.7, std::f32::consts::PI - 0.7);
                    let c = Vec2::from_angle(a) * r;
                    if c.y >= 0.28 && c.y <= 0.52 {
                        break (c, a);
                    }
                };
                let object = Pose2::at(c.0, c.1 + rng.range(-1.0, 1.0));
                let slot = Pose2::new(
                    rng.range(-0.2, 0.2),
                    rng.range(0.82, 0.88),
                    FRAC_PI_2 + rng.range(-0.15, 0.15),
                );
                Layout {
                    q,
                    object,
                    goals: vec![slot],
                    target: 0,
                }
            }
            TaskKind::Recall => {
                let goals = (0..NUM_ZONES)
                    .map(|k| {
                        let a = FRAC_PI_2 + (k as f32 - 1.0) * 0.62 + rng.range(-0.05, 0.05);
                        let p = Vec2::from_angle(a) * rng.range(0.69, 0.75);
                        Pose2::at(p, a)
                    })
                    .collect();
                let a = rng.range(0.8, std::f32::consts::PI - 0.8);
                let p = Vec2::from_angle(a) * rng.range(0.35, 0.5);
                let object = Pose2::at(p, 0.0);
                let target = rng.int(0, NUM_ZONES - 1);
                Layout {
                    q,
                    object,
                    goals,
                    target,
                }
            }
        }
    }
}
