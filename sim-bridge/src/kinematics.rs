//! Kinematics of the planar 3-joint arm: forward kinematics to the gripper centre and
//! analytic inverse kinematics (wrist point from the tool pose, then a 2-link solution).

use crate::geom::{wrap_angle, Pose2, Vec2};
use crate::joints::JOINT_LIMITS;

/// Number of revolute joints.
pub const NUM_JOINTS: usize = 3;
/// Link lengths from the base outward (m).
pub const LINK_LENGTHS: [f32; NUM_JOINTS] = [0.42, 0.38, 0.15];
/// Distance from the last link's tip to the gripper centre, along the heading (m).
pub const TOOL_OFFSET: f32 = 0.06;

/// Joint positions in the plane: base, elbow, wrist, last-link tip.
pub fn joint_points(q: &[f32; NUM_JOINTS]) -> [Vec2; NUM_JOINTS + 1] {
    let mut pts = [Vec2::default(); NUM_JOINTS + 1];
    let mut a = 0.0;
    for i in 0..NUM_JOINTS {
        a += q[i];
        pts[i + 1] = pts[i] + Vec2::from_angle(a) * LINK_LENGTHS[i];
    }
    pts
}

/// The gripper centre pose (heading = direction of the last link).
pub fn tool_pose(q: &[f32; NUM_JOINTS]) -> Pose2 {
    let pts = joint_points(q);
    let a = q[0] + q[1] + q[2];
    Pose2::at(
        pts[NUM_JOINTS] + Vec2::from_angle(a) * TOOL_OFFSET,
        wrap_angle(a),
    )
}

/// Joint angles that put the gripper centre at `target`, choosing the in-limit solution closest
/// to `q_ref`; targets out of reach are pulled to the nearest reachable wrist distance.
/// `None` when both elbow solutions violate the joint limits.
pub fn inverse(target: &Pose2, q_ref: &[f32; NUM_JOINTS]) -> Option<[f32; NUM_JOINTS]> {
    let (q, violation) = inverse_nearest(target, q_ref);
    (violation == 0.0).then_some(q)
}

/// Like [`inverse`] but always answers: the elbow solution with the least joint-limit violation
/// (ties: closest to `q_ref`), clamped into the limits, and that violation (rad, 0 when exact).
pub fn inverse_nearest(target: &Pose2, q_ref: &[f32; NUM_JOINTS]) -> ([f32; NUM_JOINTS], f32) {
    let a = inverse_branch(target, q_ref, true);
    let b = inverse_branch(target, q_ref, false);
    let cost = |q: &[f32; NUM_JOINTS]| -> f32 {
        q.iter().zip(q_ref).map(|(x, y)| (x - y) * (x - y)).sum()
    };
    if a.1 < b.1 || (a.1 == b.1 && cost(&a.0) <= cost(&b.0)) {
        a
    } else {
        b
    }
}

/// The IK solution with elbow angle of sign `elbow_positive` (base angle nearest `q_ref`),
/// clamped into the joint limits, and its limit violation (rad).
pub fn inverse_branch(
    target: &Pose2,
    q_ref: &[f32; NUM_JOINTS],
    elbow_positive: bool,
) -> ([f32; NUM_JOINTS], f32) {
    let [l1, l2, l3] = LINK_LENGTHS;
    let w = target.pos() - target.dir() * (l3 + TOOL_OFFSET);
    let r2 = w.dot(w);
    // Law of cosines for the elbow angle; clamping = nearest reachable configuration.
    let c = ((r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0);
    let s_abs = (1.0 - c * c).max(0.0).sqrt();
    let s = if elbow_positive { s_abs } else { -s_abs };
    let q1 = s.atan2(c);
    let q0 = w.y.atan2(w.x) - (l2 * s).atan2(l1 + l2 * c);
    let q0 = q_ref[0] + wrap_angle(q0 - q_ref[0]);
    let q2 = wrap_angle(target.theta - q0 - q1);
    let mut q = [q0, q1, q2];
    let mut violation = 0.0;
    for (v, (lo, hi)) in q.iter_mut().zip(JOINT_LIMITS.iter()) {
        let cl = v.clamp(*lo, *hi);
        violation += (*v - cl).abs();
        *v = cl;
    }
    (q, violation)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_inverts_fk() {
        let q_ref = [1.5, 0.8, -0.5];
        for (x, y, th) in [
            (0.1, 0.6, 1.4),
            (-0.3, 0.5, 2.0),
            (0.35, 0.45, 0.3),
            (0.0, 0.8, 1.57),
        ] {
            let t = Pose2::new(x, y, th);
            let q = inverse(&t, &q_ref).expect("reachable");
            let p = tool_pose(&q);
            assert!(
                (p.x - x).abs() < 1e-4 && (p.y - y).abs() < 1e-4,
                "{p:?} vs {t:?}"
            );
            assert!(wrap_angle(p.theta - th).abs() < 1e-4);
        }
    }
}
