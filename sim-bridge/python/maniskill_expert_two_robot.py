"""crosta's privileged expert for ManiSkill 3's TwoRobotStackCube-v1 (two coordinated Pandas).

Loaded by crosta-sim after maniskill_expert.py (whose `_Arm`, pose helpers, FAIL_* codes and
`EXPERTS` table it uses; it registers itself there) and driven the same way: `act(...)` returns
the 16-dim action (left arm `panda_wristcam-0` then right arm `panda_wristcam-1`, each 7 joint
deltas + gripper, the bridge's sorted-key layout) and the (holding, near_object, near_goal,
failure) flags.

The scene: the left Panda stands at y = -0.75 and can reach only the blue cube A (y ≈ -0.15),
the right Panda at y = +0.75 only the green cube B (y ≈ +0.15); the goal region (radius 6 cm)
lies at y = -0.1, at the edge of the right arm's reach. Success: B on the goal region, A on B,
both released.

What it observes: each arm's tcp and joints, the true poses of both cubes and the goal region,
and each arm's `is_grasping`. The perturbation view is per arm: `object` offsets what each arm
is about to grasp (A for the left, B for the right), `goal` where each arm puts its cube (the
goal region for the right, cube B as the stacking target for the left).

Method: each arm runs the closed-loop pick-and-place of the StackCube expert (`_PickPlace`: the
phase is derived from the current state every step, one bounded Cartesian step toward a tcp
waypoint, IK with SAPIEN's pinocchio model, joint deltas), and a coordinator decides what each
arm may do from the true state:
1. The left arm picks A at once and carries it to a waiting pose (12 cm up, pulled back to
   y = -0.28), clearing the goal region (A may start on it).
2. The right arm picks B with its hand pitched 0.35 rad toward the goal (top-down the goal is out
   of its reach), carries it over, and lowers it onto the goal region 3 cm on its own side of the
   centre — only once A and the left hand are at least 10 cm (xy) from that spot. It releases
   and parks at y = +0.25, 20 cm up, out of the left arm's way.
3. The left arm stacks A on B only once B lies released on the goal region and the right hand
   is more than 15 cm (xy) from B; then it releases and backs off upward.
Nothing is planned ahead, so after a perturbation window the next step already acts on the
truth: a grasp that closed on nothing reopens and re-approaches; B released off the goal region
is picked up and placed again (the left arm keeps waiting); A released beside B is picked up
and stacked again; if B is pushed off the goal later, the right arm places it again.

Failures it reports: a missed grasp (either arm), a cube released away from its target (B off
the goal region, A off B: wrong target), a cube lost without a release (dropped). Trigger flags:
`near_object` — an arm not holding has its tcp within 12 cm of its cube; `near_goal` — A held
within 12 cm (xy) of B, the left arm allowed to stack (only the stacking: the right arm, at the
edge of its reach, mostly cannot get to an offset goal region, so its windows passed without a
mistake).

Measured (`crosta collect --env maniskill:TwoRobotStackCube-v1 --episodes 60 --seed 0`, the
defaults: perturb-prob 0.8, windows of 15–25 steps, 300-step limit): success 0.967, recovery
episodes 0.617, perturbed steps 0.113, mean length 151; clean episodes take 105–130 steps.

What fails when it fails: a cube knocked over onto an edge by a perturbed grasp cannot be
grasped top-down and stays there; a perturbed right hand that pushes B beyond y ≈ -0.13 leaves
it out of reach; an episode that needs several recoveries can run out of steps.
"""

import numpy as np

import crosta_maniskill_expert as base
from crosta_maniskill_expert import (
    CLOSE_STEPS,
    FAIL_DROPPED,
    FAIL_MISSED_GRASP,
    FAIL_NONE,
    FAIL_WRONG_TARGET,
    GRIP_CLOSE,
    GRIP_OPEN,
    OPEN_STEPS,
    _Arm,
    _closing_for_yaw,
    _pose,
    _quat_from_mat,
    _sp,
    _yaw_of,
    _yaw_offset,
)

