//! Simple 2-D contact: when a closing gripper grasps the peg or puck, and how the slot's wall
//! blocks a held peg (sampled peg boundary against the wall solid, plus the slot's corners).

use crate::geom::{wrap_angle, Pose2, Vec2};

/// Peg length (m).
pub const PEG_LEN: f32 = 0.24;
/// Peg width (m).
pub const PEG_WIDTH: f32 = 0.05;
/// Grasp point: distance from the peg's tail (m); the head points away from the gripper.
pub const PEG_GRASP_FROM_TAIL: f32 = 0.05;
/// Slot channel width (m): 6 mm of clearance each side of the peg.
pub const SLOT_WIDTH: f32 = 0.062;
/// Slot channel depth (m), a blind hole.
pub const SLOT_DEPTH: f32 = 0.14;
/// Wall thickness along the insertion direction (m).
pub const WALL_THICK: f32 = 0.18;
/// Half length of the wall across the insertion direction (m).
pub const WALL_HALF: f32 = 0.25;
/// Insertion depth of the peg head counted as success (m).
pub const SUCCESS_DEPTH: f32 = 0.10;
/// Puck radius (m).
pub const PUCK_RADIUS: f32 = 0.03;
/// Gripper closure above which the fingers hold an object.
pub const GRIP_HOLD: f32 = 0.5;

/// Grasp tolerance along the peg axis (m).
const GRASP_ALONG_TOL: f32 = 0.03;
/// Grasp tolerance across the peg axis (m).
const GRASP_LATERAL_TOL: f32 = 0.012;
/// Grasp tolerance on the heading (rad).
const GRASP_ANGLE_TOL: f32 = 0.2;
/// Grasp tolerance for the puck's centre (m).
const PUCK_GRASP_TOL: f32 = 0.016;

/// The tool pose that grasps `peg` nominally (heading along the peg, tail → head).
pub fn peg_grasp_pose(peg: &Pose2) -> Pose2 {
    let p = peg.to_world(Vec2::new(-PEG_LEN * 0.5 + PEG_GRASP_FROM_TAIL, 0.0));
    Pose2::at(p, peg.theta)
}

/// Whether fingers closing at `tool` catch `peg`.
pub fn peg_grasp_ok(tool: &Pose2, peg: &Pose2) -> bool {
    let g = peg_grasp_pose(peg);
    let d = g.to_local(tool.pos());
    d.x.abs() <= GRASP_ALONG_TOL
        && d.y.abs() <= GRASP_LATERAL_TOL
        && wrap_angle(tool.theta - peg.theta).abs() <= GRASP_ANGLE_TOL
}

/// Whether fingers closing at `tool` catch a puck centred at `puck`.
pub fn puck_grasp_ok(tool: &Pose2, puck: &Pose2) -> bool {
    (tool.pos() - puck.pos()).norm() <= PUCK_GRASP_TOL
}

/// The peg head's position relative to the slot: (depth along the insertion direction,
/// lateral offset, heading error).
pub fn peg_in_slot_frame(peg: &Pose2, slot: &Pose2) -> (f32, f32, f32) {
    let head = peg.to_world(Vec2::new(PEG_LEN * 0.5, 0.0));
    let l = slot.to_local(head);
    (l.x, l.y, wrap_angle(peg.theta - slot.theta))
}

/// Whether the peg is inserted to [`SUCCESS_DEPTH`] inside the slot channel.
pub fn peg_inserted(peg: &Pose2, slot: &Pose2) -> bool {
    let (d, v, a) = peg_in_slot_frame(peg, slot);
    d >= SUCCESS_DEPTH && v.abs() <= SLOT_WIDTH * 0.5 && a.abs() < 0.3
}

/// Whether a slot-frame point lies in the wall solid (outside the channel).
/// Reach of the slot's chamfered entrance beyond the channel, each side (m).
pub const CHAMFER_REACH: f32 = 0.025;
/// Largest heading error (rad) the chamfered entrance straightens.
pub const CHAMFER_ANGLE: f32 = 0.15;

/// The chamfered entrance and the compliant wrist (a remote-centre-compliance device, the
/// standard industrial aid for peg-in-hole): a held peg that would hit the wall with its head
/// at the entrance (from 2 cm before it to the channel's end), within [`CHAMFER_REACH`] of the
/// channel axis and [`CHAMFER_ANGLE`] of the insertion direction, is guided onto the axis
/// (the peg slides in the fingers) instead of being stopped. Returns the guided pose if it is
/// free of the wall, else `None` (the wall blocks the move).
pub fn chamfer_guide(peg: &Pose2, slot: &Pose2) -> Option<Pose2> {
    let (d, v, e) = peg_in_slot_frame(peg, slot);
    if !(-0.02..=SLOT_DEPTH).contains(&d)
        || v.abs() > SLOT_WIDTH * 0.5 + CHAMFER_REACH
        || e.abs() > CHAMFER_ANGLE
    {
        return None;
    }
    // Keep the head's depth; put it on the axis with the slot's heading.
    let head = slot.to_world(Vec2::new(d, 0.0));
    let guided = Pose2::at(head - slot.dir() * (PEG_LEN * 0.5), slot.theta);
    (!peg_hits_wall(&guided, slot)).then_some(guided)
}

