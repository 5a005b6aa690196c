"""What a task is: a scene, seeded randomisation, a success check, a scripted teleop operator."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from stages.robot import Payload

if TYPE_CHECKING:
    from stages.env import Env


@dataclass
class OperatorView:
    """What the scripted operator perceives at one tick.

    leader_tcp_pos: W_p of the leader's tcp [m] (its own hand); felt_force: the force feedback
    at the leader's handle [N], world frame, (3,); follower_tcp_pos: W_p of the follower's tcp
    [m], what the person sees of the robot (operators add their own perception error);
    time_s: since the episode start [s].
    """

    time_s: float
    leader_tcp_pos: np.ndarray
    felt_force: np.ndarray
    follower_tcp_pos: np.ndarray


@dataclass
class OperatorCommand:
    """The operator's intent: a tcp pose for the leader, a finger opening, and 'done'."""

    W_p_tcp: np.ndarray
    W_R_tcp: np.ndarray
    finger_m: float
    done: bool = False
    phase: str = ""


class Operator(ABC):
    """A scripted person at the leader arm; reacts to what it sees and what it feels."""

    @abstractmethod
    def act(self, view: OperatorView) -> OperatorCommand: ...


@dataclass
class Task(ABC):
    """A contact-rich task. Subclasses set the class attributes and implement the methods."""

    name: str = ""
    instruction: str = ""
    variants: tuple[str, ...] = ("nominal",)
    trials: dict[str, int] = field(default_factory=lambda: {"nominal": 20})
    payload: Payload | None = None
    max_duration_s: float = 15.0
    torque_reveals: str = ""
    feedback_gain: float = 1.0  # [-] share of the follower's tau_ext replayed on the leader
    timestep_s: float = 0.001  # [s] the physics step (tasks that change it set it in add_objects)

    @abstractmethod
    def add_objects(self, spec, variant: str) -> None:
        """Add the task's bodies to the scene ``MjSpec``."""

    def add_tool(self, robot_spec, variant: str) -> None:
        """Add non-rigid tool parts to the robot's ``panda_hand_tcp`` body (default: none)."""

    @abstractmethod
    def reset(self, env: Env, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """Randomise the scene in ``env`` (poses, and the look: :mod:`stages.visuals`);
        return the arm's start (q (7,), finger opening [m])."""

    @abstractmethod
    def success(self, env: Env) -> bool:
        """The task's own success check on the simulation state."""

    @abstractmethod
    def metrics(self, env: Env) -> dict[str, float]:
        """Task quantities for the trial record (depths, forces, ...)."""

    @abstractmethod
    def object_pose(self, env: Env) -> tuple[np.ndarray, np.ndarray]:
        """(W_p [m] (3,), W_R (3, 3)) of the object the task acts on, from the simulation
        state: the privileged observation (an upper bound on what perception could give)."""

    @abstractmethod
    def make_operator(self, env: Env, rng: np.random.Generator) -> Operator:
        """A scripted teleop operator for the episode just reset."""

    def on_tick(self, env: Env) -> None:
        """Called after every 1 kHz step (e.g. to track peak forces)."""
