"""The template every task fills in: a scene, a seeded reset, a success check, an operator.

:meth:`Task.reset` does what every task does, in one order (an episode's random draws depend on
it): place the objects (:meth:`Task.place`, returning the episode's typed state), jitter the
look (lights, the table, :meth:`Task.tint`), start the arm at the IK solution of a seeded tcp
pose (:meth:`Task.start_tcp`). :meth:`Task.on_tick` samples the contact force of
``force_geoms`` (or :meth:`Task.contact_force`) every ``force_every`` ticks and keeps its peak.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from stages.sim import scene
from stages.sim.clocks import TIMESTEP_S
from stages.sim.contact import geom_contact_force
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN
from stages.sim.robot import HOME_Q, NQ_ARM, Payload
from stages.sim.teleop import Operator


@dataclass
class EpisodeState:
    """What a task remembers of one episode (``env.state``): its object's seeded pose, and
    what else a task adds."""

    pos: np.ndarray  # [m] where the object (its frame) was placed
    yaw: float  # [rad] about world z


S = TypeVar("S", bound=EpisodeState)


@dataclass
class Task(ABC, Generic[S]):
    """A contact-rich task. Subclasses set the fields and implement the abstract methods; ``S``
    is the type of its episode state (``env.state``, what :meth:`place` returns)."""

    name: str = ""
    instruction: str = ""
    variants: tuple[str, ...] = ("nominal",)
    trials: dict[str, int] = field(default_factory=lambda: {"nominal": 20})
    payload: Payload | None = None
    max_duration_s: float = 15.0
    torque_reveals: str = ""
    feedback_gain: float = 1.0  # [-] share of the follower's tau_ext replayed on the leader
    timestep_s: float = TIMESTEP_S  # [s] the physics step (one that differs: set in add_objects)
    object_body: str = ""  # the body whose pose is the privileged observation (object_pose)
    finger_m: float = 0.0  # [m] finger opening per side at the start (holding the tool)
    start_x_m: tuple[float, float] = (0.38, 0.46)  # [m] range of the start tcp's x
    start_y_m: tuple[float, float] = (-0.05, 0.05)  # [m] range of the start tcp's y
    start_z_m: float = 0.22  # [m] the start tcp's height
    force_every: int = 10  # [ticks] how often on_tick samples the contact force
    force_geoms: tuple[str, ...] = ()  # the geoms whose summed contact force is sampled
    force_cap_n: float = 0.0  # [N] the peak contact force success allows (0: no cap)

    @abstractmethod
    def add_objects(self, spec, variant: str) -> None:
        """Add the task's bodies to the scene ``MjSpec``."""

    def add_tool(self, robot_spec, variant: str) -> None:
        """Add non-rigid tool parts to the robot's ``panda_hand_tcp`` body (default: none)."""

    @abstractmethod
    def place(self, env: Env, rng: np.random.Generator) -> S:
        """Put the task's objects at seeded poses in ``env``; the episode's state."""

    def tint(self, env: Env, state: S, rng: np.random.Generator) -> None:
        """Seeded colours of the task's own objects (default: none)."""

    def start_tcp(self, env: Env, state: S, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The arm's seeded start pose (W_p_tcp, W_R_tcp): in the ``start_*`` ranges, tool down."""
        x, y = rng.uniform(*self.start_x_m), rng.uniform(*self.start_y_m)
        return np.array([x, y, self.start_z_m]), GRIPPER_DOWN

    def reset(self, env: Env, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """Randomise the scene, set ``env.state``; the arm's start (q (7,), finger [m])."""
        state = env.state = self.place(env, rng)
        scene.jitter_lights(env.model, rng)
        scene.jitter_material(env.model, "table", rng)
        self.tint(env, state, rng)
        W_p, W_R = self.start_tcp(env, state, rng)
        finger = self.finger_m
        q = env.kinematics.solve(np.r_[HOME_Q, finger, finger], W_p, W_R, iters=200)
        return q[:NQ_ARM], finger

    def contact_force(self, env: Env) -> float:
        """The contact force on the robot that ``on_tick`` samples [N] (ground truth)."""
        model, data = env.model, env.data
        force = sum(geom_contact_force(model, data, model.geom(name).id)
                    for name in self.force_geoms)
        return float(np.linalg.norm(force))

    def on_tick(self, env: Env) -> None:
        """After every physics step: the peak contact force, every ``force_every`` ticks."""
        if env.ticks % self.force_every == 0:
            force = self.contact_force(env)
            env.peak_force_n = max(env.peak_force_n, force)
            self.on_force(env, force)

    def on_force(self, env: Env, force: float) -> None:
        """What the task does with each sampled force (default: nothing)."""

    @abstractmethod
    def success(self, env: Env) -> bool:
        """The task's own success check on the simulation state."""

    @abstractmethod
    def metrics(self, env: Env) -> dict[str, float]:
        """Task quantities for the trial record (the env adds the time and the peak force)."""

    def object_pose(self, env: Env) -> tuple[np.ndarray, np.ndarray]:
        """(W_p [m] (3,), W_R (3, 3)) of the object the task acts on, from the simulation
        state: the privileged observation (an upper bound on perception)."""
        body = env.model.body(self.object_body).id
        return env.data.xpos[body].copy(), env.data.xmat[body].reshape(3, 3).copy()

    @abstractmethod
    def make_operator(self, env: Env, rng: np.random.Generator) -> Operator:
        """A scripted teleop operator for the episode just reset."""
