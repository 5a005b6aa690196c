"""Flip carton: a carton lying flat is pivoted upright over a low stop by the closed fingertips.

The carton (a free box, nominal 14 x 10 x 6 cm, 0.15 kg) lies on its large face with its long
axis ``u`` pointing away from the robot. A 5 mm strip at its leading (far) end keeps that end
from sliding; a low backstop a few millimetres beyond the standing footprint catches it
(DESIGN.md: pushing a carton up a tall wall fails, pivoting it over a low stop works). The
fingertip pushes the near end face along the carton's long axis while sweeping an arc about
the strip's edge; past the tipping point (the centre of mass over the pivot, ~70 deg) the
carton falls onto the backstop by itself.

Success (the paper's "flipped over completely without dropping or damaging it"): the carton's
long axis within 15 deg of vertical and at rest, its foot still at the stop (not slid over it,
not toppled), and the peak contact force of the robot on the carton (MuJoCo ground truth)
below 25 N. What the torque reveals: whether the fingertip still bears on the carton -- the
push rises while lifting, and vanishes when the carton passes its tipping point and falls
onto the stop; a few millimetres in a 96x96 image, a clear step in tau_ext. Pushing on after
that presses the carton into the backstop (crushing it); the heavier OOD carton needs a
harder push, which the image does not show either.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
REST_MPS = 0.02  # [m/s] carton speed below which it is at rest
REST_RADPS = 0.3  # [rad/s] carton turn rate below which it is at rest
TIP_FRONT_M = 0.0088  # [m] fingertip pads' front face, along the tcp x axis
TIP_BELOW_M = 0.0095  # [m] fingertip pads' lowest point below the tcp
TIP_CORNER = np.array([TIP_FRONT_M, 0.0, TIP_BELOW_M])  # tcp -> the pads' front-bottom edge


def _box_inertia(carton: Carton) -> np.ndarray:
    """Principal inertia of a uniform box about its centre [kg m^2], (3,)."""
    hu, hv, hz = carton.half_m
    return carton.mass_kg / 3.0 * np.array([hv**2 + hz**2, hu**2 + hz**2, hu**2 + hv**2])


@dataclass
class CartonState(EpisodeState):
    pos: np.ndarray  # [m] the carton's centre at the reset
    yaw: float  # [rad] its long axis at the reset
    half: np.ndarray  # [m] its half extents (u, v, z)
    robot_geoms: frozenset[int]  # the robot's geoms (whose push on the carton is tracked)
    geom: int  # the carton's geom


@dataclass
class FlipCarton(Task):
    name: str = "flip_carton"
    instruction: str = "flip the carton upright"
    variants: tuple[str, ...] = ("nominal", "ood-object")
    trials: dict[str, int] = field(default_factory=lambda: {"nominal": 20, "ood-object": 20})
    max_duration_s: float = 16.0
    torque_reveals: str = ("whether the fingertip still bears on the carton: the push rises as "
                           "it lifts and vanishes at the tipping point, when it falls onto the "
                           "stop (pressing on crushes it); and how heavy the carton is")
    object_body: str = "carton"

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

    # state ---------------------------------------------------------------------------------
    def _carton(self, env: Env) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre [m] (3,), W_R_carton (3, 3), velocity (6,): angular then linear)."""
        pos, R = self.object_pose(env)
        joint = env.model.joint("carton")
        vel = env.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 6]
        return pos, R, np.r_[vel[3:], vel[:3]]

    def _tilt_deg(self, env: Env) -> float:
        """Angle of the carton's long axis from vertical [deg]."""
        _, R, _ = self._carton(env)
        return float(np.degrees(np.arccos(min(1.0, abs(R[2, 0])))))

    def _centre_u(self, env: Env) -> float:
        """The carton centre along its initial long axis, from the strip's near face [m]
        (-hu lying flat, about +hz standing at the stop)."""
        pos, _, _ = self._carton(env)
        u = rot_z(env.state.yaw)[:, 0]
        return float(u @ (pos - env.state.pos) - env.state.half[0])

    def contact_force(self, env: Env) -> float:
        """The robot's push on the carton [N]."""
        s = env.state
        return float(np.linalg.norm(contact_force_between(env.model, env.data, s.geom,
                                                          s.robot_geoms)))

    def success(self, env: Env) -> bool:
        _, _, vel = self._carton(env)
        hz = env.state.half[2]
        upright = self._tilt_deg(env) <= UPRIGHT_DEG
        at_rest = np.linalg.norm(vel[3:]) < REST_MPS and np.linalg.norm(vel[:3]) < REST_RADPS
        # standing between the strip and the backstop: not slid over the stop, not toppled
        at_stop = 0.0 <= self._centre_u(env) <= 2 * hz + BACKSTOP_GAP_M
        return bool(upright and at_rest and at_stop and env.peak_force_n < CRUSH_N)

    def metrics(self, env: Env) -> dict[str, float]:
        _, _, vel = self._carton(env)
        return {"tilt_deg": self._tilt_deg(env), "centre_u_m": self._centre_u(env),
                "carton_speed_mps": float(np.linalg.norm(vel[3:]))}

    def make_operator(self, env: Env, rng: np.random.Generator) -> CartonOperator:
        s = env.state
        half = s.half * (1.0 + clipped_normal(rng, 0.03, 0.06, 3))
        pos = s.pos + np.r_[clipped_normal(rng, 0.003, 0.007, 2), 0]
        yaw = s.yaw + float(clipped_normal(rng, 0.02, 0.05))
        return CartonOperator(pos, yaw, half, env.follower.tcp_pos, rng)


class CartonOperator(ScriptedOperator):
    """Find the near end face by touch, pivot the carton on an arc under a light push, let go
    when the push vanishes (past the tipping point), back off when it grows too large.

    Perception: the carton's pose and size with a few millimetres of error. Feel: the force fed
    back to the leader, low-passed. Works in the carton's vertical plane: ``u`` along its long
    axis toward the stop, ``z`` up; the fingertip point is the pads' front-bottom edge.
    """

    TOUCH_N = 1.0  # [N] push felt along u that means "touching the near end face"
    PUSH_N = 3.0  # [N] the least push kept along the carton's axis while lifting
    PUSH_HIGH_N = 8.0  # [N] above it, ease off while lifting
    PUSH_TOP_N = 1.0  # [N] near the tipping point, ease off down to this push
    PUSH_MAX_N = 15.0  # [N] above it, hold the arc (and ease off)
    LOST_N = 0.3  # [N] the push has vanished
    OMEGA = 0.4  # [rad/s] arc rate
    OMEGA_TOP = 0.12  # [rad/s] arc rate near the tipping point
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


TASK = FlipCarton()
