"""The insertions' scripted operator (:mod:`stages.tasks.insertion` is the task world): approach,
lower until the face is felt, search it under light pressure until it gives way (a spiral, a
visual servo or the field search), then each member's own phases: the shaft pushes in, backs
off a jam and holds; the plug pushes in until the housing seats, with retries on a jam.
"""

from __future__ import annotations

from typing import ClassVar, Protocol

import numpy as np

from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.sim.robot import Payload
from stages.sim.teleop import OperatorCommand, OperatorView
from stages.tasks.operator import DT_S, ScriptedOperator, Spiral, clipped_normal, per_tick


class Hole(Protocol):
    """What the operator reads of its task (``stages.tasks.insertion.Insertion``)."""

    tip_m: float  # [m] the peg's tip along the tcp z axis
    depth_m: float  # [m] the hole's depth
    success_depth_m: float  # [m] the tip this far below the face: done
    finger_m: float  # [m] the finger opening that holds the peg
    payload: Payload | None


class HolePose(Protocol):
    """What the operator reads of the episode (``stages.tasks.insertion.HoleState``)."""

    pos: np.ndarray  # the hole's centre on the table [m]
    yaw: float  # [rad]
    top: float  # [m] the face's height


class InsertionOperator(ScriptedOperator):
    """Approach, lower until the face is felt, spiral search under light pressure until the
    face gives way, then the member's own phases (:meth:`finish`). Perception: the hole's pose
    with a seeded error, the peg's position with a seeded bias.
    Feel: the force fed back to the leader, low-passed. Each member sets, as class attributes:
    LOOK, EYE (sigma, clip [m] of the seen hole position and of the seen peg's bias);
    APPROACH_M (the approach ends with the tip this far above the face), SLOW_M, SLOW_MPS
    (closer than SLOW_M, descend at SLOW_MPS); TOUCH_N (an upward feel: resting on the face);
    PRESS_M (search pushing this far below the touched face); DROP_M (the tip this far below
    it: dropped in); SEARCH_SPEED [m/s], SPIRAL_PITCH_M, MIN_RADIUS_M (the spiral), past
    SEARCH_RADIUS_M look again and descend from AGAIN_M above the face; STEER_GAIN (share of
    the seen error corrected each tick); LOST_N (an upward feel below it while searching: the
    face gave way), STOP_AT_DROP (stop steering there), FORGET_ON_LOOK (drop the correction),
    LABEL_APPROACH_END (the approach's last command is labelled "approach", not "descend").

    SEARCH picks how the face is searched. "spiral": an Archimedean spiral about the hole's
    estimate, the peg steered onto it by eye (the estimate's error, the eye's bias, the spiral's
    angle and the correction are the operator's own, fixed per look: nothing the policy sees
    shows them). "servo": look at the peg's tip and the hole every tick (a fresh error of
    SERVO_EYE_M each look, low-passed over SERVO_TAU_S, as an eye settles), and move the hand
    SERVO_GAIN of the seen offset per tick until the face gives way (the seen tip SERVO_DROP_M
    below the face: in the hole's mouth); after SERVO_GIVE_UP_S on the face, lift and
    descend again. The servo's next move follows from what is seen now, so a policy given the
    hole's true pose imitates it (shaft_in_hole privileged: 17/20 on validation scenes) — but
    only a policy that sees the offset to a fraction of a millimetre: base, from 64 px images,
    learns a feedback it cannot close and drifts 2–5 cm off (4/20, against the spiral's 13/20,
    docs/fit.md). The spiral is the default: a blind sweep that needs no such precision.
    "field": the hand FIELD_LEAD_M ahead of the seen peg along an outward spiral's direction
    at the peg's place about the estimate: the move is a function of where the peg is relative
    to the hole (plus the estimate's error, fixed per look), not of a clock or a correction
    summed over the search.
    """

    # set by each member (see above)
    LOOK: ClassVar[tuple[float, float]]
    EYE: ClassVar[tuple[float, float]]
    APPROACH_M: ClassVar[float]
    SLOW_M: ClassVar[float]
    SLOW_MPS: ClassVar[float]
    TOUCH_N: ClassVar[float]
    PRESS_M: ClassVar[float]
    DROP_M: ClassVar[float]
    SEARCH_SPEED: ClassVar[float]
    SPIRAL_PITCH_M: ClassVar[float]
    MIN_RADIUS_M: ClassVar[float]
    SEARCH_RADIUS_M: ClassVar[float]
    STEER_GAIN: ClassVar[float]
    AGAIN_M: ClassVar[float]
    LOST_N, STOP_AT_DROP, FORGET_ON_LOOK, LABEL_APPROACH_END = -np.inf, False, False, False
    SEARCH = "spiral"
    SEARCHES = ("spiral", "servo", "field")  # craft collect --search picks one per collect
    SERVO_EYE_M, SERVO_TAU_S, SERVO_GAIN, SERVO_DROP_M, SERVO_GIVE_UP_S = 0.001, 0.1, 0.02, 0.0015, 3.0
    FIELD_LEAD_M = 0.002  # with SEARCH = "field": how far the hand leads the seen peg

    def __init__(self, task: Hole, state: HolePose, tcp_start, rng: np.random.Generator):
        super().__init__(tcp_start, rng)
        self.task, self.tip_m = task, task.tip_m
        self.hole_pos, self.hole_yaw, self.top = np.asarray(state.pos), float(state.yaw), state.top
        self.look()
        self.R_goal = rot_z(self.yaw_est) @ GRIPPER_DOWN
        self.z_target = 0.0
        self.spiral = Spiral(self.SPIRAL_PITCH_M, self.SEARCH_SPEED, self.MIN_RADIUS_M)
        self.surface_z = self.top  # [m] where the tip last touched the face
        self.correction = np.zeros(2)  # [m] visual correction of the hand's xy
        self.eye_bias = clipped_normal(rng, self.EYE[0], self.EYE[1], size=2)  # [m] of the peg
        self.xy = self.est[:2].copy()
        self.tries = 0  # jams at one spot
        self.offset: np.ndarray | None = None  # the servo's seen offset [m], low-passed

    def look(self) -> None:
        """Estimate the hole's pose by eye."""
        self.est = self.hole_pos + np.r_[clipped_normal(self.rng, *self.LOOK, 2), 0]
        self.yaw_est = self.hole_yaw + float(clipped_normal(self.rng, 0.003, 0.008))

    def command(self, W_p=None, W_R=None, finger_m=None, done: bool = False) -> OperatorCommand:
        """By default the leader's tcp above the tip's target (the peg points down)."""
        W_p = np.r_[self.xy, self.z_target + self.tip_m] if W_p is None else W_p
        return super().command(W_p, self.R_goal if W_R is None else W_R, self.task.finger_m, done)

    def act(self, view: OperatorView) -> OperatorCommand:
        t = view.time_s
        self.feel(view)
        tip_z = view.leader_tcp_pos[2] - self.tip_m
        top = self.top
        if self.phase == "approach":
            s = self.share(t, 2.0)
            goal = np.r_[self.est[:2], top + self.APPROACH_M + self.tip_m]
            command = self.command(self.from_start(goal, s), rot_z(s * self.yaw_est) @ GRIPPER_DOWN)
            if s >= 1.0:
                self.goto("descend", t)
                self.z_target = top + self.APPROACH_M
                command.phase = "approach" if self.LABEL_APPROACH_END else self.phase
            return command
        if self.phase == "descend":
            self.z_target -= per_tick(0.02 if self.z_target > top + self.SLOW_M else self.SLOW_MPS)
            if tip_z < self.surface_z - self.DROP_M:
                self.goto("insert", t)  # no resistance at the face: it went straight in
            elif self.fz > self.TOUCH_N or (self.z_target < tip_z - 0.003 and tip_z < top + 0.003):
                self.surface_z = tip_z  # resting on the face: search under light pressure
                self.z_target = tip_z - self.PRESS_M
                self.goto("search", t)
        elif self.phase == "search":
            self.search(view, tip_z, t)
        else:
            done = self.finish(view, tip_z, t)
            if done is not None:
                return done
        return self.command()

    def search(self, view: OperatorView, tip_z: float, t: float) -> None:
        if self.SEARCH == "servo":
            return self.servo(view, tip_z, t)
        if self.SEARCH == "field":
            return self.field(view, tip_z, t)
        path = self.spiral.step(self.est[:2])
        # watch the peg and steer it onto the spiral: contact drags it sideways
        seen = view.follower_tcp_pos[:2] + self.eye_bias
        self.correction += self.STEER_GAIN * (path - seen)
        self.xy = path + self.correction
        if tip_z < self.surface_z - self.DROP_M or self.fz < self.LOST_N:
            self.gave_way(view, t)
        elif self.spiral.radius > self.SEARCH_RADIUS_M:
            self.spiral.theta = 0.0
            if self.FORGET_ON_LOOK:
                self.correction[:] = 0.0
            self.look_again(t)

    def gave_way(self, view: OperatorView, t: float) -> None:
        """The face's push gave way, the peg is over the hole: (STOP_AT_DROP: stop there and)
        push in."""
        if self.STOP_AT_DROP:
            self.xy = view.leader_tcp_pos[:2].copy()
        self.goto("insert", t)

    def look_again(self, t: float) -> None:
        """Searched the disc in vain: a new look at the hole, lift and descend onto it."""
        self.look()
        self.z_target = self.top + self.AGAIN_M
        self.xy = self.est[:2].copy()
        self.goto("descend", t)

    def field(self, view: OperatorView, tip_z: float, t: float) -> None:
        """One tick of the field search: the hand FIELD_LEAD_M ahead of the seen peg along an
        outward Archimedean spiral's direction at the peg's place about the estimate (around
        it, and out by the pitch a turn); past SEARCH_RADIUS_M, look again. The move follows
        from where the peg is now, not from a clock or a sum the images cannot show."""
        seen = view.follower_tcp_pos[:2] + self.eye_bias
        r = seen - self.est[:2]
        d = float(np.hypot(*r))
        if tip_z < self.surface_z - self.DROP_M or self.fz < self.LOST_N:
            return self.gave_way(view, t)
        if d > self.SEARCH_RADIUS_M:
            return self.look_again(t)
        out = r / d if d > 1e-9 else np.array([1.0, 0.0])
        along = np.array([-out[1], out[0]])  # counter-clockwise
        step = along + min(self.SPIRAL_PITCH_M / (2 * np.pi * max(d, self.MIN_RADIUS_M)), 1.0) * out
        self.xy = seen + self.FIELD_LEAD_M * step / np.hypot(*step)

    def servo(self, view: OperatorView, tip_z: float, t: float) -> None:
        """One tick of the servo search: the seen offset of the tip from the hole, low-passed,
        a share of it taken off the hand's target; in when the face gives way."""
        seen_z = self.align(view)
        if seen_z < self.top - self.SERVO_DROP_M or self.fz < self.LOST_N:
            self.gave_way(view, t)
        elif t - self.t_phase > self.SERVO_GIVE_UP_S:
            self.z_target = self.top + self.AGAIN_M
            self.goto("descend", t)

    def align(self, view: OperatorView) -> float:
        """Look at the tip and the hole, low-pass the seen offset, move the hand a share of it;
        the seen tip's height [m]."""
        assert view.follower_tcp_rot is not None  # the env's views carry the follower's pose
        tip = view.follower_tcp_pos + view.follower_tcp_rot[:, 2] * self.tip_m
        seen = tip[:2] - self.hole_pos[:2] + self.rng.normal(0.0, self.SERVO_EYE_M, 2)
        offset = seen if self.offset is None else self.offset  # None: the first look on the face
        offset = offset + (DT_S / self.SERVO_TAU_S) * (seen - offset)
        self.offset = offset
        self.xy = self.xy - self.SERVO_GAIN * offset
        return float(tip[2])

    def finish(self, view: OperatorView, tip_z: float, t: float) -> OperatorCommand | None:
        """The member's phases after the search; a command ends the act early."""
        raise NotImplementedError


