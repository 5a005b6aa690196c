"""Insertions, one family: a peg held in the gripper into a hole of (sub-)millimetre clearance.

``shaft_in_hole``: a 20 mm square shaft into a 21 mm square hole 40 mm deep between four walls.
``usb_insertion``: a USB-A plug (a 12 x 4.5 mm metal shell, the payload, before a 16 x 8 mm
housing that :meth:`UsbInsertion.add_tool` adds) into a 12.6 x 5.1 mm slot 14 mm deep, 0.3 mm a
side; ``ood-task`` raises the socket on a 45 mm pedestal in new colours. Success, by the
follower's forward kinematics: the tip inside the hole, ``success_depth_m`` below its face.
The operator approaches, lowers until it feels the face, spirals under light pressure until
the face gives way, then pushes in (each member's own phases).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from stages.sim import scene
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.sim.robot import Payload
from stages.sim.teleop import OperatorCommand, OperatorView
from stages.tasks.base import EpisodeState, Task
from stages.tasks.operator import DT_S, ScriptedOperator, Spiral, clipped_normal, per_tick

BOX = mujoco.mjtGeom.mjGEOM_BOX

# shaft_in_hole: a square shaft centred SHAFT_OFFSET_M along the tcp z axis, a through hole
SHAFT_HALF_M, SHAFT_LENGTH_M, SHAFT_OFFSET_M = 0.010, 0.10, 0.03  # [m]
HOLE_HALF_M = 0.0105  # [m] half width of the square hole (0.5 mm clearance each side)
FIXTURE_HALF_M, FIXTURE_HEIGHT_M = 0.04, 0.04  # [m] outer half width, height
SHAFT = Payload("shaft", (SHAFT_HALF_M, SHAFT_HALF_M, SHAFT_LENGTH_M / 2), SHAFT_OFFSET_M, 0.05)

# usb_insertion: the shell in front of the housing; a slot in a block on a pedestal (ood-task)
SHELL_HALF_M, SHELL_LENGTH_M = (0.006, 0.00225), 0.012  # [m] the metal shell: half width, length
HOUSING_HALF_M = (0.008, 0.004, 0.012)  # [m] plastic housing, centred on the tcp
SHELL_OFFSET_M = HOUSING_HALF_M[2] + SHELL_LENGTH_M / 2  # [m] shell centre along the tcp z axis
SLOT_HALF_M, SLOT_DEPTH_M = (0.0063, 0.00255), 0.014  # [m] the slot: 0.3 mm clearance a side
CONTACT_SOLREF = [0.002, 1.0]  # stiff contacts: penetration well under the 0.3 mm clearance
METAL_FRICTION = [0.15, 0.005, 0.0001]
PLUG = Payload("usb_plug", (*SHELL_HALF_M, SHELL_LENGTH_M / 2), SHELL_OFFSET_M, 0.012,
               rgba=(0.78, 0.78, 0.8, 1.0))


@dataclass
class HoleState(EpisodeState):  # pos, yaw: the hole's frame on the table
    top: float  # [m] height of the hole's face


@dataclass
class Insertion(Task):
    """The family: a hole of half size ``hole_half_m``, ``depth_m`` deep, in a block of half size
    ``block_half_m`` whose face is ``top_m[variant]`` high (a base below the hole's floor, four
    walls around it: the geoms ``<object_body>_box<i>``)."""

    tip_m: float = 0.0  # [m] the peg's tip along the tcp z axis
    hole_half_m: tuple[float, float] = (0.0, 0.0)  # [m] in the hole's frame (x, y)
    block_half_m: tuple[float, float] = (0.0, 0.0)
    depth_m: float = 0.0
    top_m: dict[str, float] = field(default_factory=dict)  # [m] per variant
    success_depth_m: float = 0.0  # [m] tip below the face
    yaw_range: float = 0.0  # [rad] the hole's yaw is drawn in +- this
    rgba: dict[str, list[float]] = field(default_factory=dict)  # the block's, per variant
    solref: list[float] = field(default_factory=lambda: [0.004, 1.0])
    friction: list[float] = field(default_factory=lambda: [0.1, 0.005, 0.0001])
    tint_amount: float = scene.TINT
    operator: type[InsertionOperator] | None = None  # the member's scripted operator

    def add_objects(self, spec, variant: str) -> None:
        top, (a, b), (A, B) = self.top_m[variant], self.hole_half_m, self.block_half_m
        floor, h = top - self.depth_m, self.depth_m / 2
        zc = floor + h
        boxes = [([0.0, 0.0, floor / 2], [A, B, floor / 2])] if floor > 0 else []  # the base
        boxes += [([0.0, (b + B) / 2, zc], [A, (B - b) / 2, h]),  # walls beside the x faces
                  ([0.0, -(b + B) / 2, zc], [A, (B - b) / 2, h]),
                  ([(a + A) / 2, 0.0, zc], [(A - a) / 2, b, h]),  # and the y faces
                  ([-(a + A) / 2, 0.0, zc], [(A - a) / 2, b, h])]
        body = spec.worldbody.add_body(name=self.object_body, mocap=True)
        for i, (pos, size) in enumerate(boxes):
            body.add_geom(name=f"{self.object_body}_box{i}", type=BOX, pos=pos, size=size,
                          rgba=self.rgba[variant], contype=scene.WORLD_CONTYPE,
                          conaffinity=scene.WORLD_CONTYPE, solref=self.solref,
                          friction=self.friction)

    def place(self, env: Env, rng: np.random.Generator) -> HoleState:
        pos = np.array([rng.uniform(0.45, 0.58), rng.uniform(-0.12, 0.12), 0.0])
        yaw = rng.uniform(-self.yaw_range, self.yaw_range)
        env.place_mocap(self.object_body, pos, yaw)
        return HoleState(pos=pos, yaw=yaw, top=self.top_m[env.variant])

    def tint(self, env: Env, state: HoleState, rng: np.random.Generator) -> None:
        scene.jitter_rgba(env.model, self.hole_geoms(env), rng, amount=self.tint_amount)

    def hole_geoms(self, env: Env) -> list[int]:
        return [g for g in scene.geoms_of_body(env.model, self.object_body)
                if env.model.geom(g).name.startswith(f"{self.object_body}_box")]

    def tip_in_hole(self, env: Env) -> np.ndarray:
        """The peg's tip in the hole's frame [m] (forward kinematics of the follower)."""
        tip = env.follower.tcp_pos + env.follower.tcp_rot[:, 2] * self.tip_m
        return rot_z(-env.state.yaw) @ (tip - env.state.pos)

    def tip_within_outline(self, env: Env) -> bool:
        """Whether the peg's tip is inside the hole's outline (seen along the hole's axis)."""
        x, y, _ = self.tip_in_hole(env)
        return bool(abs(x) < self.hole_half_m[0] and abs(y) < self.hole_half_m[1])

    def success(self, env: Env) -> bool:
        z = self.tip_in_hole(env)[2]
        return bool(self.tip_within_outline(env) and z <= env.state.top - self.success_depth_m)

    def yaw_error(self, env: Env) -> float:
        """The peg's yaw about the hole's axis against the hole's [rad], wrapped to the hole's
        symmetry (a quarter turn for a square hole, a half turn for a slot)."""
        rel = (rot_z(env.state.yaw) @ GRIPPER_DOWN).T @ env.follower.tcp_rot
        period = np.pi / 2 if self.hole_half_m[0] == self.hole_half_m[1] else np.pi
        return float((np.arctan2(rel[1, 0], rel[0, 0]) + period / 2) % period - period / 2)

    def metrics(self, env: Env) -> dict[str, float]:  # the depth below the face, off the axis
        x, y, z = self.tip_in_hole(env)
        return {"depth_m": float(env.state.top - z), "off_axis_m": float(np.hypot(x, y)),
                "yaw_err_deg": abs(float(np.degrees(self.yaw_error(env))))}

    def make_operator(self, env: Env, rng: np.random.Generator) -> InsertionOperator:
        return self.operator(self, env.state, env.follower.tcp_pos, rng)


class UsbInsertion(Insertion):
    """The usb member's extras: the slot's dark mouth (visual only), the OOD scene's coloured
    mount plate, the plug's housing."""

    def add_objects(self, spec, variant: str) -> None:
        super().add_objects(spec, variant)
        body = spec.body("socket")
        body.add_geom(name="socket_mouth", type=BOX, size=[*SLOT_HALF_M, 0.0005],
                      pos=[0.0, 0.0, self.top_m[variant] - SLOT_DEPTH_M + 0.0005],
                      rgba=[0.02, 0.02, 0.02, 1.0], contype=0, conaffinity=0)
        if variant == "ood-task":
            body.add_geom(name="socket_plate", type=BOX, pos=[0.0, 0.0, 0.001],
                          size=[0.035, 0.03, 0.001], rgba=[0.7, 0.15, 0.12, 1.0], contype=0,
                          conaffinity=0)

    def add_tool(self, robot_spec, variant: str) -> None:
        shell = robot_spec.geom(PLUG.name)
        shell.solref, shell.friction = CONTACT_SOLREF, METAL_FRICTION
        # the housing: massless (the payload's inertia is explicit: Pinocchio and MuJoCo agree)
        robot_spec.body(PLUG.name).add_geom(
            name="usb_housing", type=BOX, pos=[0.0, 0.0, -SHELL_OFFSET_M],
            size=list(HOUSING_HALF_M), rgba=[0.1, 0.1, 0.12, 1.0] if variant == "nominal" else
            [0.2, 0.3, 0.75, 1.0],
            contype=2, conaffinity=1, group=1, density=0.0, solref=CONTACT_SOLREF,
            friction=[0.3, 0.005, 0.0001])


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

    LOST_N, STOP_AT_DROP, FORGET_ON_LOOK, LABEL_APPROACH_END = -np.inf, False, False, False
    SEARCH = "spiral"
    SEARCHES = ("spiral", "servo", "field")  # craft collect --search picks one per collect
    SERVO_EYE_M, SERVO_TAU_S, SERVO_GAIN, SERVO_DROP_M, SERVO_GIVE_UP_S = 0.001, 0.1, 0.02, 0.0015, 3.0
    FIELD_LEAD_M = 0.002  # with SEARCH = "field": how far the hand leads the seen peg

    def __init__(self, task: Insertion, state: HoleState, tcp_start, rng: np.random.Generator):
        super().__init__(tcp_start, rng)
        self.task, self.tip_m = task, task.tip_m
        self.hole_pos, self.hole_yaw, self.top = np.asarray(state.pos), float(state.yaw), state.top
        self.look()
        self.R_goal = rot_z(self.yaw_est) @ GRIPPER_DOWN
        self.z_target = 0.0
        self.spiral = Spiral(self.SPIRAL_PITCH_M, self.SEARCH_SPEED, self.MIN_RADIUS_M)
        self.surface_z = self.top  # [m] where the tip last touched the face
        self.correction = np.zeros(2)  # [m] visual correction of the hand's xy
        self.eye_bias = clipped_normal(rng, self.EYE[0], self.EYE[1], 2)  # [m] of the peg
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
            if self.STOP_AT_DROP:
                self.xy = view.leader_tcp_pos[:2].copy()  # stop there and push in
            self.goto("insert", t)  # the face's push gave way: the peg is over the hole
        elif self.spiral.radius > self.SEARCH_RADIUS_M:
            self.look()
            self.spiral.theta = 0.0
            self.z_target = self.top + self.AGAIN_M
            if self.FORGET_ON_LOOK:
                self.correction[:] = 0.0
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
            if self.STOP_AT_DROP:
                self.xy = view.leader_tcp_pos[:2].copy()
            return self.goto("insert", t)
        if d > self.SEARCH_RADIUS_M:
            self.look()
            self.z_target = self.top + self.AGAIN_M
            self.xy = self.est[:2].copy()
            return self.goto("descend", t)
        out = r / d if d > 1e-9 else np.array([1.0, 0.0])
        along = np.array([-out[1], out[0]])  # counter-clockwise
        step = along + min(self.SPIRAL_PITCH_M / (2 * np.pi * max(d, self.MIN_RADIUS_M)), 1.0) * out
        self.xy = seen + self.FIELD_LEAD_M * step / np.hypot(*step)

    def servo(self, view: OperatorView, tip_z: float, t: float) -> None:
        """One tick of the servo search: the seen offset of the tip from the hole, low-passed,
        a share of it taken off the hand's target; in when the face gives way."""
        seen_z = self.align(view)
        if seen_z < self.top - self.SERVO_DROP_M or self.fz < self.LOST_N:
            if self.STOP_AT_DROP:
                self.xy = view.leader_tcp_pos[:2].copy()
            self.goto("insert", t)
        elif t - self.t_phase > self.SERVO_GIVE_UP_S:
            self.z_target = self.top + self.AGAIN_M
            self.goto("descend", t)

    def align(self, view: OperatorView) -> float:
        """Look at the tip and the hole, low-pass the seen offset, move the hand a share of it;
        the seen tip's height [m]."""
        tip = view.follower_tcp_pos + view.follower_tcp_rot[:, 2] * self.tip_m
        seen = tip[:2] - self.hole_pos[:2] + self.rng.normal(0.0, self.SERVO_EYE_M, 2)
        if self.offset is None:  # the first look on the face
            self.offset = seen
        self.offset += (DT_S / self.SERVO_TAU_S) * (seen - self.offset)
        self.xy = self.xy - self.SERVO_GAIN * self.offset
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

    def finish(self, view: OperatorView, tip_z: float, t: float) -> OperatorCommand | None:
        top, deep = self.top, self.top - self.task.success_depth_m
        if self.phase == "insert":
            speed = 0.015 if tip_z > top - SHELL_LENGTH_M + 0.003 else 0.004  # slow to seat
            self.z_target = max(self.z_target - per_tick(speed), top - SLOT_DEPTH_M - 0.002)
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
            self.z_target = min(self.z_target + per_tick(0.005), top - SHELL_LENGTH_M - 0.001)
            if t - self.t_phase > 0.4:
                self.phase = "done"
                return self.command(done=True)
        return None


SHAFT_TASK = Insertion(
    name="shaft_in_hole", instruction="insert the shaft into the hole", payload=SHAFT,
    max_duration_s=14.0, object_body="fixture", finger_m=0.0095, force_geoms=("robot/shaft",),
    torque_reveals="contact with the rim, sliding on the top face, dropping into the hole and "
                   "jamming: millimetres in the image, newtons in tau_ext",
    tip_m=SHAFT_OFFSET_M + SHAFT_LENGTH_M / 2, hole_half_m=(HOLE_HALF_M, HOLE_HALF_M),
    block_half_m=(FIXTURE_HALF_M, FIXTURE_HALF_M), depth_m=FIXTURE_HEIGHT_M,  # through
    top_m={"nominal": FIXTURE_HEIGHT_M}, success_depth_m=0.025, yaw_range=0.25,
    rgba={"nominal": [0.2, 0.35, 0.6, 1.0]}, operator=ShaftOperator)
USB_TASK = UsbInsertion(
    name="usb_insertion", instruction="insert the usb plug into the socket", payload=PLUG,
    variants=("nominal", "ood-task"), trials={"nominal": 20, "ood-task": 10},
    max_duration_s=16.0, object_body="socket", finger_m=0.0042,  # per side, on the housing
    force_geoms=("robot/usb_plug", "robot/usb_housing"),
    torque_reveals="the plug resting on the socket face a fraction of a millimetre off the "
                   "slot, dropping in, and the housing seating on the face look the same at "
                   "96x96; tau_ext shows the face's push, its loss and the sharp rise at seating",
    tip_m=SHELL_OFFSET_M + SHELL_LENGTH_M / 2, hole_half_m=SLOT_HALF_M, block_half_m=(0.02, 0.014),
    depth_m=SLOT_DEPTH_M, top_m={"nominal": 0.03, "ood-task": 0.075},
    success_depth_m=0.011,  # seated within 1 mm
    yaw_range=0.3, solref=CONTACT_SOLREF, friction=METAL_FRICTION, tint_amount=0.08,
    rgba={"nominal": [0.15, 0.15, 0.17, 1.0], "ood-task": [0.85, 0.85, 0.8, 1.0]},
    operator=UsbOperator)
