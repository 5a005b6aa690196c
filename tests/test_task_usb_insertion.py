"""USB insertion: builds and steps for every variant; success true when seated, false when idle;
the plug resting on the face 1 mm off the slot and the plug in the slot differ plainly in tau_ext."""

import numpy as np
import pytest

from stages import seeds
from stages.contact import geom_contact_force
from stages.env import Env
from stages.kinematics import GRIPPER_DOWN, felt_force, rot_z
from stages.tasks import get_task
from stages.tasks.usb_insertion import FINGER_M, SOCKET_TOP_M, TIP_M
from stages.teleop import run_episode

TASK = get_task("usb_insertion")


@pytest.mark.parametrize("variant", TASK.variants)
def test_build_reset_step_no_nan(variant):
    env = Env(TASK, variant, camera_size=32)
    obs = env.reset(0)
    action = np.r_[obs["robot0_joint_pos"], obs["robot0_gripper_qpos"][0]]
    for _ in range(5):
        obs = env.step(action, 0.05)
    for key, value in obs.items():
        assert np.all(np.isfinite(value)), key
    assert obs["agentview_image"].std() > 0
    assert env.state["socket_top"] == SOCKET_TOP_M[variant]
    env.close()


def test_success_true_when_seated_false_when_idle():
    env = Env(TASK, render=False)
    env.reset(1, split="train")
    assert not env.success()
    operator = TASK.make_operator(env, seeds.rng("train", 1, seeds.OPERATOR))
    streams = run_episode(env, operator, record=False)
    assert env.success(), env.metrics()
    assert env.metrics()["depth_m"] >= 0.011
    phases = [p for _, p in streams.phases]
    assert phases[0] == "approach" and "insert" in phases and "seated" in phases
    # a clear failure: the same scene, the arm left where it starts
    env.reset(1, split="train")
    obs = env.observe()
    env.step(np.r_[obs["robot0_joint_pos"], FINGER_M], 1.0)
    assert not env.success()


def _press(env, offset_socket_xy):
    """Command the tip 3 mm below the face at an offset from the slot centre (socket frame)."""
    top, pos, yaw = env.state["socket_top"], env.state["socket_pos"], env.state["socket_yaw"]
    xy = pos[:2] + (rot_z(yaw) @ np.r_[offset_socket_xy, 0.0])[:2]
    R = rot_z(yaw) @ GRIPPER_DOWN
    q0 = env.follower.q.copy()
    above = env.kinematics.solve(q0, np.r_[xy, top + TIP_M + 0.005], R, iters=200)[:7]
    pressed = env.kinematics.solve(q0, np.r_[xy, top + TIP_M - 0.003], R, iters=200)[:7]
    env.step(np.r_[above, FINGER_M], 1.5)
    env.step(np.r_[pressed, FINGER_M], 0.5)
    env.step(np.r_[pressed, FINGER_M], 0.5)
    return felt_force(env.kinematics.jacobian(env.follower.q), env.follower.tau_ext)[:3]


def test_face_contact_1mm_off_the_slot_is_plain_in_tau_ext():
    env = Env(TASK, render=False)
    env.reset(0)
    on_face = _press(env, [0.001, 0.0])  # 1 mm off along the wide face: the shell rests on it
    truth = sum(geom_contact_force(env.model, env.data, env.model.geom(name).id)
                for name in ("robot/usb_plug", "robot/usb_housing"))
    depth_on_face = TASK.metrics(env)["depth_m"]
    env.reset(0)
    in_slot = _press(env, [0.0, 0.0])  # on the slot: the shell slides in, nothing pushes back
    assert depth_on_face < 0.0005 and TASK.metrics(env)["depth_m"] > 0.002
    assert on_face[2] > 3.0, on_face  # the face pushes the plug up
    assert abs(on_face[2] - truth[2]) < 0.15 * abs(truth[2]), (on_face, truth)
    assert abs(in_slot[2]) < 0.5, in_slot