class ShaftOperator(InsertionOperator):
    """Shaft: insert, back off on a jam (a large upward force with the tip still high), hold."""

    LOOK, EYE = (0.001, 0.0025), (0.0003, 0.0008)
    APPROACH_M, SLOW_M, SLOW_MPS = 0.012, 0.004, 0.008
    TOUCH_N, PRESS_M, DROP_M = 3.0, 0.004, 0.0025
    SEARCH_SPEED, SPIRAL_PITCH_M, MIN_RADIUS_M, SEARCH_RADIUS_M = 0.008, 0.0007, 0.0005, 0.0035
    STEER_GAIN, AGAIN_M = 0.05, 0.004
    SERVO_EYE_M = 0.001  # with SEARCH = "servo"
    JAM_N = 14.0  # [N] upward feel while inserting that means "jammed"

    def finish(self, view: OperatorView, tip_z: float, t: float) -> OperatorCommand | None:
        bottom = self.top - self.task.success_depth_m
        if self.phase == "insert":
            self.z_target = max(self.z_target - per_tick(0.025), bottom - 0.006)
            if self.fz > self.JAM_N and tip_z > bottom:
                self.z_target = tip_z + 0.004
                self.goto("backoff" if tip_z < self.top - 0.008 else "descend", t)
            elif tip_z <= bottom - 0.003:
                self.goto("hold", t)
        elif self.phase == "backoff":
            if t - self.t_phase > 0.3:
                self.goto("insert", t)
        elif self.phase == "hold" and t - self.t_phase > 0.4:
            self.phase = "done"
            return self.command(view.leader_tcp_pos, done=True)
        return None


