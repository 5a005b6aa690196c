"""Shaft-to-hole insertion: a square shaft held in the gripper, a hole of 1 mm clearance.

The fixture is four boxes around a 21 mm square hole, 40 mm deep, on a seeded random pose.
Success: the shaft's tip, by forward kinematics, at least 25 mm below the fixture's top and
inside the hole. What the torque reveals: touching the rim, sliding on the top face and
dropping into the hole differ by millimetres (invisible at 96x96) but by newtons in tau_ext;
a jam shows as a large upward force with the tip still high.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages import visuals, world
from stages.contact import geom_contact_force
from stages.kinematics import GRIPPER_DOWN, rot_z
from stages.robot import HOME_Q, Payload
from stages.tasks.base import Operator, OperatorCommand, OperatorView, Task

HOLE_HALF_M = 0.0105  # [m] half width of the square hole (shaft 10 mm: 0.5 mm each side)
SHAFT_HALF_M = 0.010  # [m]
SHAFT_LENGTH_M = 0.10  # [m]
SHAFT_OFFSET_M = 0.03  # [m] shaft centre along the tcp z axis; tip at offset + length / 2
FIXTURE_HALF_M = 0.04  # [m] outer half width
FIXTURE_HEIGHT_M = 0.04  # [m]
SUCCESS_DEPTH_M = 0.025  # [m] tip below the top face
TIP_M = SHAFT_OFFSET_M + SHAFT_LENGTH_M / 2  # [m] tip along the tcp z axis
SHAFT = Payload("shaft", (SHAFT_HALF_M, SHAFT_HALF_M, SHAFT_LENGTH_M / 2), SHAFT_OFFSET_M, 0.05)


def _wall_boxes() -> list[tuple[list[float], list[float]]]:
    """(centre, half size) of the four walls in the fixture frame."""
    a, b, h = HOLE_HALF_M, FIXTURE_HALF_M, FIXTURE_HEIGHT_M / 2
    mid, half = (a + b) / 2, (b - a) / 2
    return [([0.0, mid, h], [b, half, h]), ([0.0, -mid, h], [b, half, h]),
            ([mid, 0.0, h], [half, a, h]), ([-mid, 0.0, h], [half, a, h])]


@dataclass
class ShaftInHole(Task):
    name: str = "shaft_in_hole"
    instruction: str = "insert the shaft into the hole"
    variants: tuple[str, ...] = ("nominal",)
    trials: dict[str, int] = field(default_factory=lambda: {"nominal": 20})
    payload: Payload | None = SHAFT
    max_duration_s: float = 14.0
    torque_reveals: str = ("contact with the rim, sliding on the top face, dropping into the hole "
                           "and jamming: millimetres in the image, newtons in tau_ext")

    def add_objects(self, spec, variant: str) -> None:
        import mujoco

        body = spec.worldbody.add_body(name="fixture", mocap=True)
        for i, (pos, size) in enumerate(_wall_boxes()):
            body.add_geom(name=f"fixture_wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos,
                          size=size, rgba=[0.2, 0.35, 0.6, 1.0], contype=world.WORLD_CONTYPE,
                          conaffinity=world.WORLD_CONTYPE, solref=[0.004, 1.0],
                          friction=[0.1, 0.005, 0.0001])

    def reset(self, env, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        pos = np.array([rng.uniform(0.45, 0.58), rng.uniform(-0.12, 0.12), 0.0])
        yaw = rng.uniform(-0.25, 0.25)
        env.place_mocap("fixture", pos, yaw)
        env.state.update(hole_pos=pos, hole_yaw=yaw)
        visuals.jitter_lights(env.model, rng)
        visuals.jitter_material(env.model, "table", rng)
        visuals.jitter_rgba(env.model, visuals.geoms_of_body(env.model, "fixture"), rng)
        start = np.array([rng.uniform(0.38, 0.46), rng.uniform(-0.05, 0.05), 0.22])
        q = env.kinematics.solve(np.r_[HOME_Q, 0.01, 0.01], start, GRIPPER_DOWN, iters=200)
        return q[:7], 0.0095

    # success -------------------------------------------------------------------------------
    def _tip_in_fixture(self, env) -> np.ndarray:
        """The shaft tip in the fixture frame [m] (forward kinematics of the follower)."""
        tip = env.follower.tcp_pos + env.follower.tcp_rot[:, 2] * TIP_M
        local = tip - env.state["hole_pos"]
        return rot_z(-env.state["hole_yaw"]) @ local

    def success(self, env) -> bool:
        x, y, z = self._tip_in_fixture(env)
        inside = max(abs(x), abs(y)) < HOLE_HALF_M
        return bool(inside and z <= FIXTURE_HEIGHT_M - SUCCESS_DEPTH_M)

    def metrics(self, env) -> dict[str, float]:
        x, y, z = self._tip_in_fixture(env)
        # depth below the fixture's top, and how far off the hole's axis the tip is
        return {"depth_m": float(FIXTURE_HEIGHT_M - z), "off_axis_m": float(np.hypot(x, y))}

    def object_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        body = env.model.body("fixture").id
        return env.data.xpos[body].copy(), env.data.xmat[body].reshape(3, 3).copy()

    def on_tick(self, env) -> None:
        if round(env.time_s / env.dt_s) % 10 == 0:
            force = geom_contact_force(env.model, env.data, env.model.geom("robot/shaft").id)
            env.peak_force_n = max(env.peak_force_n, float(np.linalg.norm(force)))

    def make_operator(self, env, rng: np.random.Generator) -> Operator:
        return ShaftOperator(env.state["hole_pos"], env.state["hole_yaw"], env.follower.tcp_pos, rng)


class ShaftOperator(Operator):
    """Approach, touch, spiral search under light pressure, insert, back off on a jam.

    Perception: the hole pose with ~1 mm of visual error. Feel: the force fed back to the leader.
    """

    TOUCH_N = 3.0  # [N] upward feel that means "touching the top face"
    JAM_N = 14.0  # [N] upward feel while inserting that means "jammed"
    PRESS_M = 0.004  # [m] how far below the touched surface the hand pushes while searching
    SEARCH_SPEED = 0.008  # [m/s] along the spiral
    SPIRAL_PITCH_M = 0.0007  # [m] radial step per turn
    SEARCH_RADIUS_M = 0.0035  # [m] look again past this

    def __init__(self, hole_pos, hole_yaw, tcp_start, rng: np.random.Generator):
        self.rng = rng
        self.hole_pos, self.hole_yaw = np.asarray(hole_pos), float(hole_yaw)
        self._look()
        self.R_goal = rot_z(self.yaw_est) @ GRIPPER_DOWN
        self.start = np.asarray(tcp_start, dtype=float)
        self.phase, self.t_phase = "approach", 0.0
        self.z_target = 0.0
        self.theta, self.jams = 0.0, 0
        self.fz = 0.0  # [N] felt upward force, low-passed
        self.surface_z = FIXTURE_HEIGHT_M  # [m] where the tip last touched the top face
        self.correction = np.zeros(2)  # [m] visual correction of the hand's xy
        self.eye_bias = np.clip(rng.normal(0.0, 0.0003, 2), -0.0008, 0.0008)  # [m] of the shaft
        self.xy = self.est[:2].copy()

    def _look(self) -> None:
        """Estimate the hole's pose by eye: millimetre error."""
        self.est = self.hole_pos + np.r_[np.clip(self.rng.normal(0.0, 0.001, 2), -0.0025, 0.0025), 0]
        self.yaw_est = self.hole_yaw + float(np.clip(self.rng.normal(0.0, 0.003), -0.008, 0.008))

    def _tcp_for_tip(self, xy: np.ndarray, tip_z: float) -> np.ndarray:
        return np.r_[xy, tip_z + TIP_M]  # the tool points down: tcp is TIP_M above the tip

    def _goto(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t

    def act(self, view: OperatorView) -> OperatorCommand:
        t = view.time_s
        self.fz = 0.8 * self.fz + 0.2 * float(view.felt_force[2])  # what a hand feels: ~50 ms lag
        fz = self.fz
        tip_z = view.leader_tcp_pos[2] - TIP_M
        top = FIXTURE_HEIGHT_M
        if self.phase == "approach":
            s = min(1.0, (t - self.t_phase) / 2.0)
            s = s * s * s * (10 - 15 * s + 6 * s * s)  # minimum jerk
            goal = self._tcp_for_tip(self.est[:2], top + 0.012)
            pos = (1 - s) * self.start + s * goal
            R = rot_z(s * self.yaw_est) @ GRIPPER_DOWN
            if s >= 1.0:
                self._goto("descend", t)
                self.z_target = top + 0.012
            return OperatorCommand(pos, R, 0.0095, phase=self.phase)
        if self.phase == "descend":
            self.z_target -= (0.02 if self.z_target > top + 0.004 else 0.008) / 100.0
            if tip_z < self.surface_z - 0.0025:
                self._goto("insert", t)  # the resistance gave way: the shaft dropped in  # went straight in
            elif fz > self.TOUCH_N or (self.z_target < tip_z - 0.003 and tip_z < top + 0.003):
                self.surface_z = tip_z  # touched the top face: search under light pressure
                self.z_target = tip_z - self.PRESS_M
                self._goto("search", t)
        elif self.phase == "search":
            self.theta += self.SEARCH_SPEED / 100.0 / max(self._radius(), 0.0005)
            r = self._radius()
            path = self.est[:2] + r * np.array([np.cos(self.theta), np.sin(self.theta)])
            # watch the shaft and steer it onto the spiral: contact pushes it sideways
            seen = view.follower_tcp_pos[:2] + self.eye_bias
            self.correction += 0.05 * (path - seen)
            self.xy = path + self.correction
            if tip_z < self.surface_z - 0.0025:
                self._goto("insert", t)  # the resistance gave way: the shaft dropped in
            elif r > self.SEARCH_RADIUS_M:
                self._look()
                self.theta = 0.0
                self.z_target = top + 0.004
                self.xy = self.est[:2].copy()
                self._goto("descend", t)
        elif self.phase == "insert":
            self.z_target = max(self.z_target - 0.025 / 100.0, top - SUCCESS_DEPTH_M - 0.006)
            if fz > self.JAM_N and tip_z > top - SUCCESS_DEPTH_M:
                self.jams += 1
                self.z_target = tip_z + 0.004
                self._goto("backoff" if tip_z < top - 0.008 else "descend", t)
            elif tip_z <= top - SUCCESS_DEPTH_M - 0.003:
                self._goto("hold", t)
        elif self.phase == "backoff":
            if t - self.t_phase > 0.3:
                self._goto("insert", t)
        elif self.phase == "hold" and t - self.t_phase > 0.4:
            return OperatorCommand(view.leader_tcp_pos, self.R_goal, 0.0095, done=True, phase="done")
        return OperatorCommand(self._tcp_for_tip(self.xy, self.z_target), self.R_goal, 0.0095,
                               phase=self.phase)

    def _radius(self) -> float:
        return self.SPIRAL_PITCH_M * self.theta / (2 * np.pi)


TASK = ShaftInHole()
