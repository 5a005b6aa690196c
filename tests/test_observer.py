"""The external-torque observer against physics: rest, and MuJoCo's own contact forces."""

import numpy as np

from stages import robot, world
from stages.contact import contact_joint_torque
from stages.kinematics import GRIPPER_DOWN, Kinematics
from stages.sim import Follower


def test_at_rest_tau_plus_tau_ext_is_gravity():
    """Hold a pose in free space: tau_ext ~ 0 and tau = g(q)."""
    import pinocchio as pin

    follower = Follower(world.build_model(None), None)
    follower.reset(robot.HOME_Q, 0.02)
    for _ in range(500):
        follower.step(robot.HOME_Q, np.zeros(7), np.zeros(7), 0.02)
    g = pin.computeGeneralizedGravity(follower.pin_model, follower.pin_model.createData(),
                                      follower.q)[:7]
    np.testing.assert_allclose(follower.tau + follower.tau_ext, g, atol=0.05)
    assert np.abs(follower.tau_ext).max() < 0.05


def test_press_on_the_table_matches_mujoco_contact_forces():
    follower = Follower(world.build_model(None), None)
    kin = Kinematics(follower.pin_model)
    q0 = np.r_[robot.HOME_Q, 0.02, 0.02]
    q_up = kin.solve(q0, np.array([0.5, 0.0, 0.03]), GRIPPER_DOWN, iters=200)[:7]
    q_down = kin.solve(q0, np.array([0.5, 0.0, -0.01]), GRIPPER_DOWN, iters=200)[:7]
    follower.reset(q_up, 0.02)
    for k in range(2500):
        s = min(1.0, k / 1000)
        follower.step((1 - s) * q_up + s * q_down, np.zeros(7), np.zeros(7), 0.02)
    truth = contact_joint_torque(follower.model, follower.data, follower.dof_idx[:7])
    assert np.linalg.norm(truth) > 5.0  # it really presses
    rel = np.linalg.norm(follower.tau_ext - truth) / np.linalg.norm(truth)
    assert rel < 0.05, (rel, follower.tau_ext, truth)
