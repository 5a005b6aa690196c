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
