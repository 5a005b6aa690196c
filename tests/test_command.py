"""The action contract's executor: the interpolated reference against its defining identities."""

import numpy as np
import pytest

from stages.sim.clocks import camera_tick, last_camera_tick, ticks_per_period
from stages.sim.command import CommandInterpolator

N, DT = 50, 0.001  # 20 Hz commands on 1 ms steps
T = N * DT


def _run(commands: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ref = CommandInterpolator(N, DT)
    ref.reset(q0)
    out = []
    for a in commands:
        ref.command(a)
        out += [tuple(np.array(x) for x in ref.next()) for _ in range(N)]
    q, qd, qdd = (np.array([o[i] for o in out]) for i in range(3))
    return q, qd, qdd


def test_each_command_is_reached_one_period_after_it_is_sent() -> None:
    rng = np.random.default_rng(0)
    commands = np.cumsum(rng.normal(0, 0.02, (12, 7)), axis=0)
    q, _, _ = _run(commands, np.zeros(7))
    np.testing.assert_allclose(q[N - 1 :: N], commands, atol=1e-12)  # the end of each period


def test_position_and_velocity_are_continuous_and_consistent() -> None:
    rng = np.random.default_rng(1)
    commands = np.cumsum(rng.normal(0, 0.02, (12, 7)), axis=0)
    q, qd, qdd = _run(commands, np.zeros(7))
    # velocity is the derivative of position, acceleration that of velocity (central differences
    # inside each period: the acceleration may jump where a command arrives)
    inner = np.ones(len(q) - 2, bool)
    inner[N - 2 :: N] = inner[N - 1 :: N] = False
    # a cubic's central difference is exact once its constant jerk is accounted for
    jerk = (qdd[2:] - qdd[:-2]) / (2 * DT)
    central = (q[2:] - q[:-2]) / (2 * DT) - DT**2 / 6 * jerk
    np.testing.assert_allclose(central[inner], qd[1:-1][inner], atol=1e-9)
    np.testing.assert_allclose(((qd[2:] - qd[:-2]) / (2 * DT))[inner], qdd[1:-1][inner], atol=1e-6)
    # no velocity jump at a command: across one, the velocity changes by no more than between
    # two samples inside a period (a linear interpolation of the commands jumps by ~0.4 rad/s)
    steps = np.abs(np.diff(qd, axis=0)).max(axis=1)  # (n - 1,)
    at_command = np.zeros(len(steps), bool)
    at_command[N - 1 :: N] = True
    assert steps[at_command].max() < 2 * steps[~at_command].max() < 0.5
    # the velocity on arriving at a_k is the commands' own rate (a_k − a_{k−1}) / T
    rates = np.diff(np.vstack([np.zeros(7), commands]), axis=0) / T
    np.testing.assert_allclose(qd[N - 1 :: N], rates, atol=1e-9)


def test_a_constant_rate_ramp_is_followed_exactly() -> None:
    v = np.linspace(-0.3, 0.3, 7)  # [rad/s]
    commands = np.array([v * T * k for k in range(10)])  # a_k = the leader at t_k
    q, qd, qdd = _run(commands, np.zeros(7))
    t = DT * np.arange(1, len(q) + 1)
    # one period in, the reference moves at the commands' rate along their line, one period late
    steady = slice(2 * N, None)
    np.testing.assert_allclose(q[steady], np.outer(t[steady] - T, v), atol=1e-12)
    np.testing.assert_allclose(qd[steady], np.broadcast_to(v, qd[steady].shape), atol=1e-9)
    np.testing.assert_allclose(qdd[steady], 0.0, atol=1e-7)


def test_without_a_new_command_the_reference_holds_at_rest() -> None:
    ref = CommandInterpolator(N, DT)
    ref.reset(np.zeros(7))
    ref.command(np.full(7, 0.01))
    for _ in range(N):
        ref.next()
    q, qd, qdd = ref.next()  # one step past the period, no command
    np.testing.assert_array_equal(q, np.full(7, 0.01))
    assert not qd.any() and not qdd.any()


def test_ticks_per_period_and_camera_clock() -> None:
    assert ticks_per_period(20.0, 0.001) == 50 and ticks_per_period(20.0, 0.002) == 25
    with pytest.raises(ValueError, match="whole number"):
        ticks_per_period(30.0, 0.001)
    # cameras at 30 Hz on 1 ms steps: frames at the first step at or after j/30 s
    assert [camera_tick(j, 30.0, 0.001) for j in range(5)] == [0, 34, 67, 100, 134]
    assert last_camera_tick(50, 30.0, 0.001) == 34
    assert last_camera_tick(100, 30.0, 0.001) == 100 and last_camera_tick(99, 30.0, 0.001) == 67
    for tick in range(0, 2000, 7):
        c = last_camera_tick(tick, 30.0, 0.001)
        assert c <= tick < c + 34
