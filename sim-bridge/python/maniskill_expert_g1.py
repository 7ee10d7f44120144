"""crosta's privileged expert for ManiSkill 3's UnitreeG1TransportBox-v1 (G1 upper body).

Loaded by crosta-sim after maniskill_expert.py (whose pose helpers, FAIL_* codes and `EXPERTS`
table it uses; it registers itself there) and driven the same way: `act(...)` returns the
25-dim `pd_joint_delta_pos` action (torso, the two 5-joint arms interleaved left/right, the 14
finger joints, in the controller's joint order) and the (holding, near_object, near_goal,
failure) flags.

The scene: the G1's upper body stands between two tables, facing +x (torso angle 0); the box
(36 × 24 × 24 cm, 4 kg) lies on the table at y ≈ -0.37 (torso angle ≈ -1.4 faces it); it must
end resting on the other table (y > 0.3), released.

What it observes: the joint positions, both palms' poses, the box pose (as seen: offset inside a
perturbation window) and the contact forces between each hand and the box.

Method: a closed-loop two-hand Cartesian expert. Every step it derives the phase from the state
— holding (both hands press on the box with more than 10 N, as ManiSkill's own grasp test, and
the box as seen still sits where it sat between the hands at the grasp) or not, where the box
is — and then
1. turns the torso (one joint, a bounded step toward the wanted angle) with the arms raised
   sideways in the start pose, clear of the box, until it faces the box;
2. gives each hand a target on the box's end face (its ±x face, 9 cm toward the robot, 5 cm
   above the centre) with the palm facing the face and the fingers level, pointing away from
   the robot — on the near end of a turned box the target slides along the face away from the
   robot until the pre-grasp lies `MIN_DEPTH` in front of the root (nearer, the forearm cannot
   lie behind a hand whose fingers point away, and the hand circled over the face without
   coming down): first 10 cm above and 8 cm outside the face, then down, then `SQUEEZE` inside it
   — the arms' PD drives pressing on the box are the squeeze force (arm gain doubled while
   pressing, `SQUEEZE_GAIN`, so a box near the arms' full reach is held too; fingers flat; the
   thumbs, which stick out of the palm, hook round the box's near edge). When the box is seen
   somewhere else (its pre-grasp targets jump by more than 4 cm in a step) the hands first rise
   straight up, the torso still, so they never sweep across the box;
3. solves both 5-joint arms (and, while grasping, the torso within 0.4 rad of the facing
   angle) by damped least squares on both palms' positions, normals and finger directions
   (numerical Jacobian of SAPIEN's pinocchio forward kinematics, joint limits applied, warm
   started from the previous solution) and outputs the clipped joint deltas. Holding, it lifts
   the box 5 cm and lets the grip settle for `SETTLE_STEPS` (its target anchored in the torso
   frame at the grasp, so the target does not chase the box the hands move), then lifts it to
   16 cm, turns to the other table, moves the box over the place point, lowers it and opens
   the hands: each backs off along its own palm normal and 5 cm toward the robot (so the
   thumbs draw the box closer instead of pushing it away), then up.
Nothing is planned ahead, so after a perturbation window the next step acts on the truth: hands
that closed on nothing (missed grasp) back off and re-approach; a box dropped back on the table
is grasped again there; a box put down off the goal table's success region (wrong target) is
grasped again and moved.

Perturbations. Object windows (`near_object`: both hands within 8 cm of their outside-the-face
targets, about to squeeze) offset the box as seen: the hands squeeze where it is not (missed
grasp) or push it. ManiSkill's goal is the whole other table, so an offset place point cannot
make a mistake, and the box is the task's only world element in the state; so a goal window —
opened while carrying, `near_goal` is set from the first held step, when the carry toward the
goal starts — offsets the held box as seen (and the place point). The expert then sees the box
out of its grip (more than `SLIP_TOL` from where it sat between the hands), opens the hands to
grasp it where it is seen, and the box, lifted 5 cm over its own table, drops back on it; after
the window it is grasped again where it truly lies.

Failures it reports: missed grasp (hands at the squeeze targets, no two-hand contact within
`GRASP_STEPS`, or a grip given up while the box still rests on the table), dropped (contact lost
while carrying, or a grip given up in the air, before facing the goal table), wrong target (put
down off the goal table's success region). A grip given up over the goal table is a put-down,
judged by where the box lands: ManiSkill ends the episode as a success as soon as the box rests
there released, so a flag would count a recovery that never happened.

Measured: docs/maniskill.md §7 and the README's ManiSkill table (60 episodes from seed 0, and
30 from seed 1000 to check it is not fitted to the first 60).

What fails when it fails: a box lying toward one end of the robot's reach (x ≳ 0.04, its far
end beyond the spread arms) — the two-hand least squares turns the torso toward the far hand,
the near arm then reaches across the body, its joints stall against it at the squeeze, and
the far hand alone pushes the box further away (then out of reach: the hands stop short and
the expert retries until the step limit); a box turned by a perturbed squeeze or pushed beyond
y ≈ -0.45 leaves the spread arms' reach the same way, or is held too weakly and dropped again;
a box dropped onto the floor cannot be reached (the legs are fixed). The hands reach the faces
at different times, so the first squeeze often pushes the box a few centimetres and misses
(flagged; the re-grasp that follows usually holds).
"""

