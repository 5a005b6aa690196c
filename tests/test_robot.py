"""One URDF, two models: Pinocchio and MuJoCo must agree on the rigid-body dynamics."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from stages import robot, world
from stages.sim import Follower

PAYLOAD = robot.Payload("shaft", (0.01, 0.01, 0.05), 0.03, 0.05)


@pytest.mark.parametrize("payload", [None, PAYLOAD], ids=["bare", "payload"])
def test_mass_matrix_and_gravity_agree(payload):
    model = world.build_model(payload)
    follower = Follower(model, payload)
    pdata = follower.pin_model.createData()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.r_[robot.HOME_Q + rng.uniform(-0.4, 0.4, 7), rng.uniform(0, 0.04, 2)]
        follower.data.qpos[follower.qpos_idx] = q
        mujoco.mj_forward(model, follower.data)
        M_mj = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, follower.data, M_mj)
        M_mj = M_mj[np.ix_(follower.dof_idx, follower.dof_idx)]
        M_pin = pin.crba(follower.pin_model, pdata, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        g_pin = pin.computeGeneralizedGravity(follower.pin_model, pdata, q)
        np.testing.assert_allclose(M_mj, M_pin, atol=1e-10)
        np.testing.assert_allclose(follower.data.qfrc_bias[follower.dof_idx], g_pin, atol=1e-9)


def test_effort_limits_come_from_the_urdf():
    np.testing.assert_array_equal(robot.effort_limits(), [87, 87, 87, 87, 12, 12, 12])
    model = world.build_model(None)
    follower = Follower(model, None)
    np.testing.assert_array_equal(model.actuator_ctrlrange[follower.motor_idx, 1],
                                  robot.effort_limits())


def test_tcp_frame_agrees_between_models():
    model = world.build_model(PAYLOAD)
    follower = Follower(model, PAYLOAD)
    follower.reset(robot.HOME_Q, 0.01)
    from stages.kinematics import Kinematics

    p, R = Kinematics(follower.pin_model).tcp(follower.q)
    np.testing.assert_allclose(follower.tcp_pos, p, atol=1e-12)
    np.testing.assert_allclose(follower.tcp_rot, R, atol=1e-12)
