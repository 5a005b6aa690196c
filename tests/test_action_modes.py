"""Action modes: relative chunks are the absolute ones minus the last command before the
observation (a_{k-1}; the joints at the reset for k = 0), and the executor adds them back."""

import numpy as np
import pytest

from stages.common.errors import BadInput
from stages.policy.dataset import Demos, chunk_actions, demo_stats, previous_commands, to_absolute


def _demos() -> Demos:
    rng = np.random.default_rng(0)
    n = 10  # two demos: samples 0..5 and 6..9
    actions = rng.normal(size=(n, 8)).astype(np.float32)
    joint_pos = rng.normal(size=(n, 7)).astype(np.float32)
    anchor = np.concatenate([previous_commands(actions[:6], joint_pos[:6]),
                             previous_commands(actions[6:], joint_pos[6:])])
    return Demos(images={}, proprio=rng.normal(size=(n, 7)).astype(np.float32),
                 actions=actions, demo_end=np.array([6] * 6 + [10] * 4),
                 instruction=np.zeros(n, np.int64), instructions=("x",), joint_pos=joint_pos,
                 anchor=anchor)


def test_the_anchor_is_the_previous_command_and_the_reset_pose_at_a_demo_start() -> None:
    demos = _demos()
    np.testing.assert_array_equal(demos.anchor[0], demos.joint_pos[0])
    np.testing.assert_array_equal(demos.anchor[6], demos.joint_pos[6])  # the second demo's start
    np.testing.assert_array_equal(demos.anchor[3], demos.actions[2, :7])
    np.testing.assert_array_equal(demos.anchor[9], demos.actions[8, :7])


def test_relative_is_absolute_minus_the_last_command() -> None:
    demos = _demos()
    idx = np.array([0, 4, 8])
    absolute, mask = chunk_actions(demos, idx, 4, "absolute")
    relative, mask_r = chunk_actions(demos, idx, 4, "relative")
    assert np.array_equal(mask, mask_r)
    assert mask.tolist() == [[True] * 4, [True, True, False, False], [True, True, False, False]]
    assert np.allclose(relative[..., :7], absolute[..., :7] - demos.anchor[idx][:, None])
    assert np.array_equal(relative[..., 7], absolute[..., 7])  # the gripper stays absolute
    assert np.array_equal(absolute[1, 2:], np.repeat(demos.actions[5][None], 2, axis=0))
    assert np.array_equal(demos.actions, _demos().actions)  # the demos are not altered
    # the executor's inverse: adding the last command sent gives the commands back
    for b, k in enumerate(idx):
        np.testing.assert_allclose(to_absolute(relative[b], "relative", demos.anchor[k]),
                                   absolute[b], atol=1e-6)
    np.testing.assert_array_equal(to_absolute(absolute[0], "absolute", None), absolute[0])


def test_relative_statistics_run_over_the_real_chunk_entries() -> None:
    demos = _demos()
    stats = demo_stats(demos, horizon=3, mode="relative")["actions"]
    entries = [demos.actions[t + k, :7] - demos.anchor[t]
               for t in range(10) for k in range(3) if t + k < demos.demo_end[t]]
    assert np.allclose(stats["mean"][:7], np.mean(entries, axis=0), atol=1e-6)
    assert np.allclose(stats["std"][:7], np.std(entries, axis=0), atol=1e-6)
    assert np.allclose(demo_stats(demos)["actions"]["mean"], demos.actions.mean(0))


def test_an_unknown_mode_names_the_known_ones() -> None:
    with pytest.raises(BadInput, match="known absolute, relative"):
        chunk_actions(_demos(), np.array([0]), 2, "delta")
    with pytest.raises(ValueError, match="known absolute, relative"):
        to_absolute(np.zeros((2, 8)), "delta", None)
    with pytest.raises(ValueError, match="last command"):
        to_absolute(np.zeros((2, 8)), "relative", None)


def test_measured_is_absolute_minus_the_measured_joints_and_back() -> None:
    demos = _demos()
    idx = np.array([0, 4, 8])
    absolute, _ = chunk_actions(demos, idx, 4, "absolute")
    measured, _ = chunk_actions(demos, idx, 4, "measured")
    assert np.allclose(measured[..., :7], absolute[..., :7] - demos.joint_pos[idx][:, None])
    assert np.array_equal(measured[..., 7], absolute[..., 7])
    for b, k in enumerate(idx):
        np.testing.assert_allclose(to_absolute(measured[b], "measured", None, demos.joint_pos[k]),
                                   absolute[b], atol=1e-6)
    with pytest.raises(ValueError, match="measured joint positions"):
        to_absolute(measured[0], "measured", demos.anchor[0])