HALF = 0.02  # cube half size (m)
HOVER = 0.06  # approach distance above (along the approach axis) a grasp or a placement
RIGHT_PITCH = 0.35  # the right hand's tilt toward the goal (rad), for reach
PLACE_SHIFT = 0.03  # B is put this far (m) from the goal centre toward the right robot
CLEAR = 0.10  # the right arm lowers B only with A and the left tcp this far (xy) from the spot
RIGHT_AWAY = 0.15
HELD_STEPS = 3  # a cube counts as held (so losing it as a drop) after this many steps in hand
PLACE_TOL = 0.025  # B released farther (xy, m) from its spot is a wrong target and re-placed  # the left arm stacks only with the right tcp this far (xy) from B


def _grasp_pose(center, closing, tilt_dir, pitch):
    """Tcp pose grasping at `center` with fingers closing along horizontal `closing`, approaching
    from above, tilted by `pitch` rad so the approach leans along `tilt_dir` (horizontal)."""
    closing = np.asarray(closing, dtype=np.float64)
    closing = closing - closing[2] * np.array([0, 0, 1.0])
    closing /= np.linalg.norm(closing)
    lean = np.asarray(tilt_dir, dtype=np.float64)
    lean = lean - (lean @ closing) * closing
    lean[2] = 0.0
    n = np.linalg.norm(lean)
    lean = lean / n if n > 1e-9 else np.zeros(3)
    approaching = np.array([0.0, 0.0, -np.cos(pitch)]) + np.sin(pitch) * lean
    ortho = np.cross(closing, approaching)
    r = np.stack([ortho, closing, approaching], axis=1)
    return _pose(center, _quat_from_mat(r))