fn in_wall(p: Vec2) -> bool {
    let in_block = p.x > 0.0 && p.x < WALL_THICK && p.y.abs() < WALL_HALF;
    let in_channel = p.x < SLOT_DEPTH && p.y.abs() < SLOT_WIDTH * 0.5;
    in_block && !in_channel
}

/// Whether a peg at `peg` overlaps the wall of the slot at `slot`.
pub fn peg_hits_wall(peg: &Pose2, slot: &Pose2) -> bool {
    let (hl, hw) = (PEG_LEN * 0.5, PEG_WIDTH * 0.5);
    // Quick reject: peg centre far from the wall block.
    let c = slot.to_local(peg.pos());
    if c.x < -hl - 0.01 || c.x > WALL_THICK + hl || c.y.abs() > WALL_HALF + hl {
        return false;
    }
    // Boundary samples every ~2 cm along the long edges, plus the short edges.
    const N: usize = 12;
    for i in 0..=N {
        let x = -hl + PEG_LEN * i as f32 / N as f32;
        for y in [-hw, hw] {
            if in_wall(slot.to_local(peg.to_world(Vec2::new(x, y)))) {
                return true;
            }
        }
    }
    for x in [-hl, hl] {
        if in_wall(slot.to_local(peg.to_world(Vec2::new(x, 0.0)))) {
            return true;
        }
    }
    // Wall corners (channel lips and bottom) poking into the peg between samples.
    let s = SLOT_WIDTH * 0.5;
    for corner in [
        Vec2::new(0.0, s),
        Vec2::new(0.0, -s),
        Vec2::new(SLOT_DEPTH, s),
        Vec2::new(SLOT_DEPTH, -s),
    ] {
        let l = peg.to_local(slot.to_world(corner));
        if l.x.abs() < hl && l.y.abs() < hw {
            return true;
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wall_blocks_misaligned_but_not_aligned_peg() {
        let slot = Pose2::new(0.0, 0.8, std::f32::consts::FRAC_PI_2);
        // Aligned, head 5 cm inside the channel.
        let aligned = Pose2::new(0.0, 0.8 + 0.05 - PEG_LEN * 0.5, slot.theta);
        assert!(!peg_hits_wall(&aligned, &slot));
        // Shifted sideways by 2 cm: hits the lip.
        let shifted = aligned.offset(0.02, 0.0, 0.0);
        assert!(peg_hits_wall(&shifted, &slot));
        // Far away: free.
        assert!(!peg_hits_wall(&Pose2::new(0.3, 0.3, 0.0), &slot));
        // Deep enough counts as inserted.
        let deep = aligned.offset(0.0, 0.06, 0.0);
        assert!(peg_inserted(&deep, &slot) && !peg_hits_wall(&deep, &slot));
        assert!(!peg_inserted(&aligned, &slot));
    }

    #[test]
    fn chamfer_guides_small_errors_only() {
        let slot = Pose2::new(0.1, 0.8, std::f32::consts::FRAC_PI_2 + 0.1);
        // Head 1 cm inside the entrance, 1.5 cm off the axis, heading 0.1 rad off: blocked by
        // the wall, guided onto the axis at the same depth.
        let at = |d: f32, v: f32, e: f32| {
            let head = slot.to_world(Vec2::new(d, v));
            let th = slot.theta + e;
            Pose2::at(head - Vec2::from_angle(th) * (PEG_LEN * 0.5), th)
        };
        let off = at(0.01, 0.015, 0.1);
        assert!(peg_hits_wall(&off, &slot));
        let g = chamfer_guide(&off, &slot).expect("within the chamfer's reach");
        let (d, v, e) = peg_in_slot_frame(&g, &slot);
        assert!((d - 0.01).abs() < 1e-4 && v.abs() < 1e-4 && e.abs() < 1e-4);
        assert!(!peg_hits_wall(&g, &slot));
        // Beyond the reach, beyond the angle, or far from the entrance: blocked.
        assert!(chamfer_guide(
            &at(0.01, SLOT_WIDTH * 0.5 + CHAMFER_REACH + 0.005, 0.0),
            &slot
        )
        .is_none());
        assert!(chamfer_guide(&at(0.01, 0.01, CHAMFER_ANGLE + 0.05), &slot).is_none());
        assert!(chamfer_guide(&at(-0.05, 0.01, 0.0), &slot).is_none());
    }

    #[test]
    fn grasp_tolerances() {
        let peg = Pose2::new(0.2, 0.5, 0.7);
        let g = peg_grasp_pose(&peg);
        assert!(peg_grasp_ok(&g, &peg));
        assert!(!peg_grasp_ok(&g.offset(0.0, 0.0, 0.5), &peg));
        let side = Pose2::at(g.to_world(Vec2::new(0.0, 0.03)), g.theta);
        assert!(!peg_grasp_ok(&side, &peg));
    }
}
