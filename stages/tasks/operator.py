"""The scripted operator's skeleton: phases, the felt-force filter, moves, the spiral search.

A scripted operator is a person at the leader arm (:class:`stages.sim.teleop.Operator`): each
operator tick it feels the force fed back through a hand's ~50 ms low-pass (:meth:`feel`),
decides by feel and by eye which phase it is in, and says where the leader's tcp goes. Moves
are minimum-jerk shares of a phase's duration (:meth:`share`); rates become steps per tick by
:func:`per_tick` (or times ``DT_S``).
"""

from __future__ import annotations

import numpy as np

from stages.sim.clocks import OPERATOR_RATE_HZ
from stages.sim.kinematics import min_jerk
from stages.sim.teleop import OperatorCommand, OperatorView

DT_S = 1.0 / OPERATOR_RATE_HZ  # [s] one operator tick


def per_tick(rate: float) -> float:
    """A rate [unit/s] as the step of one operator tick [unit]."""
    return rate / OPERATOR_RATE_HZ


def clipped_normal(rng: np.random.Generator, sigma, clip: float, size=None):
    """A seeded perception error: N(0, sigma) clipped to +- ``clip``."""
    return np.clip(rng.normal(0.0, sigma, size), -clip, clip)


class ScriptedOperator:
    """What every scripted operator has: a phase and its start time, a felt force, and the
    start ``tcp_start`` (the follower's tcp at the reset [m] (3,), where the first move starts)."""

    def __init__(self, tcp_start: np.ndarray, rng: np.random.Generator):
        self.rng = rng
        self.start = np.asarray(tcp_start, dtype=float)
        self.phase, self.t_phase = "approach", 0.0
        self.felt = np.zeros(3)  # [N] the felt force, low-passed, world frame

    @property
    def fz(self) -> float:
        """[N] the felt upward force, low-passed."""
        return float(self.felt[2])

    def feel(self, view: OperatorView) -> np.ndarray:
        """Low-pass what the hand feels (~50 ms lag at 100 Hz); the filtered force (3,)."""
        self.felt = 0.8 * self.felt + 0.2 * np.asarray(view.felt_force)
        return self.felt

    def goto(self, phase: str, t: float) -> None:
        """Enter ``phase`` at time ``t`` [s]."""
        self.phase, self.t_phase = phase, t

    def share(self, t: float, duration_s: float, delay_s: float = 0.0) -> float:
        """The minimum-jerk share of a move of ``duration_s`` from ``delay_s`` into the phase."""
        return min_jerk((t - self.t_phase - delay_s) / duration_s)

    def from_start(self, goal: np.ndarray, s: float) -> np.ndarray:
        """The point a share ``s`` of the way from the start to ``goal``."""
        return (1 - s) * self.start + s * goal

    def command(self, W_p: np.ndarray, W_R: np.ndarray, finger_m: float,
                done: bool = False) -> OperatorCommand:
        """The intent, labelled with the current phase."""
        return OperatorCommand(W_p, W_R, finger_m, done=done, phase=self.phase)


class Spiral:
    """An Archimedean spiral about a centre, walked at ``speed_mps`` along the path; radial step
    ``pitch_m`` a turn, the angular rate computed at ``min_radius_m`` or more."""

    def __init__(self, pitch_m: float, speed_mps: float, min_radius_m: float):
        self.pitch_m, self.speed_mps, self.min_radius_m = pitch_m, speed_mps, min_radius_m
        self.theta = 0.0  # [rad]

    @property
    def radius(self) -> float:
        return self.pitch_m * self.theta / (2 * np.pi)

    def step(self, centre: np.ndarray) -> np.ndarray:
        """One operator tick further along; the point (2,) about ``centre`` (2,)."""
        self.theta += per_tick(self.speed_mps) / max(self.radius, self.min_radius_m)
        return centre + self.radius * np.array([np.cos(self.theta), np.sin(self.theta)])