import numpy as np

from crosta_maniskill_expert import (
    EXPERTS,
    FAIL_DROPPED,
    FAIL_MISSED_GRASP,
    FAIL_NONE,
    FAIL_WRONG_TARGET,
    _rotmat,
    _sp,
    _yaw_of,
    _yaw_offset,
)

# Joint indices (controller order = the robot's active joints).
TORSO = 0
LEFT_ARM = [1, 3, 5, 7, 9]
RIGHT_ARM = [2, 4, 6, 8, 10]
FINGERS = list(range(11, 25))
ARM_RANGE = 0.2  # pd_joint_delta_pos range of torso and arms (rad per step)
FINGER_RANGE = 0.5
GAIN = 3.0  # as in maniskill_expert.py: the PD covers about a third of a delta per step
SQUEEZE_GAIN = 2.0  # gain multiplier on the arms while squeezing or holding
MAX_JOINT_STEP = 0.12  # largest arm joint change asked per step (rad)
TORSO_FREE_RANGE = 0.4  # the two-hand least squares may turn the torso this far (rad) off
MAX_TORSO_STEP = 0.06  # largest torso turn asked per step (rad)

BOX_HALF = np.array([0.18, 0.12, 0.12])
GRASP_Z = 0.05  # hand targets this high above the box centre (m)
EDGE_IN = 0.03  # hand targets this far in from the face edge nearest the robot (m)
MIN_DEPTH = 0.24  # pre-grasp targets at least this far in front of the robot root (m, along
# the line to the box): nearer, the forearm cannot lie behind a hand whose fingers point away
ABOVE = 0.10  # hands come down outside the faces from this high above the grasp points (m)
OUTSIDE = 0.08  # pre-grasp distance outside the face (m)
SQUEEZE = 0.06  # squeeze target of the tcp inside the face (m; the fingers lie 3.9 cm outward of it)
IK_ITERS = 6  # damped least-squares iterations per step (joint limits applied in each)
NORMAL_WEIGHT = 0.2  # weight of a palm-normal error against a position error (m per unit)
FINGER_WEIGHT = 0.05  # weight of the finger-direction error (fingers level, pointing away)
CONTACT_N = 10.0  # hand-box contact force that counts as pressing (N)
GRASP_STEPS = 12  # steps at the squeeze targets without a two-hand contact: a missed grasp
HELD_STEPS = 3  # steps of two-hand contact before the box counts as held
LIFT = 0.16  # carrying height above the table asked for (m; the box sags a few cm in the hands)
LIFTED = 0.07  # the torso turns once the box is this high above the table (m)
TABLE_Z = 0.7508  # box centre resting on a table
PLACE = np.array([-0.05, 0.40])  # where the box centre is put on the other table (xy)
# Where a put-down box counts as placed: ManiSkill's success region (box centre over the goal
# table, x in (-0.78, 0.78), y in (0.3, 1.0)) with 2 cm of margin. The expert does not judge a
# box put down inside it by its own place point: the episode ends as a success right there, so
# a "wrong target" flag would count as a recovery that never happened.
GOAL_X, GOAL_Y = (-0.76, 0.76), (0.32, 0.98)
SLIP_TOL = 0.035  # the seen box this far (m, horizontal) from where it sat between the hands at
# the grasp: the grip counts as lost (a normal carry moves it under 2 cm)
OPEN_BACK = 0.05  # opening hands also move this far toward the robot (m)
SETTLE_LIFT = 0.05  # carrying height while the grip settles (m; a slip here drops the box softly)
RELEASE_STEPS = 8  # steps of opening the hands (outward along the palm normals, then up)
RETARGET = 0.04  # a pre-grasp target that jumps this far (m) in one step: approach from above again
RAISE_STEPS = 5  # after such a jump the hands first rise straight up this many steps
SETTLE_STEPS = 8  # steps a new grip is held (lifting) before the torso turns with the box
STUCK_STEPS = 15  # steps without closing in on the over-the-faces targets: turn again from the start pose
HAND_LINKS = {"left": ("left_palm_link", "left_three_link", "left_five_link"),
              "right": ("right_palm_link", "right_three_link", "right_five_link")}


