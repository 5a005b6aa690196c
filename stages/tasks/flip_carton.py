"""Flip carton: a carton lying flat is pivoted upright over a low stop by the closed fingertips.

The carton (a free box, nominal 14 x 10 x 6 cm, 0.15 kg) lies on its large face, long axis
``u`` away from the robot; a 5 mm strip keeps its far end from sliding and a low backstop just
beyond the standing footprint catches it (pushing it up a tall wall fails, pivoting
it over a low stop works). The fingertip pushes the near end along ``u`` on an arc about the
strip's edge; past the tipping point (~70 deg) the carton falls onto the backstop by itself.
Success (the paper's "flipped over completely without dropping or damaging it"): upright within
15 deg, at rest, its foot at the stop, and the robot's peak push on it (MuJoCo ground truth)
below 25 N. Pushing on past the tipping point crushes it; the heavier OOD carton needs more.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from stages.sim import scene
from stages.sim.contact import contact_force_between
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.sim.teleop import OperatorCommand, OperatorView
from stages.tasks.base import EpisodeState, Task
from stages.tasks.operator import DT_S, ScriptedOperator, clipped_normal


@dataclass(frozen=True)
class Carton:
    """A carton: half extents [m] along (u: long axis, v, z: thickness), mass [kg], colour."""

    half_m: tuple[float, float, float]
    mass_kg: float
    rgb: tuple[float, float, float]


CARTONS = {
    "nominal": Carton((0.07, 0.05, 0.03), 0.15, (0.62, 0.45, 0.28)),  # brown cardboard
    "ood-object": Carton((0.075, 0.045, 0.03), 0.45, (0.82, 0.84, 0.9)),  # white, heavier
}
STRIP_M = (0.005, 0.005)  # [m] (width along u, height) of the strip at the leading edge
BACKSTOP_GAP_M = 0.004  # [m] from the standing footprint to the backstop
BACKSTOP_M = (0.01, 0.05)  # [m] (thickness along u, height)
UPRIGHT_DEG = 15.0  # [deg] the long axis within this of vertical = upright
CRUSH_N = 25.0  # [N] peak robot-on-carton contact force that dents a cardboard carton
REST_MPS, REST_RADPS = 0.02, 0.3  # [m/s], [rad/s] below these the carton is at rest
# tcp -> the fingertip pads' front-bottom edge: front face along the tcp x axis, lowest point
TIP_CORNER = np.array([0.0088, 0.0, 0.0095])  # [m]


def _box_inertia(carton: Carton) -> np.ndarray:
    """Principal inertia of a uniform box about its centre [kg m^2], (3,)."""
    hu, hv, hz = carton.half_m
    return carton.mass_kg / 3.0 * np.array([hv**2 + hz**2, hu**2 + hz**2, hu**2 + hv**2])


@dataclass
class CartonState(EpisodeState):  # pos: the carton's centre; yaw: its long axis
    half: np.ndarray  # [m] its half extents (u, v, z)
    robot_geoms: frozenset[int]  # the robot's geoms (whose push on the carton is tracked)
    geom: int  # the carton's geom


class FlipCarton(Task[CartonState]):
    def add_objects(self, spec, variant: str) -> None:
        carton = CARTONS[variant]
        hu, hv, hz = carton.half_m
        box = mujoco.mjtGeom.mjGEOM_BOX
        body = spec.worldbody.add_body(name="carton", pos=[0.5, 0.0, hz])
        body.add_freejoint(name="carton")
        body.mass = carton.mass_kg
        body.inertia = _box_inertia(carton)
        body.ipos, body.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        body.explicitinertial = True
        body.add_geom(name="carton", type=box, size=[hu, hv, hz], rgba=[*carton.rgb, 1.0],
                      contype=scene.WORLD_CONTYPE, conaffinity=scene.WORLD_CONTYPE, priority=1,
                      friction=[0.5, 0.005, 0.0001], solref=[0.004, 1.0], density=0.0)
        stop = spec.worldbody.add_body(name="stop", mocap=True)
        sw, sh = STRIP_M
        bw, bh = BACKSTOP_M
        back_u = hu + 2 * hz + BACKSTOP_GAP_M + bw / 2  # the standing carton's far face + gap
        for name, pos, size in (("strip", [hu + sw / 2, 0.0, sh / 2], [sw / 2, hv + 0.01, sh / 2]),
                                ("backstop", [back_u, 0.0, bh / 2], [bw / 2, hv + 0.01, bh / 2])):
            stop.add_geom(name=name, type=box, pos=pos, size=size, rgba=[0.3, 0.3, 0.33, 1.0],
                          contype=scene.WORLD_CONTYPE, conaffinity=scene.WORLD_CONTYPE,
                          priority=2, friction=[0.6, 0.005, 0.0001], solref=[0.004, 1.0])

    def place(self, env: Env, rng: np.random.Generator) -> CartonState:
        model, carton = env.model, CARTONS[env.variant]
        centre = np.array([rng.uniform(0.42, 0.48), rng.uniform(-0.08, 0.08), carton.half_m[2]])
        yaw = rng.uniform(-0.2, 0.2)
        quat = np.zeros(4)
        mujoco.mju_euler2Quat(quat, np.array([0.0, 0.0, yaw]), "xyz")
        joint = model.joint("carton")
        env.data.qpos[joint.qposadr[0]:joint.qposadr[0] + 7] = np.r_[centre, quat]
        env.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 6] = 0.0
        env.place_mocap("stop", np.r_[centre[:2], 0.0], yaw)
        # what cannot be seen: the carton's mass and its friction, within a range
        gid = model.geom("carton").id
        scale = rng.uniform(0.85, 1.15)
        body = model.body("carton").id
        model.body_mass[body] = carton.mass_kg * scale
        model.body_inertia[body] = _box_inertia(carton) * scale
        model.geom_friction[gid, 0] = rng.uniform(0.35, 0.7)
        robot = [g for g in range(model.ngeom)
                 if model.body(model.geom_bodyid[g]).name.startswith(scene.ROBOT_PREFIX)]
        return CartonState(pos=centre, yaw=yaw, half=np.array(carton.half_m),
                           robot_geoms=frozenset(robot), geom=gid)

    def tint(self, env: Env, state: CartonState, rng: np.random.Generator) -> None:
        scene.jitter_rgba(env.model, [state.geom], rng, amount=0.06)
        scene.jitter_rgba(env.model, scene.geoms_of_body(env.model, "stop"), rng)

    def start_tcp(self, env: Env, state: CartonState, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
        start = np.array([rng.uniform(0.32, 0.38), state.pos[1] + rng.uniform(-0.04, 0.04), 0.25])
        return start, rot_z(state.yaw) @ GRIPPER_DOWN

    # checks --------------------------------------------------------------------------------
    def contact_force(self, env: Env) -> float:
        """The robot's push on the carton [N]."""
        s = env.state
        return float(np.linalg.norm(contact_force_between(env.model, env.data, s.geom,
                                                          s.robot_geoms)))

    def _motion(self, env: Env) -> tuple[float, float, np.ndarray]:
        """(the long axis's angle from vertical [deg], the centre along the initial long axis
        from the strip's near face [m] (-hu lying flat, about +hz standing at the stop), the
        free joint's velocity (6,): linear, then angular)."""
        pos, R = self.object_pose(env)
        joint = env.model.joint("carton")
        u = rot_z(env.state.yaw)[:, 0]
        return (float(np.degrees(np.arccos(min(1.0, abs(R[2, 0]))))),
                float(u @ (pos - env.state.pos) - env.state.half[0]),
                env.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 6])

    def success(self, env: Env) -> bool:
        tilt, centre_u, vel = self._motion(env)
        at_rest = np.linalg.norm(vel[:3]) < REST_MPS and np.linalg.norm(vel[3:]) < REST_RADPS
        # standing between the strip and the backstop: not slid over the stop, not toppled
        at_stop = 0.0 <= centre_u <= 2 * env.state.half[2] + BACKSTOP_GAP_M
        return bool(tilt <= UPRIGHT_DEG and at_rest and at_stop and env.peak_force_n < CRUSH_N)

    def metrics(self, env: Env) -> dict[str, float]:
        tilt, centre_u, vel = self._motion(env)
        return {"tilt_deg": tilt, "centre_u_m": centre_u,
                "carton_speed_mps": float(np.linalg.norm(vel[:3]))}

    def make_operator(self, env: Env, rng: np.random.Generator) -> CartonOperator:
        s = env.state
        half = s.half * (1.0 + clipped_normal(rng, 0.03, 0.06, 3))
        pos = s.pos + np.r_[clipped_normal(rng, 0.003, 0.007, 2), 0]
        yaw = s.yaw + float(clipped_normal(rng, 0.02, 0.05))
        return CartonOperator(pos, yaw, half, env.follower.tcp_pos, rng)