class _PickPlace:
    """One arm's closed-loop pick-and-place of one cube (phases derived from the state)."""

    def __init__(self, env, agent, pitch):
        self.arm = _Arm(env, agent)
        self.agent = agent
        self.pitch = pitch
        self.closing_steps = 0
        self.opening_steps = 0
        self.hold_steps = 0
        self.released = False
        self.approach_dist = np.inf

    def holding(self, cube):
        return bool(np.asarray(self.agent.is_grasping(cube)).reshape(-1)[0])

    def step(self, cube, seen, true, place, may_place, wait, done, placed_ok, avoid=None):
        """(arm action[7], gripper, failure) for one step.

        cube: the actor; seen/true: its seen and true pose; place: where its centre goes (seen);
        may_place: whether lowering it there is allowed now; wait: tcp position to hold it at
        otherwise; done: whether the task of this arm is finished (true state; then `wait` is
        the parking position); placed_ok: whether the cube, released now, sits right (truth);
        avoid: position of another cube the fingers must not push while grasping."""
        arm = self.arm
        tcp = arm.tcp()
        holding = self.holding(cube)
        failure = FAIL_NONE
        grip = GRIP_OPEN
        if self.hold_steps >= HELD_STEPS and not holding and not self.released:
            failure = FAIL_DROPPED
        self.hold_steps = self.hold_steps + 1 if holding else 0
        self.approach_dist = np.inf
        tcp_p = np.asarray(tcp.p, dtype=np.float64)
        if self.opening_steps > 0:
            self.opening_steps -= 1
            arm_a, _, _ = arm.toward(tcp)
        elif holding:
            self.released = False
            self.closing_steps = 0
            grip = GRIP_CLOSE
            cube_in_tcp = np.asarray(true.p) - tcp_p
            if not may_place:
                # Lift first, then move over to the waiting position.
                up = max(float(wait[2]), float(tcp_p[2]))
                if float(tcp_p[2]) < wait[2] - 0.02:
                    tgt = _pose([tcp_p[0], tcp_p[1], up], tcp.q)
                else:
                    tgt = _pose(wait, tcp.q)
                arm_a, _, _ = arm.toward(tgt)
            else:
                want = np.asarray(place, dtype=np.float64) - cube_in_tcp
                lateral = np.linalg.norm(want[:2] - tcp_p[:2])
                safe_z = want[2] + HOVER
                if lateral > 0.01:
                    z = max(safe_z, float(tcp_p[2])) if lateral > 0.03 else safe_z
                    arm_a, _, _ = arm.toward(_pose([want[0], want[1], z], tcp.q))
                else:
                    arm_a, dist, _ = arm.toward(_pose(want + [0, 0, 0.002], tcp.q), max_step=0.015)
                    if dist < 0.006:
                        grip = GRIP_OPEN
                        self.released = True
                        self.opening_steps = OPEN_STEPS
                        if not placed_ok:
                            failure = FAIL_WRONG_TARGET
        elif done and self.released:
            # Finished: back off to the parking position, gripper open.
            if float(tcp_p[2]) < wait[2] - 0.03:
                tgt = _pose(tcp_p + [0, 0, 0.03], tcp.q)
            else:
                tgt = _pose(wait, tcp.q)
            arm_a, _, _ = arm.toward(tgt)
        elif self.closing_steps >= CLOSE_STEPS:
            failure = FAIL_MISSED_GRASP
            self.closing_steps = 0
            self.opening_steps = OPEN_STEPS
            arm_a, _, _ = arm.toward(_pose(tcp_p + [0, 0, 0.02], tcp.q))
        elif self.closing_steps > 0:
            self.closing_steps += 1
            arm_a, _, _ = arm.toward(tcp)
            grip = GRIP_CLOSE
        else:
            self.released = False
            center = np.asarray(seen.p, dtype=np.float64).copy()
            center[2] = max(center[2], HALF)
            base_p = np.asarray(_sp(self.agent.robot.pose).p, dtype=np.float64)
            closing = _closing_for_yaw(tcp, _yaw_of(seen), np.pi / 2)
            if avoid is not None and np.linalg.norm(np.asarray(avoid)[:2] - center[:2]) < 0.12:
                # Another cube close by: close along the face axis across the line to it, so
                # the fingers do not push it away.
                to = np.asarray(avoid, dtype=np.float64) - center
                to[2] = 0.0
                to /= max(np.linalg.norm(to), 1e-9)
                other = np.cross([0.0, 0.0, 1.0], closing)
                if abs(other @ to) < abs(closing @ to):
                    closing = other
            grasp = _grasp_pose(center, closing, center - base_p, self.pitch)
            approach = base._rotmat(grasp)[:, 2]
            rel = tcp_p - center
            back = -float(rel @ approach)  # how far behind the grasp point along the approach
            lateral = float(np.linalg.norm(rel + back * approach))
            self.approach_dist = float(np.linalg.norm(rel))
            if lateral > 0.008:
                s = HOVER if lateral > 0.02 else max(back - 0.01, 0.02)
                s = max(s, min(back, HOVER))
                arm_a, _, _ = arm.toward(_pose(center - s * approach, grasp.q))
            else:
                arm_a, dist, ang = arm.toward(grasp)
                if dist < 0.006 and ang < 0.1:
                    self.closing_steps = 1
                    grip = GRIP_CLOSE
        return arm_a, grip, failure