class UnitreeG1TransportBoxExpert:
    """Squeeze the box between the palms, lift, turn, put it on the other table, let go."""

    def __init__(self, env):
        self.env = env
        self.u = env.unwrapped
        self.reset()

    def reset(self):
        """Call after every env reset."""
        u = self.u
        self.agent = u.agent
        art = self.agent.robot._objs[0]
        self.pm = art.create_pinocchio_model()
        names = [l.name for l in art.get_links()]
        idx = lambda suffix: next(i for i, n in enumerate(names) if n.endswith(suffix))
        self.tcp_index = {"left": idx("left_tcp_link"), "right": idx("right_tcp_link")}
        self.links = {s: [self.agent.robot.links_map[n] for n in HAND_LINKS[s]] for s in HAND_LINKS}
        self.root = _sp(self.agent.robot.pose)
        lim = np.asarray(art.get_qlimits(), dtype=np.float64).reshape(-1, 2)
        # A little inside the limits, so the drive never presses against a stop.
        self.lo, self.hi = lim[:, 0] + 0.02, lim[:, 1] - 0.02
        self.start_q = self.qpos()
        self.squeezing = 0
        self.descending = False
        self.facing = False
        self.carry = None
        self.lowering = False
        self.q_star = None
        self.best_pre, self.pre_stall = np.inf, 0
        self.best_high, self.high_stall = np.inf, 0
        self.contact_steps = 0
        self.was_held = False
        self.releasing = 0
        self.released = False
        self.near_pre = False
        self.grip = None  # the seen box's xy in the hands' frame at the grasp
        self.open_from = None  # {side: (tcp position, palm normal, finger direction)} at a release
        self.last_pre = None
        self.raising = 0
        self.held_steps = 0

    # --- state ------------------------------------------------------------------------------

    def qpos(self):
        q = self.agent.robot.get_qpos()
        return np.asarray(q.detach().cpu().numpy() if hasattr(q, "detach") else q, dtype=np.float64).reshape(-1)

    def contact(self, side):
        f = 0.0
        for link in self.links[side]:
            v = self.u.scene.get_pairwise_contact_forces(link, self.u.box)
            f += float(np.abs(np.asarray(v).reshape(-1)[:3]).sum())
        return f

    def hand_fk(self, q, side):
        """(position, palm normal, finger direction) of one hand's tcp, in the robot root
        frame."""
        self.pm.compute_forward_kinematics(q)
        pose = self.pm.get_link_pose(self.tcp_index[side])
        r = pose.to_transformation_matrix()[:3, :3]
        # The palm faces the body's midline at zero joints: -y for the left hand, +y for the right.
        normal = -r[:, 1] if side == "left" else r[:, 1]
        return np.asarray(pose.p, dtype=np.float64), normal, r[:, 0]

    # --- control ----------------------------------------------------------------------------

    def arms_step(self, q, targets, torso_free, torso_range=None):
        """Joint change moving both palms toward their targets ({side: (position, normal)} in
        the root frame) by damped least squares on a numerical Jacobian of both hands' position
        and normal over both arms' joints — and the torso's when `torso_free`."""
        joints = ([TORSO] if torso_free else []) + LEFT_ARM + RIGHT_ARM

        def features(qq):
            out = []
            for side in ("left", "right"):
                p, n, x = self.hand_fk(qq, side)
                out.extend([p, NORMAL_WEIGHT * n, FINGER_WEIGHT * x])
            return np.concatenate(out)

        want = np.concatenate(
            [
                np.concatenate([targets[s][0], NORMAL_WEIGHT * targets[s][1], FINGER_WEIGHT * targets[s][2]])
                for s in ("left", "right")
            ]
        )
        # Solved from the previous step's solution (or, first, from the arms' zero pose:
        # forearms forward, near every grasp), not from the measured joints, so a transient
        # (a contact, the PD lag) cannot pull the solution into a folded local minimum.
        qv = q.copy()
        if self.q_star is not None:
            qv[joints] = self.q_star[joints]
        else:
            qv[LEFT_ARM + RIGHT_ARM] = 0.0
        if not torso_free:
            qv[TORSO] = q[TORSO]
        for _ in range(IK_ITERS):
            f = features(qv)
            e = want - f
            for k in (0, 9):  # bound each hand's translation per iteration
                n = np.linalg.norm(e[k : k + 3])
                if n > 0.03:
                    e[k : k + 3] *= 0.03 / n
            jac = np.zeros((18, len(joints)))
            h = 1e-4
            for k, j in enumerate(joints):
                qh = qv.copy()
                qh[j] += h
                jac[:, k] = (features(qh) - f) / h
            lam = 0.03
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam * lam * np.eye(18), e)
            qv[joints] = np.clip(qv[joints] + dq, self.lo[joints], self.hi[joints])
            if torso_free and torso_range is not None:
                qv[TORSO] = np.clip(qv[TORSO], *torso_range)
        self.q_star = qv
        dq = qv[joints] - q[joints]
        m = np.max(np.abs(dq))
        if m > MAX_JOINT_STEP:
            dq *= MAX_JOINT_STEP / m
        return joints, dq

    def face_angle(self, xy):
        """Torso angle facing the world point xy from the robot root."""
        d = np.asarray(xy[:2], dtype=np.float64) - np.asarray(self.root.p[:2], dtype=np.float64)
        return float(np.arctan2(d[1], d[0]))

    def hand_targets(self, box_p, box_yaw, inset):
        """Left/right hand targets (position, palm normal into the face, finger direction) on
        the pair of opposite box faces that faces the robot's sides best (the end faces of a
        box lying square, the long faces of one turned by more than about 35 degrees), `inset`
        metres inside the faces (negative: outside), `GRASP_Z` above the centre and
        `EDGE_IN` in from the face edge nearest the robot (so the thumbs hook round it)."""
        fwd = np.asarray(box_p[:2], dtype=np.float64) - np.asarray(self.root.p[:2], dtype=np.float64)
        fwd = np.append(fwd / max(np.linalg.norm(fwd), 1e-9), 0.0)
        left_dir = np.array([-fwd[1], fwd[0], 0.0])
        c, s = np.cos(box_yaw), np.sin(box_yaw)
        ax, ay = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        pairs = [(ax, BOX_HALF[0], ay, BOX_HALF[1]), (ay, BOX_HALF[1], ax, BOX_HALF[0])]
        a, half, b, other_half = max(pairs, key=lambda t: abs(t[0] @ left_dir))
        a = a if a @ left_dir > 0 else -a  # toward the robot's left
        b = b if b @ fwd < 0 else -b  # toward the robot
        up = np.array([0.0, 0.0, GRASP_Z])
        root = np.asarray(self.root.p[:2], dtype=np.float64)
        along = other_half - EDGE_IN
        toward = min(float(b @ fwd), -1e-3)  # < 0: b points toward the robot

        def slide(face_dir):
            # How far toward the robot along the face the grasp sits: `EDGE_IN` from the near
            # edge, or less where that would bring the pre-grasp nearer than `MIN_DEPTH` to the
            # body (the near end of a turned box), so the forearm fits in front of the hand.
            pre = box_p[:2] + face_dir[:2] * (half + OUTSIDE)
            depth = float((pre - root) @ fwd[:2])
            return float(np.clip((depth - MIN_DEPTH) / -toward, -along, along))

        left = box_p + a * (half - inset) + b * slide(a) + up
        right = box_p - a * (half - inset) + b * slide(-a) + up
        return (left, -a, -b), (right, a, -b)

    def hands_frame(self):
        """(midpoint of the two tcps, unit horizontal axis right → left hand) in the world."""
        lcur = np.asarray(_sp(self.agent.left_tcp.pose).p, dtype=np.float64)
        rcur = np.asarray(_sp(self.agent.right_tcp.pose).p, dtype=np.float64)
        axis = (lcur - rcur) * [1.0, 1.0, 0.0]
        return (lcur + rcur) / 2.0, axis / max(np.linalg.norm(axis), 1e-9)

    def in_hands(self, p):
        """Horizontal position of world point p in the hands' frame (along, across the axis)."""
        mid, axis = self.hands_frame()
        d = np.asarray(p, dtype=np.float64) - mid
        return np.array([d @ axis, d @ np.array([-axis[1], axis[0], 0.0])])

    def start_release(self, steps=RELEASE_STEPS):
        """Open the hands: each backs off along its own palm normal (no box pose needed)."""
        q = self.qpos()
        self.pm.compute_forward_kinematics(q)
        self.open_from = {}
        for side in ("left", "right"):
            p, n, x = self.hand_fk(q, side)
            world = self.root * _sp_p(p)
            rot = _rotmat(self.root)
            self.open_from[side] = (np.asarray(world.p, dtype=np.float64), rot @ n, rot @ x)
        self.releasing = steps
        self.carry = None
        self.grip = None
        self.descending = False
        self.squeezing = 0
        self.best_pre, self.pre_stall = np.inf, 0
        self.best_high, self.high_stall = np.inf, 0

    def act(self, dx=0.0, dy=0.0, dtheta=0.0, target="none"):
        u = self.u
        box_true = _sp(u.box.pose)
        # The task's only world element in its state is the box (the goal is a whole table, so
        # an offset place point changes nothing): a goal window, opened while carrying, offsets
        # the held box as seen, as well as the place point.
        box_seen = _yaw_offset(box_true, dx, dy, dtheta) if target in ("object", "goal", "both") else box_true
        place = PLACE + np.array([dx, dy]) if target in ("goal", "both") else PLACE
        bp = np.asarray(box_true.p, dtype=np.float64)
        q = self.qpos()
        root_inv = self.root.inv()
        rot_root = _rotmat(root_inv)
        to_root = lambda p: np.asarray((root_inv * _sp_p(p)).p, dtype=np.float64)
        failure = FAIL_NONE
        seen_p = np.asarray(box_seen.p, dtype=np.float64)
        seen_yaw = _yaw_of(box_seen)

        both = self.contact("left") > CONTACT_N and self.contact("right") > CONTACT_N
        self.contact_steps = self.contact_steps + 1 if both and self.releasing == 0 else 0
        holding = self.contact_steps >= HELD_STEPS
        if holding and self.grip is None:
            self.grip = self.in_hands(seen_p)
        if holding and np.linalg.norm(self.in_hands(seen_p) - self.grip) > SLIP_TOL:
            # The box, as seen, is no longer where it sat between the hands: the grip counts
            # as lost; open the hands and grasp it again where it is seen. Off the table this
            # drops the box (the truth: it was held).
            # Over the goal table that is a put-down, judged by where the box lands.
            if not _on_goal_table(bp):
                failure = FAIL_DROPPED if bp[2] > TABLE_Z + 0.01 else FAIL_MISSED_GRASP
            self.start_release()
            holding = False
            self.contact_steps = 0
        if self.was_held and not both and self.releasing == 0 and not self.lowering and not self.released:
            failure = FAIL_DROPPED
        self.was_held = holding
        if not holding:
            self.carry = None
            self.grip = None
            self.held_steps = 0
            if self.lowering and self.releasing == 0:
                # Slipped out while lowering: let go as a release.
                self.lowering = False
                self.released = True
                self.start_release()
                if not _on_goal_table(bp):
                    failure = FAIL_WRONG_TARGET
        at_place = _on_goal_table(bp) and bp[2] < TABLE_Z + 0.01

        torso_want = q[TORSO]
        torso_fixed = False
        joint_pose = False
        if self.releasing > 0:
            # Opening: hands back along their palm normals and a little toward the robot (the
            # thumbs, hooked round the box's near edge, draw it closer rather than push it
            # away), then up.
            self.releasing -= 1
            (lp, ln, lx), (rp, rn, rx) = self.open_from["left"], self.open_from["right"]
            lift = 0.0 if self.releasing > 3 else 0.08
            lp = lp - ln * (OUTSIDE + 0.04) - lx * OPEN_BACK + [0, 0, lift]
            rp = rp - rn * (OUTSIDE + 0.04) - rx * OPEN_BACK + [0, 0, lift]
            self.near_pre = False
            self.last_pre = None
        elif holding:
            self.squeezing = 0
            self.descending = False
            self.facing = False
            self.released = False
            if self.carry is None:
                # The box pose in the torso frame at the grasp: the carry follows the torso
                # (anchored, not chasing the box, which moves with the hands).
                th = q[TORSO]
                rel = bp - np.asarray(self.root.p, dtype=np.float64)
                self.carry = (_rot_z(-th) @ rel, _yaw_of(box_true) - th)
            want_angle = self.face_angle(place)
            th_next = q[TORSO] + float(np.clip(want_angle - q[TORSO], -MAX_TORSO_STEP, MAX_TORSO_STEP))
            local, yaw_local = self.carry
            want_p = np.asarray(self.root.p, dtype=np.float64) + _rot_z(th_next) @ local
            yaw = yaw_local + th_next
            self.held_steps += 1
            # Lift first (and let the grip settle), then turn.
            lifted = bp[2] > TABLE_Z + LIFTED and self.held_steps > SETTLE_STEPS
            if not lifted and abs(want_angle - q[TORSO]) > 0.15:
                th_next = q[TORSO]
                want_p = np.asarray(self.root.p, dtype=np.float64) + _rot_z(th_next) @ local
                yaw = yaw_local + th_next
                want_p[2] = TABLE_Z + (SETTLE_LIFT if self.held_steps <= SETTLE_STEPS else LIFT)
            elif abs(want_angle - q[TORSO]) > 0.15:
                torso_want = want_angle
                want_p[2] = TABLE_Z + LIFT
            else:
                # Facing the place: from here a box slipping out lands on the goal table, so
                # it counts as put down (judged by where it lands), not as dropped.
                self.lowering = True
                torso_want = want_angle
                d = place - bp[:2]
                if np.linalg.norm(d) > 0.02:
                    want_p[:2] = bp[:2] + d * min(1.0, 0.03 / np.linalg.norm(d))
                    want_p[2] = TABLE_Z + LIFT
                else:
                    # Lowering onto the table (the box may slip out of the hands the last
                    # centimetres: not a drop).
                    self.lowering = True
                    want_p[:2] = bp[:2]
                    want_p[2] = max(TABLE_Z + 0.002, bp[2] - 0.03)
                    if bp[2] < TABLE_Z + 0.006:
                        self.lowering = False
                        self.start_release()
                        self.released = True
                        if not _on_goal_table(bp):
                            failure = FAIL_WRONG_TARGET
                # Re-anchor the carry on the box as it is now moved over the place point.
                self.carry = (_rot_z(-q[TORSO]) @ (want_p - np.asarray(self.root.p)), yaw - 0.0 - q[TORSO])
            (lp, ln, lx), (rp, rn, rx) = self.hand_targets(want_p, yaw, SQUEEZE)
            self.near_pre = False
        elif self.released and at_place:
            # Done: hands out and up, away from the box.
            (lp, ln, lx), (rp, rn, rx) = self.hand_targets(bp, _yaw_of(box_true), -OUTSIDE - 0.04)
            lp, rp = lp + [0, 0, 0.1], rp + [0, 0, 0.1]
            self.near_pre = False
        else:
            self.released = False
            want_angle = self.face_angle(seen_p)
            torso_want = want_angle
            lcur = np.asarray(_sp(self.agent.left_tcp.pose).p)
            rcur = np.asarray(_sp(self.agent.right_tcp.pose).p)
            (lo, ln, lx), (ro, rn, rx) = self.hand_targets(seen_p, seen_yaw, -OUTSIDE)
            if self.last_pre is not None and max(np.linalg.norm(lo - self.last_pre[0]), np.linalg.norm(ro - self.last_pre[1])) > RETARGET:
                # The box is seen somewhere else: over its faces' outside again, not across it.
                self.descending = False
                self.squeezing = 0
                self.best_pre, self.pre_stall = np.inf, 0
                self.best_high, self.high_stall = np.inf, 0
                self.raising = RAISE_STEPS
                self.raise_from = (lcur, rcur)
            self.last_pre = (lo, ro)
            pre_err = max(np.linalg.norm(lcur - lo), np.linalg.norm(rcur - ro))
            above = lambda p: p + [0, 0, ABOVE]
            high_err = max(np.linalg.norm(lcur - above(lo)), np.linalg.norm(rcur - above(ro)))
            self.near_pre = pre_err < 0.08
            if abs(want_angle - q[TORSO]) < 0.1:
                self.facing = True
            elif abs(want_angle - q[TORSO]) > 0.8:
                self.facing = False
            if not self.facing:
                # Turn first with the arms raised sideways (the start pose), clear of the box.
                joint_pose = True
                self.descending = False
                self.squeezing = 0
                self.near_pre = False
            # At the pre-grasp once within 2.5 cm, or within 6 cm and no longer closing in (the
            # arms' reach: spread around a far box they stop short; squeezing goes inward).
            if pre_err < self.best_pre - 0.003:
                self.best_pre, self.pre_stall = pre_err, 0
            elif self.descending:
                self.pre_stall += 1
            at_pre = pre_err < 0.025 or (pre_err < 0.10 and self.pre_stall >= 4)
            if self.raising > 0 and self.facing:
                # Straight up from where the hands are, the torso still (not sweeping the box).
                self.raising -= 1
                lp, rp = self.raise_from[0] + [0, 0, ABOVE], self.raise_from[1] + [0, 0, ABOVE]
                torso_want = q[TORSO]
                torso_fixed = True
                self.near_pre = False
            elif self.squeezing == 0 and not at_pre:
                # Over the faces' outside first, then down to them (never through the box).
                if high_err < self.best_high - 0.003:
                    self.best_high, self.high_stall = high_err, 0
                else:
                    self.high_stall += 1
                if high_err < 0.04 or (high_err < 0.10 and self.high_stall >= 4):
                    self.descending = True
                elif not self.descending and self.high_stall >= STUCK_STEPS:
                    self.facing = False  # out of reach from here: turn again, arms raised
                    self.best_high, self.high_stall = np.inf, 0
                lp, rp = (lo, ro) if self.descending else (above(lo), above(ro))
            else:
                self.squeezing += 1
                (lp, ln, lx), (rp, rn, rx) = self.hand_targets(seen_p, seen_yaw, SQUEEZE)
                if self.squeezing > GRASP_STEPS:
                    failure = FAIL_MISSED_GRASP
                    self.descending = False
                    self.best_pre, self.pre_stall = np.inf, 0
                    self.best_high, self.high_stall = np.inf, 0
                    self.start_release(4)
        # Joint deltas: the torso turns on its own (bounded) while it is far from the wanted
        # angle; near it, it joins the arms in the two-hand least squares.
        dq = np.zeros(25)
        torso_free = (self.facing and not holding and not torso_fixed) or (holding and abs(torso_want - q[TORSO]) < 0.15 and torso_want != q[TORSO])
        q_next = q.copy()
        if not torso_free:
            dq[TORSO] = float(np.clip(torso_want - q[TORSO], -MAX_TORSO_STEP, MAX_TORSO_STEP))
            q_next[TORSO] += dq[TORSO]
        if joint_pose:
            self.q_star = None
            for j in LEFT_ARM + RIGHT_ARM:
                dq[j] = float(np.clip(self.start_q[j] - q[j], -MAX_JOINT_STEP, MAX_JOINT_STEP))
        else:
            targets = {
                "left": (to_root(lp), rot_root @ ln, rot_root @ lx),
                "right": (to_root(rp), rot_root @ rn, rot_root @ rx),
            }
            rng = (torso_want - TORSO_FREE_RANGE, torso_want + TORSO_FREE_RANGE)
            joints, d = self.arms_step(q_next, targets, torso_free, rng)
            dq[joints] += d
        a = np.zeros(25)
        # Pressing on the box, the asked joint change is the squeeze force: a higher gain
        # there holds the 4 kg box even with the arms near full reach.
        gain = GAIN * (SQUEEZE_GAIN if (holding or self.squeezing > 0) and self.releasing == 0 else 1.0)
        a[:11] = gain * dq[:11] / ARM_RANGE
        a[TORSO] = GAIN * dq[TORSO] / ARM_RANGE
        a[FINGERS] = GAIN * (0.0 - q[FINGERS]) / FINGER_RANGE
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        # Carrying has started (the goal phase): a box misperceived here is dropped.
        near_goal = holding
        return a, (bool(holding), bool(self.near_pre and not holding), bool(near_goal), int(failure))


def _on_goal_table(p):
    return GOAL_X[0] < p[0] < GOAL_X[1] and GOAL_Y[0] < p[1] < GOAL_Y[1]


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sp_p(p):
    import sapien

    return sapien.Pose(np.asarray(p, dtype=np.float32))


EXPERTS["UnitreeG1TransportBox-v1"] = UnitreeG1TransportBoxExpert
