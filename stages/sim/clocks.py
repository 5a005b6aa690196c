"""The rig's clocks: every rate of the simulated hardware, and the ticks they fall on; and the
cameras' default size.

Pure Python (no numpy), so that a stage's config can name its defaults without importing the
simulation. Physics and control run at ``1 / TIMESTEP_S`` (a task may set another step);
every other stream is sampled on the physics ticks nearest its own clock.
"""

from __future__ import annotations

import math

TIMESTEP_S = 0.001  # [s] the 1 kHz control and physics step
POLICY_RATE_HZ = 20.0  # [Hz] the default command (= policy) rate of the action contract
CAMERA_RATE_HZ = 30.0  # [Hz] both cameras, frames on their own clock from t = 0
CAMERA_SIZE_PX = 128  # [px] the rendered side of both cameras, by default
FOLLOWER_RATE_HZ = 500.0  # [Hz] the follower's joint state and torque in a raw episode
LEADER_RATE_HZ = 250.0  # [Hz] the leader's joints and the feedback torque in a raw episode
OPERATOR_RATE_HZ = 100.0  # [Hz] how often the scripted operator looks, feels and acts


def ticks_per_period(rate_hz: float, dt_s: float) -> int:
    """Physics ticks in one command period; ValueError unless 1/rate_hz is a whole number of
    ticks (the contract needs commands on tick boundaries)."""
    n = round(1.0 / (rate_hz * dt_s))
    if n < 1 or abs(n * dt_s * rate_hz - 1.0) > 1e-6:
        raise ValueError(f"a command period of 1/{rate_hz:g} s is not a whole number of "
                         f"{dt_s * 1e3:g} ms physics steps")
    return n


def every(rate_hz: float, dt_s: float) -> int:
    """Physics ticks between two samples of a stream at ``rate_hz`` (at least 1)."""
    return max(1, round(1.0 / (rate_hz * dt_s)))


def camera_tick(j: int, rate_hz: float, dt_s: float) -> int:
    """The physics tick of camera frame j: the first tick at or after j / rate_hz."""
    return math.ceil(j / (rate_hz * dt_s) - 1e-6)


def last_camera_tick(tick: int, rate_hz: float, dt_s: float) -> int:
    """The tick of the latest camera frame at or before ``tick``."""
    j = math.floor((tick + 1e-6) * rate_hz * dt_s)
    while camera_tick(j, rate_hz, dt_s) > tick:  # guard the float rounding of the product
        j -= 1
    return camera_tick(j, rate_hz, dt_s)
