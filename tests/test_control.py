"""Impedance law by identities; the closed loop by tracking and by the torque limits."""

import numpy as np

from stages import robot, world
from stages.control import STIFFNESS, critical_damping, impedance_torque
from stages.sim import Follower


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
    """0.3 rad, 0.5 Hz on every joint; the command of time t is compared with q at t + dt."""
    follower = Follower(world.build_model(None), None)
    w, amp = 2 * np.pi * 0.5, 0.3
    dt = follower.model.opt.timestep
    follower.reset(robot.HOME_Q, 0.02)
    follower.data.qvel[follower.dof_idx[:7]] = amp * w  # start on the trajectory
    errors = []
    for k in range(2000):
        t = k * dt
        q_des = robot.HOME_Q + amp * np.sin(w * t)
        qd_des = amp * w * np.cos(w * t) * np.ones(7)
        qdd_des = -amp * w * w * np.sin(w * t) * np.ones(7)
        follower.step(q_des, qd_des, qdd_des, 0.02)
        errors.append(np.abs(follower.q[:7] - (robot.HOME_Q + amp * np.sin(w * (t + dt)))).max())
    assert max(errors) < 5e-4, max(errors)
    assert np.all(np.isfinite(follower.q))


def test_torques_are_clipped_at_the_urdf_limits():
    follower = Follower(world.build_model(None), None)
    follower.reset(robot.HOME_Q, 0.02)
    follower.step(robot.HOME_Q + 1.0, np.zeros(7), np.zeros(7), 0.02)  # a huge error
    limits = robot.effort_limits()
    assert np.all(np.abs(follower.tau) <= limits + 1e-9)
    assert np.any(np.isclose(np.abs(follower.tau), limits))
    assert np.all(STIFFNESS > 0)
