"""The action contract: what an action is, and how the follower executes it.

One contract for teleoperation (``craft collect``), labels (``craft convert``), chunks
(:mod:`stages.policy.dataset`: ``chunk_actions`` cuts them, ``to_absolute`` re-anchors them)
and execution (``craft eval``); the clocks are :mod:`stages.sim.clocks`::

    policy clock   t_k = k·T, T = 1 / rate_hz (20 Hz: 50 ms), k = 0, 1, ... from the reset
    observation    o_k = the state at t_k: joint signals at t_k exactly, each camera's latest
                   frame at or before t_k (cameras on their own 30 Hz clock from t = 0)
    action         a_k = (q_d (7) [rad], finger opening (1) [m]), the command sent to the
                   follower at t_k, right after o_k is read. In teleoperation a_k is the leader's
                   joint positions at t_k and the operator's finger command in force at t_k.
    execution      over [t_k, t_{k+1}] the follower's 1 kHz reference moves from a_{k-1} to a_k
                   (:class:`CommandInterpolator`): it *reaches* a_k at t_{k+1}. The finger
                   target is a_k[7] from t_k on.
    chunk          predicted at tick k: (a_k, ..., a_{k+H-1}); ``absolute`` entries as above,
                   ``relative`` entries a_{k+i} − a_{k-1} (the joints; the finger stays absolute),
                   re-anchored at execution on the last command actually sent (a_{-1} = the
                   joint positions at the reset).

Teleoperation and evaluation drive the follower through this one interpolator at the same
rate, so replaying a demonstration's actions reproduces its joint torque.
"""

from __future__ import annotations

import numpy as np


def hermite_weights(n: int) -> np.ndarray:
    """Weights (3, n, 4) of a cubic Hermite segment sampled at the ends of ``n`` equal ticks.

    Row r of ``W[d]`` times ``[p0, T·v0, p1, T·v1]`` is the segment's d-th time derivative at
    s = (r + 1) / n, in units of T^-d (d = 0 position, 1 velocity, 2 acceleration).
    """
    s = np.arange(1, n + 1, dtype=np.float64)[:, None] / n  # (n, 1)
    s2, s3 = s * s, s * s * s
    pos = np.hstack([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2])
    vel = np.hstack([6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s])
    acc = np.hstack([12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2])
    return np.stack([pos, vel, acc])


class CommandInterpolator:
    """The follower's reference (q_r, q̇_r, q̈_r) at every physics tick, from commands at t_k.

    Segment k (from t_k to t_{k+1}) is the cubic Hermite curve from (a_{k-1}, v_k) to
    (a_k, v_{k+1}) with ``v_{k+1} = (a_k − a_{k-1}) / T``: position and velocity are continuous,
    the velocity at each command is the commands' own (backward) rate, a constant-rate ramp is
    followed exactly, and the whole reference is a function of the last three commands — a
    policy and the teleoperated leader that send the same commands get the same reference.
    Past the end of a segment without a new command the reference holds a_k at rest.

    ticks_per_period: physics ticks in T; dt_s: the physics step [s].
    """

    def __init__(self, ticks_per_period: int, dt_s: float):
        if ticks_per_period < 1:
            raise ValueError(f"ticks_per_period must be >= 1, got {ticks_per_period}")
        self.n, self.dt_s = int(ticks_per_period), float(dt_s)
        self.period_s = self.n * self.dt_s
        self._weights = hermite_weights(self.n)  # (3, n, 4)
        self._segment = np.zeros((3, self.n, 0))  # (3, n, 7): position, velocity, acceleration
        self._i = 0  # ticks taken in the current segment
        self.target = np.zeros(0)  # a_k: the last command [rad]
        self._rate = np.zeros(0)  # v_{k+1} = (a_k − a_{k-1}) / T [rad/s]

    def reset(self, q: np.ndarray) -> None:
        """At rest at ``q`` (7,): a_{-1} = a_{-2} = q."""
        q = np.asarray(q, dtype=np.float64).copy()
        self.target, self._rate = q, np.zeros_like(q)
        self._segment = np.zeros((3, self.n, len(q)))
        self._segment[0] = q
        self._i = self.n  # no segment in progress: hold

    def command(self, q_target: np.ndarray) -> None:
        """Send a_k (7,) at t_k: the segment toward it starts now and ends at t_{k+1}."""
        q1 = np.asarray(q_target, dtype=np.float64)
        if q1.shape != self.target.shape:
            raise ValueError(f"command of shape {q1.shape}, expected {self.target.shape}")
        q0, v0 = self.target, self._rate
        v1 = (q1 - q0) / self.period_s
        T = self.period_s
        knots = np.stack([q0, T * v0, q1, T * v1])  # (4, 7)
        self._segment = self._weights @ knots  # (3, n, 7)
        self._segment[1] /= T
        self._segment[2] /= T * T
        self.target, self._rate, self._i = q1.copy(), v1, 0

    def next(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The reference at the end of the next tick: (q_r, q̇_r, q̈_r), each (7,)."""
        if self._i >= self.n:
            zero = np.zeros_like(self.target)
            if self._i == self.n:  # the segment ran out without a new command: hold, at rest
                self._rate = zero
                self._i += 1
            return self.target, zero, zero
        i = self._i
        self._i += 1
        return self._segment[0, i], self._segment[1, i], self._segment[2, i]