def _arm_demos() -> Demos:
    """One demo of 12 commands moving smoothly from the Panda's home pose, the measured joints
    lagging the commands a little (an impedance-controlled follower)."""
    from stages.sim.robot import HOME_Q

    t = np.linspace(0, 1, 12)[:, None]
    actions = np.hstack([HOME_Q + 0.2 * np.sin(3 * t + np.arange(7)), 0.04 * t]).astype(np.float32)
    joint_pos = np.vstack([HOME_Q, actions[:-1, :7] - 0.003]).astype(np.float32)
    return Demos(images={}, proprio=joint_pos, actions=actions, demo_end=np.full(12, 12),
                 instruction=np.zeros(12, np.int64), instructions=("x",), joint_pos=joint_pos,
                 anchor=previous_commands(actions, joint_pos))


def test_rotation_vectors_are_pinocchios_log_and_exp() -> None:
    import pinocchio as pin

    from stages.policy.actions import matrix_from_rotvec, rotvec_from_matrix

    rng = np.random.default_rng(1)
    w = np.vstack([rng.normal(size=(20, 3)) * 0.8, [[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0]]])
    R = matrix_from_rotvec(w)
    for wi, Ri in zip(w, R):
        np.testing.assert_allclose(Ri, pin.exp3(wi), atol=1e-12)
        np.testing.assert_allclose(rotvec_from_matrix(Ri), pin.log3(Ri), atol=1e-9)
    np.testing.assert_allclose(rotvec_from_matrix(R), w, atol=1e-9)  # batched


def test_ee_labels_are_the_command_poses_in_the_measured_tool_frame_and_ik_gives_them_back():
    from stages.policy.actions import action_dim, kinematics, matrix_from_rotvec
    from stages.policy.dataset import with_tool_poses

    demos = with_tool_poses(_arm_demos())
    idx = np.array([0, 5])
    labels, mask = chunk_actions(demos, idx, 6, "ee")
    assert labels.shape == (2, 6, action_dim("ee")) == (2, 6, 7) and mask.all()
    kin = kinematics()
    for b, k in enumerate(idx):
        p_t, R_t = kin.tcp(np.r_[demos.joint_pos[k], 0, 0])
        for i in range(6):  # the label is tcp_k^-1 . tcp(a_{k+i})
            p_c, R_c = kin.tcp(np.r_[demos.actions[k + i, :7], 0, 0])
            np.testing.assert_allclose(labels[b, i, :3], R_t.T @ (p_c - p_t), atol=1e-6)
            np.testing.assert_allclose(matrix_from_rotvec(labels[b, i, 3:6]), R_t.T @ R_c,
                                       atol=1e-6)
        assert np.array_equal(labels[b, :, 6], demos.actions[k : k + 6, 7])  # the finger
        # the executor's inverse: IK from the last command reaches every pose (< 0.01 mm)
        commands = to_absolute(labels[b], "ee", demos.anchor[k], demos.joint_pos[k])
        assert commands.shape == (6, 8)
        for i in range(6):
            p, R = kin.tcp(np.r_[commands[i, :7], 0, 0])
            p_c, R_c = kin.tcp(np.r_[demos.actions[k + i, :7], 0, 0])
            assert np.linalg.norm(p - p_c) < 1e-5 and np.abs(R - R_c).max() < 1e-4
    with pytest.raises(ValueError, match="tool poses"):
        chunk_actions(_arm_demos(), idx, 6, "ee")


def test_per_offset_statistics_are_per_chunk_step() -> None:
    demos = _demos()
    stats = demo_stats(demos, horizon=3, mode="relative", norm="per_offset")["actions"]
    assert stats["mean"].shape == stats["std"].shape == (3, 8)
    for i in range(3):
        entries = [demos.actions[t + i] - np.r_[demos.anchor[t], 0.0]
                   for t in range(10) if t + i < demos.demo_end[t]]
        np.testing.assert_allclose(stats["mean"][i], np.mean(entries, axis=0), atol=1e-6)
        np.testing.assert_allclose(stats["std"][i], np.std(entries, axis=0), atol=1e-6)