class UsbOperator(InsertionOperator):
    """USB: push in until the housing seats (the face pushes back with the tip deep enough),
    back off on a jam (a hard push, the tip still shallow) and after ``RETRIES`` of them
    search on; then ease off to a light hold."""

    LOOK, EYE = (0.0006, 0.0015), (0.0002, 0.0005)  # a close look: sub-millimetre
    APPROACH_M, SLOW_M, SLOW_MPS = 0.010, 0.003, 0.006
    TOUCH_N, PRESS_M, DROP_M = 2.5, 0.003, 0.002
    SEARCH_SPEED, SPIRAL_PITCH_M, MIN_RADIUS_M, SEARCH_RADIUS_M = 0.006, 0.0004, 0.0004, 0.0024
    STEER_GAIN, AGAIN_M = 0.01, 0.003
    LOST_N, STOP_AT_DROP, FORGET_ON_LOOK, LABEL_APPROACH_END = 0.5, True, True, True
    SERVO_EYE_M, SERVO_DROP_M = 0.0005, 0.001  # with SEARCH = "servo"
    SEAT_N = 3.0  # [N] upward feel, tip deep enough: the housing sits on the face
    JAM_N = 8.0  # [N] upward feel with the tip shallow: jammed
    RETRIES = 2  # jams at one spot before the search goes on

    @property
    def shell_m(self) -> float:
        """[m] the plug's metal shell, the payload, along the tcp z axis."""
        payload = self.task.payload
        assert payload is not None  # the usb task holds its plug as a payload
        return 2.0 * payload.half_size_m[2]

    def finish(self, view: OperatorView, tip_z: float, t: float) -> OperatorCommand | None:
        top, deep = self.top, self.top - self.task.success_depth_m
        if self.phase == "insert":
            speed = 0.015 if tip_z > top - self.shell_m + 0.003 else 0.004  # slow to seat
            self.z_target = max(self.z_target - per_tick(speed), top - self.task.depth_m - 0.002)
            if self.fz > self.SEAT_N and tip_z <= deep - 0.0003:
                self.goto("seated", t)  # the housing pushes back from the face: home
            elif self.fz > self.JAM_N and tip_z > deep:
                self.tries += 1  # pushing hard and still shallow: jammed, back off and retry
                self.z_target = tip_z + 0.002
                self.goto("backoff", t)
        elif self.phase == "backoff":
            if t - self.t_phase > 0.3 and self.tries >= self.RETRIES:
                self.tries = 0  # not over the slot after all: search on from here
                self.z_target = self.surface_z - self.PRESS_M
                self.goto("search", t)
            elif t - self.t_phase > 0.3:
                self.goto("insert", t)
        elif self.phase == "seated":
            # ease off to a light hold: the housing stays on the face
            self.z_target = min(self.z_target + per_tick(0.005), top - self.shell_m - 0.001)
            if t - self.t_phase > 0.4:
                self.phase = "done"
                return self.command(done=True)
        return None
