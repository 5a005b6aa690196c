"""The external-torque observer against physics: rest, and MuJoCo's own contact forces."""

import numpy as np

from stages.sim import robot, scene
from stages.sim.checks import press_on_the_table
from stages.sim.follower import Follower


def test_at_rest_tau_plus_tau_ext_is_gravity():
    """Hold a pose in free space: tau_ext ~ 0 and tau = g(q)."""
    import pinocchio as pin

    follower = Follower(scene.build_model(None), None)
    follower.reset(robot.HOME_Q, 0.02)
    for _ in range(500):
        follower.step(robot.HOME_Q, np.zeros(7), np.zeros(7), 0.02)
    g = pin.computeGeneralizedGravity(follower.pin_model, follower.pin_model.createData(),
                                      follower.q)[:7]
    np.testing.assert_allclose(follower.tau + follower.tau_ext, g, atol=0.05)
    assert np.abs(follower.tau_ext).max() < 0.05


def test_press_on_the_table_matches_mujoco_contact_forces():
    press = press_on_the_table()
    assert np.linalg.norm(press.truth) > 5.0  # it really presses
    assert press.rel_error < 0.05, (press.rel_error, press.tau_ext, press.truth)
