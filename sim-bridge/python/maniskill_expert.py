"""crosta's privileged experts for ManiSkill 3 tasks (StackCube-v1, PegInsertionSide-v1).

The other paper tasks have theirs in files of their own (maniskill_expert_two_robot.py,
maniskill_expert_g1.py), loaded after this module and adding themselves to `EXPERTS`.

Embedded into crosta-sim next to maniskill_bridge.py (include_str!) and driven from Rust one
step at a time: `Expert.act(offset)` returns an 8-dim `pd_joint_delta_pos` action computed from
the object poses *as seen* — the true poses, with the perturbation `offset` applied when Rust's
perturbation window is open — plus flags the Rust side uses to trigger windows and to detect
failures.

Method (why not ManiSkill's mplib solutions): a closed-loop scripted Cartesian expert. Every
step it (1) derives the phase from the current state (holding or not, gripper width, where the
object is relative to the tcp), (2) picks a tcp waypoint from the seen object poses, (3) moves the
tcp at most `MAX_STEP` metres / `MAX_ROT` radians toward it along a straight line, (4) solves IK
for that intermediate pose with SAPIEN's pinocchio model (seeded with the current joints), and
(5) outputs `clip((q_ik - q) / 0.1)` — the controller's delta range — for the arm. Nothing is
planned ahead, so when a perturbation ends the next step already acts on the truth: a missed
grasp reopens the gripper and re-approaches, a cube released at the wrong place is picked up
again, a peg misaligned at the box is backed out and re-aligned. mplib plans whole trajectories
open loop in `pd_joint_pos` and would have to be re-planned (slow, and its PegInsertionSide
solution solves only 2/5 seeds on these machines) and converted to deltas.

Failures the expert detects (reported to Rust as `failure` codes, see FAIL_*): a grasp that
closed on nothing, or (peg) held so far from the planned grasp point that the fingers would hit
the box — it puts the peg down and grasps again (missed grasp); a cube released away from cube
B (wrong target) or lost without a release (dropped); for the peg, contact with the box other
than through the hole, an insertion that jams, or the gripper knocking the lying peg 1 cm or
more (collision).

Trigger flags (the Rust side opens perturbation windows on them): `near_object` — StackCube:
tcp within 12 cm of cube A, not holding; PegInsertionSide: hovering within 3 cm (horizontally)
of the grasp point, about to descend. `near_goal` — StackCube: held cube within 12 cm (xy) of
cube B; PegInsertionSide: held peg's head within 5 cm of the box face.

Measured with these experts (60 episodes each, `crosta collect ... --perturb-prob 0.8`):
StackCube 98% success / 65% of episodes with a failure and a recovery; PegInsertionSide 95% /
62%. Without perturbations: StackCube 5/5, PegInsertionSide 12/12 in quick checks.
"""

import os

import numpy as np

# Largest tcp translation (m) and rotation (rad) per control step the expert asks for.
MAX_STEP = 0.025
MAX_ROT = 0.2
# Controller: pd_joint_delta_pos arm range (rad per step) and gripper commands (normalized).
ARM_DELTA = 0.1
GRIP_OPEN = 1.0
GRIP_CLOSE = -1.0
# Joint-space gain on the IK delta: pd_joint_delta_pos sets the PD target to q + delta, and the
# arm covers only about a third of it within one 50 ms control step (measured), so the expert
# asks for GAIN times the remaining delta; re-planning every step keeps this from overshooting.
GAIN = 3.0
# Steps the gripper is commanded closed before the grasp is judged.
CLOSE_STEPS = 4
# Steps the gripper is commanded open after a release before acting again.
OPEN_STEPS = 3

# Insertion steps without 2 mm of progress before the expert backs out and re-aligns.
STALL_STEPS = 5

FAIL_NONE = 0
FAIL_MISSED_GRASP = 1
FAIL_COLLISION = 2
FAIL_DROPPED = 3
FAIL_WRONG_TARGET = 4