class CartonOperator(ScriptedOperator):
    """Find the near end face by touch, pivot the carton on an arc under a light push, let go
    when the push vanishes (past the tipping point), back off when it grows too large.
    Perception: the carton's pose and size, a few mm off. Works in the carton's vertical plane:
    ``u`` along its long axis toward the stop, ``z`` up; the fingertip is the pads' front edge."""

    TOUCH_N = 1.0  # [N] push felt along u that means "touching the near end face"
    PUSH_N = 3.0  # [N] the least push kept along the carton's axis while lifting
    PUSH_HIGH_N = 8.0  # [N] above it, ease off while lifting
    PUSH_TOP_N = 1.0  # [N] near the tipping point, ease off down to this push
    PUSH_MAX_N = 15.0  # [N] above it, hold the arc (and ease off)
    LOST_N = 0.3  # [N] the push has vanished
    OMEGA, OMEGA_TOP = 0.4, 0.12  # [rad/s] arc rate; near the tipping point
    PRESS_GAIN = 0.004  # [m/s/N] press-in rate per newton of missing push
    PRESS_RATE = 0.015  # [m/s] largest press-in / ease-off rate along the carton's axis
    EASE_RATE = 0.004  # [m/s] ease-off rate near the tipping point
    FIND_RATE = 0.01  # [m/s] press-in rate near the tipping point when the push has vanished
    PAST_RAD = np.radians(9.0)  # [rad] arc beyond the estimated balance point (the carton
    # lags the arc by 2-8 deg): from here on, ease off to nothing and let it fall
    GONE_S = 0.25  # [s] no push while pressing in near the tipping point: it fell away

    def __init__(self, pos, yaw, half, tcp_start, rng: np.random.Generator):
        super().__init__(tcp_start, rng)
        self.pos, self.yaw, self.half = np.asarray(pos), float(yaw), np.asarray(half)
        self.R_world = rot_z(self.yaw)  # carton frame (u, v, z) -> world
        self.R_tool = self.R_world @ GRIPPER_DOWN
        hu, _, hz = self.half
        self.pivot = np.array([hu + 0.001, STRIP_M[1]])  # (u, z) of the strip's top edge
        self.height = min(max(hz, 0.022), 0.035)  # [m] fingertip height on the near face
        self.u = -hu - 0.03  # [m] fingertip along u (carton frame)
        self.phi, self.press, self.radius = 0.0, 0.0, 0.0
        self.t_low = 0.0  # [s] how long the push has been below LOST_N

    def _tcp(self, u: float, z: float) -> np.ndarray:
        """Tcp position placing the fingertip point at (u, z) of the carton's plane."""
        tip = self.pos + self.R_world @ np.array([u, 0.0, 0.0])
        tip[2] = z
        return tip - self.R_tool @ TIP_CORNER

    def _cmd(self, u: float, z: float, done: bool = False) -> OperatorCommand:
        return self.command(self._tcp(u, z), self.R_tool, 0.0, done)

    def _release(self, t: float) -> None:
        self.goto("release", t)
        self.release_from = self._arc()

    def _axis(self) -> np.ndarray:
        """The carton's long axis toward the pivot at the arc angle, world frame (3,)."""
        c, s = np.cos(self.phi), np.sin(self.phi)
        return self.R_world @ np.array([c, 0.0, -s])

    def _arc(self) -> tuple[float, float]:
        """(u, z) of the fingertip on the arc at ``phi``, pressed in by ``press``."""
        du, dz = -self.radius + self.press, self.height - self.pivot[1]
        c, s = np.cos(self.phi), np.sin(self.phi)
        return self.pivot[0] + du * c + dz * s, self.pivot[1] - du * s + dz * c

    def act(self, view: OperatorView) -> OperatorCommand:
        t = view.time_s
        felt = self.feel(view)
        dt = DT_S
        hu, _, hz = self.half
        if self.phase == "approach":
            s = self.share(t, 2.0)
            goal = self._tcp(self.u, 2 * hz + 0.02)
            if s >= 1.0:
                self.goto("descend", t)
            return self.command(self.from_start(goal, s), self.R_tool, 0.0)
        if self.phase == "descend":
            s = self.share(t, 1.0)
            z = (1 - s) * (2 * hz + 0.02) + s * self.height
            if s >= 1.0:
                self.goto("advance", t)
            return self._cmd(self.u, z)
        if self.phase == "advance":  # forward along u until the near end face pushes back
            self.u += 0.03 * dt
            push = -float(felt @ self.R_world[:, 0])
            if push > self.TOUCH_N:
                self.radius = self.pivot[0] - self.u
                self.press = 0.001
                self.goto("pivot", t)
            elif self.u > -hu + 0.03:  # nothing there: look again from higher up
                self.u = -hu - 0.03
                self.goto("approach", t)
                self.start = view.leader_tcp_pos.copy()
            return self._cmd(self.u, self.height)
        if self.phase == "pivot":
            push = -float(felt @ self._axis())
            balance = np.arctan2(hu, hz - self.pivot[1])  # centre of mass over the pivot
            self.t_low = self.t_low + dt if push < self.LOST_N else 0.0
            if self.phi < balance - np.radians(10.0):
                # lift: press along the carton's axis to keep the push within a band (a heavy
                # carton needs more); hold the arc if it grows too large
                error = self.PUSH_N - push if push < self.PUSH_N else min(self.PUSH_HIGH_N - push, 0.0)
                self.press += float(np.clip(self.PRESS_GAIN * error,
                                            -self.PRESS_RATE, self.PRESS_RATE)) * dt
                self.press = min(self.press, 0.012)
                if push < self.PUSH_MAX_N:
                    self.phi += self.OMEGA * dt
            elif push > self.LOST_N:
                # near the balance point: a lighter touch, slowly; it leans back on the finger.
                # Past it, ease off to nothing: it should fall away from the fingertip
                past = self.phi > balance + self.PAST_RAD
                if push > (0.0 if past else self.PUSH_TOP_N):
                    self.press -= self.EASE_RATE * dt
                self.phi += self.OMEGA_TOP * dt
                if push > self.PUSH_MAX_N or self.phi > np.radians(88.0):
                    self._release(t)  # against the backstop: stop pushing
            elif self.phi < balance + self.PAST_RAD:
                self.press = min(self.press + self.FIND_RATE * dt, 0.012)  # feel for it
                self.phi += self.OMEGA_TOP * dt
            elif self.t_low > self.GONE_S:
                self._release(t)  # it fell away from the fingertip: past the balance point
            return self._cmd(*self._arc())
        if self.phase == "release":  # up, then back, away from the carton; watch it settle
            up, back = self.share(t, 0.5), self.share(t, 1.0, delay_s=0.4)
            u0, z0 = self.release_from
            return self._cmd(u0 - 0.05 * back, z0 + 0.02 * up, done=t - self.t_phase > 2.5)
        return self._cmd(self.u, self.height)


TASK = FlipCarton(
    name="flip_carton", instruction="flip the carton upright", object_body="carton",
    variants=("nominal", "ood-object"), trials={"nominal": 20, "ood-object": 20},
    max_duration_s=16.0, force_cap_n=CRUSH_N,
    torque_reveals="whether the fingertip still bears on the carton: the push rises as it lifts "
                   "and vanishes at the tipping point, when it falls onto the stop (pressing on "
                   "crushes it); and how heavy the carton is")
