//! The joint model: normalized joint-position-delta actions (like ManiSkill `pd_joint_delta_pos`)
//! tracked by a stable first-order lag with joint limits, plus an absolute-command gripper.

use crate::kinematics::NUM_JOINTS;

/// Control frequency (Hz).
pub const CONTROL_HZ: f32 = 20.0;
/// Radians of joint target change per unit of normalized arm action.
pub const DELTA_SCALE: f32 = 0.1;
/// Joint limits (rad): base, elbow, wrist.
pub const JOINT_LIMITS: [(f32, f32); NUM_JOINTS] = [(-1.9, 5.0), (-3.0, 3.0), (-2.8, 2.8)];
/// Joint tracking time constant (s).
pub const JOINT_TAU: f32 = 0.03;
/// Gripper time constant (s).
pub const GRIP_TAU: f32 = 0.06;

/// Per-step gain of the exact discretization of a first-order lag: `1 - exp(-dt/τ)` ∈ (0, 1),
/// so tracking is stable and never overshoots.
pub fn lag_gain(tau: f32) -> f32 {
    1.0 - (-(1.0 / CONTROL_HZ) / tau).exp()
}

/// Arm joint angles and gripper closure (0 = open, 1 = closed).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmState {
    /// Joint angles (rad).
    pub q: [f32; NUM_JOINTS],
    /// Gripper closure in [0, 1].
    pub grip: f32,
}

impl ArmState {
    /// The state after one control step under `action` (already validated, length joints+1).
    /// Arm: target = clamp(q + 0.1·a); gripper: a = +1 open, −1 closed (absolute).
    pub fn advanced(&self, action: &[f32]) -> ArmState {
        let ga = lag_gain(JOINT_TAU);
        let mut q = self.q;
        for i in 0..NUM_JOINTS {
            let (lo, hi) = JOINT_LIMITS[i];
            let a = action[i].clamp(-1.0, 1.0);
            let target = (self.q[i] + DELTA_SCALE * a).clamp(lo, hi);
            q[i] = (self.q[i] + ga * (target - self.q[i])).clamp(lo, hi);
        }
        let g_target = (1.0 - action[NUM_JOINTS].clamp(-1.0, 1.0)) * 0.5;
        let grip = self.grip + lag_gain(GRIP_TAU) * (g_target - self.grip);
        ArmState { q, grip }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn respects_limits_and_converges() {
        let mut s = ArmState {
            q: [4.9, 0.0, 0.0],
            grip: 0.0,
        };
        for _ in 0..50 {
            s = s.advanced(&[1.0, 0.5, -1.0, -1.0]);
        }
        assert!(s.q[0] <= JOINT_LIMITS[0].1 && s.q[2] >= JOINT_LIMITS[2].0);
        assert!((s.q[2] - JOINT_LIMITS[2].0).abs() < 1e-4);
        assert!(s.grip > 0.99);
        let g = lag_gain(JOINT_TAU);
        assert!(g > 0.0 && g < 1.0);
    }
}
