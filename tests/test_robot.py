"""One URDF, two models: Pinocchio and MuJoCo must agree on the rigid-body dynamics."""

import numpy as np
import pytest

from stages.sim import robot, scene
from stages.sim.checks import model_agreement
from stages.sim.follower import Follower

PAYLOAD = robot.Payload("shaft", (0.01, 0.01, 0.05), 0.03, 0.05)


@pytest.mark.parametrize("payload", [None, PAYLOAD], ids=["bare", "payload"])
def test_mass_matrix_and_gravity_agree(payload):
    M_mj, M_pin, g_mj, g_pin = model_agreement(payload, poses=5)
    np.testing.assert_allclose(M_mj, M_pin, atol=1e-10)
    np.testing.assert_allclose(g_mj, g_pin, atol=1e-9)


def test_effort_limits_come_from_the_urdf():
    np.testing.assert_array_equal(robot.effort_limits(), [87, 87, 87, 87, 12, 12, 12])
    model = scene.build_model(None)
    follower = Follower(model, None)
    np.testing.assert_array_equal(model.actuator_ctrlrange[follower.motor_idx, 1],
                                  robot.effort_limits())


def test_tcp_frame_agrees_between_models():
    model = scene.build_model(PAYLOAD)
    follower = Follower(model, PAYLOAD)
    follower.reset(robot.HOME_Q, 0.01)
    from stages.sim.kinematics import Kinematics

    p, R = Kinematics(follower.pin_model).tcp(follower.q)
    np.testing.assert_allclose(follower.tcp_pos, p, atol=1e-12)
    np.testing.assert_allclose(follower.tcp_rot, R, atol=1e-12)
