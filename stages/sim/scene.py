"""The MuJoCo scene: table, lights, a third-person camera, the robot, a task's objects; the
offscreen renderer; the seeded randomisation of what the cameras see.

World geoms use ``contype = conaffinity = 3``: they touch the robot (``2, 1``) and each other,
the robot never touches itself. Rendering uses ``offsamples=0 shadowsize=0`` (else about 60 ms a
frame). The look (lights, colours, the table's texture tint) is drawn around the
model's *compiled* values (remembered on first use), so an episode's look depends only on its
seed, never on the episodes before it.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable

import mujoco
import numpy as np

from stages.sim import robot
from stages.sim.clocks import TIMESTEP_S

CAMERAS = ("agentview", "robot0_eye_in_hand")
WORLD_CONTYPE = 3
ROBOT_PREFIX = "robot/"  # names of the robot's joints, bodies, actuators in the world

SCENE_XML = """
<mujoco model="craft">
  <option timestep="{dt}" integrator="implicitfast" impratio="10" cone="elliptic"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="256" offheight="256"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64"
             rgb1="0.55 0.42 0.3" rgb2="0.5 0.38 0.27"/>
    <material name="table" texture="grid" texrepeat="6 6"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.45 0.5 0.58" rgb2="0.12 0.12 0.15"
             width="32" height="32"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.6 -0.6 1.6" dir="-0.2 0.4 -1" diffuse="0.6 0.6 0.6"/>
    <geom name="table" type="box" pos="0.45 0 -0.02" size="0.55 0.6 0.02" material="table"
          contype="3" conaffinity="3" friction="0.6 0.005 0.0001"/>
    <camera name="agentview" pos="0.95 0 0.6" xyaxes="0 1 0 -0.774 0 0.633" fovy="42"/>
  </worldbody>
</mujoco>
"""


def build_model(
    payload: robot.Payload | None,
    add_objects: Callable[[object], None] | None = None,
    add_tool: Callable[[object], None] | None = None,
):
    """Compile the world with the robot attached at the origin.

    add_objects: called with the scene's ``MjSpec`` to add a task's bodies and geoms (and to
    change ``spec.option`` where a task needs it).
    add_tool: called with the robot's ``MjSpec`` before it is attached, to add non-rigid tool
    parts to the ``panda_hand_tcp`` body (rigid ones belong in ``payload``, which Pinocchio
    models too). Returns the compiled ``mujoco.MjModel``.
    """
    scene = mujoco.MjSpec.from_string(SCENE_XML.format(dt=TIMESTEP_S))
    frame = scene.worldbody.add_frame(pos=[0.0, 0.0, 0.0])
    robot_spec = robot.mujoco_spec(payload)
    if add_tool is not None:
        add_tool(robot_spec)
    scene.attach(robot_spec, frame=frame, prefix=ROBOT_PREFIX)
    if add_objects is not None:
        add_objects(scene)
    return scene.compile()


class Renderer:
    """Offscreen RGB renderer for the two cameras, at ``size`` x ``size`` pixels."""

    def __init__(self, model, size: int):
        self.size = size
        self._renderer = mujoco.Renderer(model, height=size, width=size)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = [1, 1, 1, 1, 0, 0]  # hide group 4 (sites, markers)
        self._cam_ids = {name: camera_id(model, name) for name in CAMERAS}

    def render(self, data) -> dict[str, np.ndarray]:
        """RGB frames, ``{camera: uint8 (size, size, 3)}``."""
        frames = {}
        for name, cam_id in self._cam_ids.items():
            self._renderer.update_scene(data, camera=cam_id, scene_option=self._option)
            frames[name] = self._renderer.render().copy()
        return frames

    def close(self) -> None:
        self._renderer.close()


def camera_id(model, name: str) -> int:
    """Id of a world camera or of a robot camera (which carries the robot prefix)."""
    for full in (name, ROBOT_PREFIX + name):
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, full)
        if cam_id >= 0:
            return cam_id
    raise KeyError(f"no camera {name!r} in the model")


# the look -----------------------------------------------------------------------------------
# the compiled look of each live model; weak keys, so a freed model's entry goes with it
_BASE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _base(model) -> dict[str, np.ndarray]:
    if model not in _BASE:
        _BASE[model] = {"light_diffuse": model.light_diffuse.copy(),
                        "light_pos": model.light_pos.copy(),
                        "geom_rgba": model.geom_rgba.copy(), "mat_rgba": model.mat_rgba.copy()}
    return _BASE[model]


def jitter_lights(model, rng: np.random.Generator, brightness: float = 0.25,
                  shift_m: float = 0.3) -> None:
    """Scale every light's diffuse by 1 ± ``brightness`` and move it by up to ``shift_m``."""
    base = _base(model)
    n = model.nlight
    model.light_diffuse[:] = base["light_diffuse"] * rng.uniform(1 - brightness, 1 + brightness, (n, 1))
    model.light_pos[:] = base["light_pos"] + rng.uniform(-shift_m, shift_m, (n, 3))


TINT = 0.12  # [-] the default largest colour offset per channel (jitter_rgba)


def jitter_rgba(model, geom_ids: list[int], rng: np.random.Generator, amount: float = TINT,
                rgb: tuple[float, float, float] | None = None) -> None:
    """Tint geoms: one random offset of up to ``amount`` per channel, or set ``rgb`` first."""
    base = _base(model)
    colour = np.asarray(rgb) if rgb is not None else None
    offset = rng.uniform(-amount, amount, 3)
    for gid in geom_ids:
        start = colour if colour is not None else base["geom_rgba"][gid, :3]
        model.geom_rgba[gid, :3] = np.clip(start + offset, 0.0, 1.0)


def jitter_material(model, name: str, rng: np.random.Generator, amount: float = 0.15) -> None:
    """Tint a material (e.g. the table's texture) by up to ``amount`` per channel."""
    mid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
    base = _base(model)["mat_rgba"][mid, :3]
    model.mat_rgba[mid, :3] = np.clip(base + rng.uniform(-amount, amount, 3), 0.0, 2.0)


def geoms_of_body(model, body_name: str) -> list[int]:
    """Ids of the geoms of one body."""
    bid = model.body(body_name).id
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid]