class TwoRobotStackCubeExpert:
    """Left arm: pick A, wait clear of the goal, stack A on B. Right arm: pick B, put it on the
    goal region, park. See the module docstring for the coordination."""

    LEFT_WAIT_Y = -0.28
    WAIT_Z = 0.12
    PARK = (0.0, 0.25, 0.20)

    def __init__(self, env):
        self.env = env
        self.u = env.unwrapped
        self.reset()

    def reset(self):
        """Call after every env reset."""
        u = self.u
        self.left = _PickPlace(self.env, u.left_agent, 0.0)
        self.right = _PickPlace(self.env, u.right_agent, RIGHT_PITCH)
        self.left_wait = None

    def act(self, dx=0.0, dy=0.0, dtheta=0.0, target="none"):
        u = self.u
        a_true, b_true = _sp(u.cubeA.pose), _sp(u.cubeB.pose)
        g_true = np.asarray(_sp(u.goal_region.pose).p, dtype=np.float64)
        obj = target in ("object", "both")
        goal = target in ("goal", "both")
        a_seen = _yaw_offset(a_true, dx, dy, dtheta) if obj else a_true
        b_seen_obj = _yaw_offset(b_true, dx, dy, dtheta) if obj else b_true
        b_seen_goal = _yaw_offset(b_true, dx, dy, dtheta) if goal else b_true
        g_seen = g_true + np.array([dx, dy, 0.0]) if goal else g_true
        a_p, b_p = np.asarray(a_true.p), np.asarray(b_true.p)
        left_tcp = np.asarray(self.left.arm.tcp().p)
        right_tcp = np.asarray(self.right.arm.tcp().p)
        left_holding = self.left.holding(u.cubeA)
        right_holding = self.right.holding(u.cubeB)

        # Right arm: B onto the goal region, PLACE_SHIFT toward its own base.
        b_place_true = g_true + np.array([0.0, PLACE_SHIFT, HALF - g_true[2]])
        b_place_seen = g_seen + np.array([0.0, PLACE_SHIFT, HALF - g_seen[2]])
        spot = b_place_true[:2]
        right_may = (
            np.linalg.norm(a_p[:2] - spot) > CLEAR and np.linalg.norm(left_tcp[:2] - spot) > CLEAR
        )
        # B counts as placed within PLACE_TOL of the spot (well inside the goal region), or
        # anywhere on the goal region once A sits on it (the stacking may nudge it).
        off = a_p - b_p
        a_on_b = np.linalg.norm(off[:2]) < 0.02 and abs(off[2] - 2 * HALF) < 0.01
        b_at_spot = np.linalg.norm(b_p[:2] - spot) < PLACE_TOL and b_p[2] < HALF + 0.01
        b_on_goal = np.linalg.norm(b_p[:2] - g_true[:2]) < float(u.goal_radius) - 0.01
        b_placed = b_at_spot or (a_on_b and b_on_goal)
        r_arm, r_grip, r_fail = self.right.step(
            u.cubeB, b_seen_obj, b_true, b_place_seen, right_may, np.array(self.PARK),
            done=b_placed, placed_ok=b_at_spot,
        )

        # Left arm: A to its waiting pose, then onto B once B is placed and the right arm away.
        if self.left_wait is None:
            self.left_wait = np.array([float(a_p[0]), self.LEFT_WAIT_Y, self.WAIT_Z])
        b_ready = b_placed and not right_holding and np.linalg.norm(right_tcp[:2] - b_p[:2]) > RIGHT_AWAY
        a_place_seen = np.asarray(b_seen_goal.p, dtype=np.float64) + np.array([0, 0, 2 * HALF])
        park_left = np.array([float(left_tcp[0]), float(left_tcp[1]), 0.2])
        l_arm, l_grip, l_fail = self.left.step(
            u.cubeA, a_seen, a_true, a_place_seen, b_ready,
            park_left if a_on_b else self.left_wait,
            done=a_on_b, placed_ok=np.linalg.norm(off[:2]) < 0.02, avoid=b_p,
        )

        action = np.concatenate([l_arm, [l_grip], r_arm, [r_grip]]).astype(np.float32)
        failure = l_fail if l_fail != FAIL_NONE else r_fail
        holding = left_holding or right_holding
        near_obj = (not left_holding and self.left.approach_dist < 0.12) or (
            not right_holding and self.right.approach_dist < 0.12
        )
        # Only the stacking opens goal windows: the right arm, at the edge of its reach, mostly
        # cannot get to an offset goal, so its window would pass without a mistake.
        near_goal = left_holding and b_ready and np.linalg.norm(a_p[:2] - b_p[:2]) < 0.12
        return action, (bool(holding), bool(near_obj), bool(near_goal), int(failure))


base.EXPERTS["TwoRobotStackCube-v1"] = TwoRobotStackCubeExpert
