"""Action modes: relative chunks are the absolute ones minus the measured joint positions."""

import numpy as np
import pytest

from stages.errors import BadInput
from stages.policy.dataset import Demos, chunk_actions, demo_stats


def _demos() -> Demos:
    rng = np.random.default_rng(0)
    n = 10  # two demos: samples 0..5 and 6..9
    return Demos(images={}, proprio=rng.normal(size=(n, 7)).astype(np.float32),
                 actions=rng.normal(size=(n, 8)).astype(np.float32),
                 demo_end=np.array([6] * 6 + [10] * 4), instruction=np.zeros(n, np.int64),
                 instructions=("x",), joint_pos=rng.normal(size=(n, 7)).astype(np.float32))


def test_relative_is_absolute_minus_the_joint_positions_at_the_observation() -> None:
    demos = _demos()
    idx = np.array([0, 4, 8])
    absolute, mask = chunk_actions(demos, idx, 4, "absolute")
    relative, mask_r = chunk_actions(demos, idx, 4, "relative")
    assert np.array_equal(mask, mask_r)
    assert mask.tolist() == [[True] * 4, [True, True, False, False], [True, True, False, False]]
    assert np.allclose(relative[..., :7], absolute[..., :7] - demos.joint_pos[idx][:, None])
    assert np.array_equal(relative[..., 7], absolute[..., 7])  # the gripper stays absolute
    assert np.array_equal(absolute[1, 2:], np.repeat(demos.actions[5][None], 2, axis=0))
    assert np.array_equal(demos.actions, _demos().actions)  # the demos are not altered


def test_relative_statistics_run_over_the_real_chunk_entries() -> None:
    demos = _demos()
    stats = demo_stats(demos, horizon=3, mode="relative")["actions"]
    entries = [demos.actions[t + k, :7] - demos.joint_pos[t]
               for t in range(10) for k in range(3) if t + k < demos.demo_end[t]]
    assert np.allclose(stats["mean"][:7], np.mean(entries, axis=0), atol=1e-6)
    assert np.allclose(stats["std"][:7], np.std(entries, axis=0), atol=1e-6)
    assert np.allclose(demo_stats(demos)["actions"]["mean"], demos.actions.mean(0))


def test_an_unknown_mode_names_the_known_ones() -> None:
    with pytest.raises(BadInput, match="known absolute, relative"):
        chunk_actions(_demos(), np.array([0]), 2, "delta")
