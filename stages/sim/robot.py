"""The Franka Panda: one URDF (from ``example-robot-data``) for both Pinocchio and MuJoCo.

Pinocchio computes the dynamics the controller and the observer need; MuJoCo is the plant.
Both are built from the same URDF text, with the same armature and the same rigid payload
(e.g. a shaft held in the gripper), so the two agree on M(q) and g(q) to machine precision.

Frames: ``W`` world (z up, the robot base at the origin on the table top), ``tcp`` the
``panda_hand_tcp`` frame between the fingertips (its z axis points out of the hand).
"""

from __future__ import annotations

import re
import site
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
TCP_FRAME = "panda_hand_tcp"
NQ_ARM = 7
ARMATURE = 0.1  # [kg m^2] rotor inertia added to each arm joint, in both models (stabilises joint 7)
HOME_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])  # [rad] gripper down, in front of the base


@cache
def robots_dir() -> Path:
    """The ``robots`` folder of the installed ``example-robot-data`` package."""
    for root in [*site.getsitepackages(), site.getusersitepackages()]:
        path = Path(root) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if path.is_dir():
            return path
    raise FileNotFoundError("example-robot-data is not installed (pip install example-robot-data)")


@cache
def urdf_text() -> str:
    """The Panda URDF with mesh paths made absolute."""
    path = robots_dir() / "panda_description" / "urdf" / "panda.urdf"
    return path.read_text().replace("package://example-robot-data/robots/", f"{robots_dir()}/")


@dataclass(frozen=True)
class Payload:
    """A rigid box held in the gripper, centred ``offset_m`` along the tcp z axis.

    half_size_m: box half extents in the tcp frame [m]; mass_kg: [kg].
    """

    name: str
    half_size_m: tuple[float, float, float]
    offset_m: float
    mass_kg: float
    rgba: tuple[float, float, float, float] = (0.75, 0.75, 0.8, 1.0)

    def inertia_diag(self) -> np.ndarray:
        """Principal inertia of a solid box about its centre [kg m^2], shape (3,)."""
        a, b, c = (2 * np.asarray(self.half_size_m)) ** 2
        return self.mass_kg / 12.0 * np.array([b + c, a + c, a + b])


def pinocchio_model(payload: Payload | None = None):
    """The Pinocchio model (nq = 9: 7 arm joints + 2 fingers), armature set, payload appended."""
    import pinocchio as pin

    model = pin.buildModelFromXML(urdf_text())
    model.armature[:NQ_ARM] = ARMATURE
    if payload is not None:
        j7 = model.getJointId("panda_joint7")
        j7_M_tcp = model.frames[model.getFrameId(TCP_FRAME)].placement
        tcp_M_body = pin.SE3(np.eye(3), np.array([0.0, 0.0, payload.offset_m]))
        inertia = pin.Inertia(payload.mass_kg, np.zeros(3), np.diag(payload.inertia_diag()))
        model.appendBodyToJoint(j7, inertia, j7_M_tcp * tcp_M_body)
    return model


def mujoco_spec(payload: Payload | None = None):
    """The MuJoCo spec of the robot alone: 7 torque motors, a gripper, a wrist camera.

    Robot geoms collide with the world only (``contype=2, conaffinity=1``); world geoms use
    ``contype=conaffinity=3`` (see :mod:`stages.sim.scene`).
    """
    import mujoco

    text = re.sub(r"<visual>.*?</visual>", "", urdf_text(), flags=re.DOTALL)  # one mesh per link
    spec = mujoco.MjSpec.from_string(text)
    spec.compiler.fusestatic = False  # keep panda_hand and panda_hand_tcp as bodies
    effort = _effort_limits()
    for joint in spec.joints:
        if joint.name in ARM_JOINTS:
            joint.armature = ARMATURE
            motor = spec.add_actuator(name=f"motor_{joint.name[-1]}", target=joint.name)
            motor.trntype = mujoco.mjtTrn.mjTRN_JOINT
            motor.ctrlrange = [-effort[joint.name], effort[joint.name]]
            motor.ctrllimited = 1
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 2, 1
        geom.rgba = [0.92, 0.92, 0.92, 1.0]
        geom.group = 1
    for finger in ("panda_leftfinger", "panda_rightfinger"):
        for geom in spec.body(finger).geoms:
            geom.rgba = [0.2, 0.2, 0.22, 1.0]
            geom.friction = [1.0, 0.005, 0.0001]
    grip = spec.add_actuator(name="gripper", target=FINGER_JOINTS[0])
    grip.trntype = mujoco.mjtTrn.mjTRN_JOINT
    grip.gainprm[0] = 400.0  # [N/m]
    grip.biasprm[:3] = [0.0, -400.0, -40.0]  # position servo with damping [N s/m]
    grip.ctrlrange, grip.ctrllimited = [0.0, 0.04], 1
    grip.forcerange, grip.forcelimited = [-70.0, 70.0], 1
    tcp = spec.body(TCP_FRAME)
    tcp.add_site(name="tcp", size=[0.004, 0, 0], rgba=[1, 0, 0, 0], group=4)
    hand = spec.body("panda_hand")
    hand.add_camera(
        name="robot0_eye_in_hand", pos=[0.05, 0.0, 0.04], fovy=75.0,
        xyaxes=[0, -1, 0, -1, 0, 0],  # looks along the tcp z axis, past the fingers
    )
    if payload is not None:
        body = tcp.add_body(name=payload.name, pos=[0.0, 0.0, payload.offset_m])
        body.mass = payload.mass_kg
        body.inertia = payload.inertia_diag()
        body.ipos, body.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        body.explicitinertial = True
        body.add_geom(
            name=payload.name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(payload.half_size_m),
            rgba=list(payload.rgba), contype=2, conaffinity=1, group=1,
            solref=[0.004, 1.0], friction=[0.1, 0.005, 0.0001], density=0.0,
        )
    return spec


@cache
def _effort_limits() -> dict[str, float]:
    """Joint torque limits [N m] from the URDF."""
    found = re.findall(r'<joint name="(panda_joint\d)".*?<limit effort="([\d.]+)"', urdf_text(), re.DOTALL)
    return {name: float(effort) for name, effort in found}


def effort_limits() -> np.ndarray:
    """Arm joint torque limits [N m], shape (7,)."""
    limits = _effort_limits()
    return np.array([limits[name] for name in ARM_JOINTS])
