"""Impedance law by identities; the closed loop by tracking and by the torque limits."""

import numpy as np

from stages.sim import checks, robot, scene
from stages.sim.control import STIFFNESS, critical_damping, impedance_torque
from stages.sim.follower import Follower


def test_impedance_law_identities():
    rng = np.random.default_rng(1)
    rnea, q, qd, K, D = (rng.normal(size=7) for _ in range(5))
    # on target the law is inverse dynamics alone
    np.testing.assert_allclose(impedance_torque(rnea, q, qd, q, qd, K, D), rnea)
    # linear in the errors
    dq = rng.normal(size=7)
    tau = impedance_torque(rnea, q, qd, q + dq, qd, K, D)
    np.testing.assert_allclose(tau - rnea, K * dq)
    np.testing.assert_allclose(critical_damping(np.array([4.0]), np.array([1.0]), 1.0), [4.0])


def test_tracks_a_sine_within_half_a_milliradian():
    """0.3 rad, 0.5 Hz on every joint for 2 s; the command of time t is compared with q at t + dt."""
    err = checks.sine_tracking(2.0)
    assert np.isfinite(err) and err < 5e-4, err


def test_torques_are_clipped_at_the_urdf_limits():
    follower = Follower(scene.build_model(None), None)
    follower.reset(robot.HOME_Q, 0.02)
    follower.step(robot.HOME_Q + 1.0, np.zeros(7), np.zeros(7), 0.02)  # a huge error
    limits = robot.effort_limits()
    assert np.all(np.abs(follower.tau) <= limits + 1e-9)
    assert np.any(np.isclose(np.abs(follower.tau), limits))
    assert np.all(STIFFNESS > 0)