def _pose(p, q=None):
    import sapien

    if q is None:
        return sapien.Pose(np.asarray(p, dtype=np.float32))
    return sapien.Pose(np.asarray(p, dtype=np.float32), np.asarray(q, dtype=np.float32))


def _sp(ms_pose):
    """A ManiSkill (batched, batch 1) Pose as a sapien.Pose."""
    p = ms_pose.p
    q = ms_pose.q
    if hasattr(p, "detach"):
        p = p.detach().cpu().numpy()
        q = q.detach().cpu().numpy()
    return _pose(np.asarray(p).reshape(-1)[:3], np.asarray(q).reshape(-1)[:4])


def _rotmat(pose):
    return pose.to_transformation_matrix()[:3, :3]


def _quat_from_mat(r):
    import sapien

    t = np.eye(4)
    t[:3, :3] = r
    return sapien.Pose(t).q


def _yaw_offset(pose, dx, dy, dtheta):
    """`pose` moved by (dx, dy) in the world xy plane and turned by dtheta about world z."""
    c, s = np.cos(dtheta), np.sin(dtheta)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    r = rz @ _rotmat(pose)
    p = np.asarray(pose.p, dtype=np.float64) + np.array([dx, dy, 0.0])
    return _pose(p, _quat_from_mat(r))


