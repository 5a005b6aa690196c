"""Insertions, one family: a peg held in the gripper into a hole of (sub-)millimetre clearance.

``shaft_in_hole``: a 20 mm square shaft into a 21 mm square hole 40 mm deep between four walls.
``usb_insertion``: a USB-A plug (a 12 x 4.5 mm metal shell, the payload, before a 16 x 8 mm
housing that :meth:`UsbInsertion.add_tool` adds) into a 12.6 x 5.1 mm slot 14 mm deep, 0.3 mm a
side; ``ood-task`` raises the socket on a 45 mm pedestal in new colours. Success, by the
follower's forward kinematics: the tip inside the hole, ``success_depth_m`` below its face.
The operator (:mod:`stages.tasks.insertion_operator`) approaches, lowers until it feels the
face, searches it under light pressure until it gives way, then pushes in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from stages.sim import scene
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.sim.robot import Payload
from stages.tasks.base import EpisodeState, Task
from stages.tasks.insertion_operator import InsertionOperator, ShaftOperator, UsbOperator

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
class Insertion(Task[HoleState]):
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
        assert self.operator is not None, f"{self.name}: a member of the family sets its operator"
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