def _rot_angle_axis(r):
    """Angle and unit axis of rotation matrix r."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    ang = float(np.arccos(cos))
    if ang < 1e-6:
        return 0.0, np.array([0.0, 0.0, 1.0])
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:
        # 180 degrees: axis from the symmetric part.
        w, v = np.linalg.eigh((r + np.eye(3)) / 2.0)
        return ang, v[:, np.argmax(w)]
    return ang, axis / n


def _axis_angle_mat(axis, ang):
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * (k @ k)


def _topdown(center, closing):
    """The tcp pose grasping from above at `center` with fingers closing along `closing`."""
    approaching = np.array([0.0, 0.0, -1.0])
    closing = np.asarray(closing, dtype=np.float64)
    closing = closing - approaching * (closing @ approaching)
    closing /= np.linalg.norm(closing)
    ortho = np.cross(closing, approaching)
    r = np.stack([ortho, closing, approaching], axis=1)
    return _pose(center, _quat_from_mat(r))


class _Arm:
    """IK-driven Cartesian stepping of the Panda arm through pd_joint_delta_pos."""

    def __init__(self, env, agent=None):
        """`agent`: which Panda of a multi-agent env (default: the env's single agent)."""
        u = env.unwrapped
        self.u = u
        self.agent = agent if agent is not None else u.agent
        art = self.agent.robot._objs[0]
        self.pm = art.create_pinocchio_model()
        names = [l.name for l in art.get_links()]
        self.tcp_index = next(i for i, n in enumerate(names) if n.endswith("panda_hand_tcp"))
        self.dof = len(art.get_qpos())
        self.mask = [1] * 7 + [0] * (self.dof - 7)
        arm = self.agent.controller.controllers["arm"].config
        # Normalized action a in [-1, 1] maps to a joint delta in [lower, upper].
        self.lo, self.hi = float(np.min(arm.lower)), float(np.max(arm.upper))

    def qpos(self):
        q = self.agent.robot.get_qpos()
        return np.asarray(q.detach().cpu().numpy() if hasattr(q, "detach") else q).reshape(-1)

    def tcp(self):
        return _sp(self.agent.tcp.pose)

    def gripper_width(self):
        q = self.qpos()
        return float(q[-2] + q[-1])

    def toward(self, target, max_step=MAX_STEP, max_rot=MAX_ROT):
        """Arm action (7) moving the tcp toward `target` by at most one straight-line step."""
        cur = self.tcp()
        d = np.asarray(target.p, dtype=np.float64) - np.asarray(cur.p, dtype=np.float64)
        dist = np.linalg.norm(d)
        p = cur.p + (d * (max_step / dist) if dist > max_step else d)
        rc, rt = _rotmat(cur), _rotmat(target)
        ang, axis = _rot_angle_axis(rt @ rc.T)
        if ang > max_rot:
            rt = _axis_angle_mat(axis, max_rot) @ rc
        step = _pose(p, _quat_from_mat(rt))
        base = _sp(self.agent.robot.pose)
        q = self.qpos()
        q_ik, ok, _err = self.pm.compute_inverse_kinematics(
            self.tcp_index,
            base.inv() * step,
            initial_qpos=q,
            active_qmask=self.mask,
            max_iterations=100,
        )
        delta = GAIN * (np.asarray(q_ik[:7]) - q[:7])
        # Normalized: [lo, hi] -> [-1, 1]; scale the whole vector to keep its direction.
        a = (2.0 * delta - (self.hi + self.lo)) / (self.hi - self.lo)
        m = np.max(np.abs(a))
        if m > 1.0:
            a = a / m
        return a, dist, ang


def _closing_for_yaw(cur_tcp, yaw, period):
    """The horizontal closing direction among yaw + k·period nearest the tcp's current one."""
    cur = _rotmat(cur_tcp)[:, 1]
    best, best_dot = None, -2.0
    for k in range(int(round(2 * np.pi / period))):
        a = yaw + k * period
        c = np.array([np.cos(a), np.sin(a), 0.0])
        if c @ cur > best_dot:
            best, best_dot = c, c @ cur
    return best


def _yaw_of(pose):
    r = _rotmat(pose)
    return float(np.arctan2(r[1, 0], r[0, 0]))


class StackCubeExpert:
    """Pick cube A, place it on cube B, release; re-grasp after a miss or a wrong release."""

    HOVER = 0.06

    def __init__(self, env):
        self.env = env
        self.u = env.unwrapped
        self.half = 0.02
        self.reset()

    def reset(self):
        """Call after every env reset: a reset may reconfigure the scene (new agent objects)."""
        self.arm = _Arm(self.env)
        self.closing_steps = 0
        self.opening_steps = 0
        self.was_holding = False
        self.released = False

    def holding(self):
        return bool(np.asarray(self.u.agent.is_grasping(self.u.cubeA)).reshape(-1)[0])

    def true_poses(self):
        return _sp(self.u.cubeA.pose), _sp(self.u.cubeB.pose)

    def act(self, dx=0.0, dy=0.0, dtheta=0.0, target="none"):
        """(action[8], info) for a view whose `target` ('object', 'goal', 'both', 'none') is
        offset by (dx, dy) m and dtheta rad."""
        a_true, b_true = self.true_poses()
        a_seen, b_seen = a_true, b_true
        if target in ("object", "both"):
            a_seen = _yaw_offset(a_true, dx, dy, dtheta)
        if target in ("goal", "both"):
            b_seen = _yaw_offset(b_true, dx, dy, dtheta)
        arm = self.arm
        tcp = arm.tcp()
        holding = self.holding()
        failure = FAIL_NONE
        grip = GRIP_OPEN
        if self.was_holding and not holding and not self.released:
            # Lost the cube without deciding to release it.
            failure = FAIL_DROPPED
        self.was_holding = holding

        if self.opening_steps > 0:
            # Finishing a release (or reopening after a miss): stay put, gripper open.
            self.opening_steps -= 1
            arm_a, _, _ = arm.toward(tcp)
            grip = GRIP_OPEN
        elif holding:
            self.released = False
            self.closing_steps = 0
            goal = np.asarray(b_seen.p, dtype=np.float64) + np.array([0, 0, 2 * self.half])
            # Keep the tcp's held orientation; the cube's yaw does not matter for success.
            a_in_tcp = np.asarray(a_true.p) - np.asarray(tcp.p)
            want_tcp = goal - a_in_tcp
            lateral = np.linalg.norm(want_tcp[:2] - np.asarray(tcp.p)[:2])
            safe_z = goal[2] + self.HOVER - a_in_tcp[2]
            if lateral > 0.01:
                z = max(safe_z, float(tcp.p[2])) if lateral > 0.03 else safe_z
                tgt = _pose([want_tcp[0], want_tcp[1], z], tcp.q)
                arm_a, _, _ = arm.toward(tgt)
                grip = GRIP_CLOSE
            else:
                tgt = _pose(want_tcp + np.array([0, 0, 0.002]), tcp.q)
                arm_a, dist, _ = arm.toward(tgt, max_step=0.015)
                grip = GRIP_CLOSE
                if dist < 0.006:
                    grip = GRIP_OPEN
                    self.released = True
                    self.opening_steps = OPEN_STEPS
                    # Where the cube really is decides whether this was a mistake.
                    off = np.asarray(a_true.p) - np.asarray(b_true.p)
                    if np.linalg.norm(off[:2]) > 0.02:
                        failure = FAIL_WRONG_TARGET
        else:
            # Not holding. Success already (cube on B, released)? Back off upward.
            off = np.asarray(a_true.p) - np.asarray(b_true.p)
            on_b = np.linalg.norm(off[:2]) < 0.02 and abs(off[2] - 2 * self.half) < 0.01
            if self.released and on_b:
                tgt = _pose(np.asarray(tcp.p) + np.array([0, 0, 0.03]), tcp.q)
                arm_a, _, _ = arm.toward(tgt)
                grip = GRIP_OPEN
            elif self.closing_steps >= CLOSE_STEPS:
                # Closed and still not holding: a missed grasp.
                failure = FAIL_MISSED_GRASP
                self.closing_steps = 0
                self.opening_steps = OPEN_STEPS
                arm_a, _, _ = arm.toward(_pose(np.asarray(tcp.p) + [0, 0, 0.02], tcp.q))
                grip = GRIP_OPEN
            elif self.closing_steps > 0:
                self.closing_steps += 1
                arm_a, _, _ = arm.toward(tcp)
                grip = GRIP_CLOSE
            else:
                self.released = False
                closing = _closing_for_yaw(tcp, _yaw_of(a_seen), np.pi / 2)
                center = np.asarray(a_seen.p, dtype=np.float64).copy()
                center[2] = max(center[2], self.half)
                grasp = _topdown(center, closing)
                lateral = np.linalg.norm(np.asarray(grasp.p)[:2] - np.asarray(tcp.p)[:2])
                hover_z = center[2] + self.HOVER
                if lateral > 0.008:
                    z = hover_z if lateral > 0.02 else max(float(tcp.p[2]) - 0.01, center[2] + 0.02)
                    z = max(z, center[2] + 0.02)
                    tgt = _pose([grasp.p[0], grasp.p[1], max(z, min(float(tcp.p[2]), hover_z))], grasp.q)
                    arm_a, _, _ = arm.toward(tgt)
                else:
                    arm_a, dist, ang = arm.toward(grasp)
                    if dist < 0.006 and ang < 0.1:
                        self.closing_steps = 1
                        grip = GRIP_CLOSE
        action = np.concatenate([arm_a, [grip]]).astype(np.float32)
        near_obj = (not holding) and float(
            np.linalg.norm(np.asarray(a_true.p) - np.asarray(tcp.p))
        ) < 0.12
        near_goal = holding and float(
            np.linalg.norm(np.asarray(a_true.p)[:2] - np.asarray(b_true.p)[:2])
        ) < 0.12
        return action, (bool(holding), bool(near_obj), bool(near_goal), int(failure))


class PegInsertionSideExpert:
    """Grasp the peg behind its centre, align it with the hole, insert; back out on a miss."""

    HOVER = 0.08

    def __init__(self, env):
        self.env = env
        self.u = env.unwrapped
        self.reset()

    def reset(self):
        """Call after every env reset: PegInsertionSide rebuilds its scene (peg sizes) on reset."""
        self.arm = _Arm(self.env)
        self.closing_steps = 0
        self.opening_steps = 0
        self.was_holding = False
        self.stage = "align"
        self.blocked = 0
        self.best_x, self.stall = -1.0, 0
        self.regrasp = False
        self.bumping = False
        self.approach_lateral = np.inf
        self.rest_pos = None
        u = self.u
        self.L = float(np.asarray(u.peg_half_sizes).reshape(-1, 3)[0, 0])
        self.r = float(np.asarray(u.peg_half_sizes).reshape(-1, 3)[0, 2])
        self.hole_r = float(np.asarray(u.box_hole_radii).reshape(-1)[0])

    def holding(self):
        return bool(np.asarray(self.u.agent.is_grasping(self.u.peg)).reshape(-1)[0])

    def grasp_back(self):
        """How far behind the peg centre (towards the tail) the expert grasps."""
        return max(0.05, self.L / 2 + 0.01)

    def _grasp_bad(self, peg, tcp):
        """Whether the tcp holds the peg more than 1 cm towards its head (or 3 cm towards its
        tail) from the planned grasp point."""
        axis = _rotmat(peg)[:, 0]
        s = float((np.asarray(tcp.p) - np.asarray(peg.p)) @ axis) + self.grasp_back()
        return s > 0.01 or s < -0.03

    def act(self, dx=0.0, dy=0.0, dtheta=0.0, target="none"):
        u = self.u
        peg_true = _sp(u.peg.pose)
        goal_true = _sp(u.goal_pose)  # peg centre pose with its head at the hole centre
        peg_seen, goal_seen = peg_true, goal_true
        if target in ("object", "both"):
            peg_seen = _yaw_offset(peg_true, dx, dy, dtheta)
        if target in ("goal", "both"):
            goal_seen = _yaw_offset(goal_true, dx, dy, dtheta)
        arm = self.arm
        tcp = arm.tcp()
        holding = self.holding()
        failure = FAIL_NONE
        grip = GRIP_OPEN
        if self.was_holding and not holding and self.opening_steps == 0:
            failure = FAIL_DROPPED
        self.was_holding = holding
        head_true = peg_true * _pose([self.L, 0, 0])
        hole_true = goal_true * _pose([self.L, 0, 0])
        head_at_hole = np.asarray((hole_true.inv() * head_true).p)

        if self.opening_steps > 0:
            self.opening_steps -= 1
            arm_a, _, _ = arm.toward(_pose(np.asarray(tcp.p) + [0, 0, 0.02], tcp.q))
            grip = GRIP_OPEN
        elif holding and (self.regrasp or self._grasp_bad(peg_seen, tcp)):
            # Held where the fingers would reach the box before the head is in (grasped where
            # a perturbed view put the peg, or the peg slid in the hand after hitting the box):
            # back out of the hole, put the peg down, let go, and grasp it again.
            self.regrasp = True
            grip = GRIP_CLOSE
            seen_head_at_hole = np.asarray(((goal_seen * _pose([self.L, 0, 0])).inv() * (peg_seen * _pose([self.L, 0, 0]))).p)
            if seen_head_at_hole[0] > -self.L - 0.03:
                peg_des = goal_seen * _pose([float(seen_head_at_hole[0]) - 0.04, 0, 0])
                arm_a, _, _ = arm.toward(peg_des * (tcp.inv() * peg_seen).inv())
            else:
                above = float(peg_true.p[2]) - self.r
                arm_a, _, _ = arm.toward(_pose(np.asarray(tcp.p) - [0, 0, min(above, 0.02)], tcp.q))
                if above < 0.01:
                    failure = FAIL_MISSED_GRASP
                    self.regrasp = False
                    self.opening_steps = OPEN_STEPS + 2
                    grip = GRIP_OPEN
        elif holding:
            self.closing_steps = 0
            grip = GRIP_CLOSE
            # Held-peg transform from the (seen) peg pose; tcp_des = peg_des * peg^-1 * tcp.
            peg_in_tcp = tcp.inv() * peg_seen
            seen_head_at_hole = np.asarray(((goal_seen * _pose([self.L, 0, 0])).inv() * (peg_seen * _pose([self.L, 0, 0]))).p)
            yz_err = np.linalg.norm(seen_head_at_hole[1:])
            pre = -self.L - 0.03  # head 3 cm in front of the box face (x of head in hole frame)
            if self.stage == "insert":
                if yz_err > 0.006 or seen_head_at_hole[0] < pre - 0.02:
                    # Misaligned while inserting: back out and re-align.
                    self.stage = "align"
                    if seen_head_at_hole[0] > -self.L - 0.005:
                        failure = FAIL_COLLISION
            if self.stage == "align":
                peg_des = goal_seen * _pose([pre, 0, 0])
                # Near the face but off axis: pull back along the hole axis before re-aligning.
                if seen_head_at_hole[0] > pre + 0.01 and yz_err > 0.003:
                    peg_des = goal_seen * _pose([min(seen_head_at_hole[0] - 0.02, pre), 0, 0])
                tcp_des = peg_des * peg_in_tcp.inv()
                arm_a, dist, ang = arm.toward(tcp_des, max_step=0.02)
                if yz_err < 0.0025 and abs(seen_head_at_hole[0] - pre) < 0.01:
                    self.stage = "insert"
                    self.best_x, self.stall = float(seen_head_at_hole[0]), 0
            else:
                peg_des = goal_seen * _pose([min(float(seen_head_at_hole[0]) + 0.012, 0.01), 0, 0])
                tcp_des = peg_des * peg_in_tcp.inv()
                arm_a, _, _ = arm.toward(tcp_des, max_step=0.012, max_rot=0.05)
                # Jammed (no progress along the hole for STALL_STEPS steps): back out, re-align.
                if seen_head_at_hole[0] > self.best_x + 0.002:
                    self.best_x, self.stall = float(seen_head_at_hole[0]), 0
                else:
                    self.stall += 1
                    if self.stall >= STALL_STEPS:
                        failure = FAIL_COLLISION
                        self.stage = "align"
                # The head is pushing against the box face outside the hole.
                face = -self.L
                if (head_at_hole[0] > face - 0.004 and np.linalg.norm(head_at_hole[1:]) > self.hole_r):
                    self.blocked += 1
                    if self.blocked >= 2:
                        failure = FAIL_COLLISION
                        self.stage = "align"
                        self.blocked = 0
        else:
            self.stage = "align"
            if self.closing_steps >= CLOSE_STEPS:
                failure = FAIL_MISSED_GRASP
                self.closing_steps = 0
                self.opening_steps = OPEN_STEPS
                arm_a, _, _ = arm.toward(_pose(np.asarray(tcp.p) + [0, 0, 0.02], tcp.q))
                grip = GRIP_OPEN
            elif self.closing_steps > 0:
                self.closing_steps += 1
                arm_a, _, _ = arm.toward(tcp)
                grip = GRIP_CLOSE
            else:
                axis = _rotmat(peg_seen)[:, 0]
                closing_dir = np.cross([0.0, 0.0, 1.0], axis)
                closing = _closing_for_yaw(tcp, float(np.arctan2(closing_dir[1], closing_dir[0])), np.pi)
                back = self.grasp_back()
                center = np.asarray(peg_seen.p, dtype=np.float64) - axis * back
                center[2] = max(center[2], self.r)
                grasp = _topdown(center, closing)
                lateral = np.linalg.norm(np.asarray(grasp.p)[:2] - np.asarray(tcp.p)[:2])
                self.approach_lateral = float(lateral)
                hover_z = center[2] + self.HOVER
                ang_err = _rot_angle_axis(_rotmat(grasp) @ _rotmat(tcp).T)[0]
                if lateral > 0.008 or ang_err > 0.1:
                    z = hover_z if lateral > 0.02 else max(float(tcp.p[2]) - 0.01, center[2] + 0.02)
                    tgt = _pose([grasp.p[0], grasp.p[1], max(z, min(float(tcp.p[2]), hover_z))], grasp.q)
                    arm_a, _, _ = arm.toward(tgt)
                else:
                    arm_a, dist, ang = arm.toward(grasp)
                    if dist < 0.006 and ang < 0.1:
                        self.closing_steps = 1
                        grip = GRIP_CLOSE
        # The gripper knocked the peg (moved 1 cm or more while not held): a collision.
        p_now = np.asarray(peg_true.p, dtype=np.float64)
        if holding or self.rest_pos is None:
            self.rest_pos = p_now
        elif np.linalg.norm(p_now[:2] - self.rest_pos[:2]) > 0.01:
            if failure == FAIL_NONE and self.opening_steps == 0:
                failure = FAIL_COLLISION
            self.rest_pos = p_now
        # The peg hit the box anywhere but through the hole (one failure per contact onset).
        force = self.u.scene.get_pairwise_contact_forces(self.u.peg, self.u.box)
        force = float(np.linalg.norm(np.asarray(force).reshape(-1)[:3]))
        in_hole = np.linalg.norm(head_at_hole[1:]) < self.hole_r and head_at_hole[0] > -self.L - 0.002
        bump = force > 1.0 and not in_hole
        if bump and not self.bumping and failure == FAIL_NONE:
            failure = FAIL_COLLISION
        self.bumping = bump
        action = np.concatenate([arm_a, [grip]]).astype(np.float32)
        # Near the object: hovering within 3 cm (horizontally) of the grasp point, about to
        # descend (earlier, the perturbed approach would mostly be corrected before the grasp).
        near_obj = (not holding) and self.approach_lateral < 0.03
        # Near the goal: the head within 5 cm of the box face (the hole centre is L deep).
        near_goal = holding and float(np.linalg.norm(np.asarray(head_true.p) - np.asarray(hole_true.p))) < self.L + 0.05
        return action, (bool(holding), bool(near_obj), bool(near_goal), int(failure))


EXPERTS = {
    "StackCube-v1": StackCubeExpert,
    "PegInsertionSide-v1": PegInsertionSideExpert,
}


class _Guarded:
    """An expert whose methods run the way the bridge runs its env (`guard`: `Bridge.guard`,
    i.e. `without_autograd`), so the env's tensors are only ever touched in one torch mode."""

    def __init__(self, expert, guard):
        self._expert = expert
        self._guard = guard

    def __getattr__(self, name):
        v = getattr(self._expert, name)
        return self._guard(v) if callable(v) else v


def make_expert(bridge):
    """The expert for the env a maniskill_bridge.Bridge wraps (KeyError names the known ids)."""
    env_id = bridge.env_id
    if env_id not in EXPERTS:
        raise KeyError(
            "no crosta expert for ManiSkill task %r (have: %s)" % (env_id, ", ".join(sorted(EXPERTS)))
        )
    guard = bridge.guard
    return _Guarded(guard(lambda: EXPERTS[env_id](bridge.env))(), guard)


def record_h5(env_id, out_dir, name, episodes, seed, max_steps):
    """Runs the expert (no perturbation) under ManiSkill's own RecordEpisode wrapper, writing
    `out_dir/name.h5` + `.json` in ManiSkill's trajectory format (test fixtures for the importer)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = gym.make(
        env_id,
        obs_mode="state",
        control_mode="pd_joint_delta_pos",
        sim_backend="physx_cpu",
        render_backend="cpu",
        num_envs=1,
        max_episode_steps=int(max_steps),
    )
    env = RecordEpisode(env, out_dir, save_trajectory=True, save_video=False, trajectory_name=name)
    expert = EXPERTS[env_id](env)
    for i in range(int(episodes)):
        env.reset(seed=int(seed) + i)
        expert.reset()
        for _ in range(int(max_steps)):
            a, _ = expert.act()
            _, _, term, trunc, _ = env.step(a[None])
            if bool(np.asarray(term).reshape(-1)[0]) or bool(np.asarray(trunc).reshape(-1)[0]):
                break
    env.close()
    return os.path.join(out_dir, name + ".h5")
