"""Oracles through the real executor: the demonstrations' own chunks, a nearest-state imitator
and open-loop replay succeed on the demos' scenes in every action mode, and replay gives back
the recorded joint torque. The suite runs one fresh demo per rigid task (two for the shaft);
``benchmarks/oracles.py`` gives the figures over >= 20 seeds of every task."""


import numpy as np
import pytest

from stages import collect, convert
from stages.evaluate import oracles
from stages.policy.variants import ACTION_MODES
from stages.sim.env import Env
from stages.tasks import get_task

SEEDS = {"usb_insertion": 1, "shaft_in_hole": 2, "flip_carton": 1, "wipe_whiteboard": 1}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    cache: dict[str, list[oracles.Demo]] = {}

    def get(task: str) -> list[oracles.Demo]:
        if task not in cache:
            tmp = tmp_path_factory.mktemp(task)
            config = collect.CollectConfig(task=task, episodes=SEEDS[task], camera_size=16)
            collect.run(config, {}, tmp / "raw")
            dataset = convert.run(convert.ConvertConfig(image_size=8, valid_fraction=0.0),
                                  {"raw": tmp / "raw"}, tmp / "convert")
            cache[task] = oracles.read_demos(dataset)[1]
            assert len(cache[task]) == SEEDS[task]  # every scripted demo succeeded
        return cache[task]

    return get


@pytest.mark.parametrize("task", sorted(SEEDS))
def test_chunk_and_state_oracles_succeed_in_every_action_mode(task, demos):
    env = Env(get_task(task), render=False)
    oracle_set = oracles.ORACLES if task == "usb_insertion" else ("chunk", "state")
    scores = oracles.evaluate(env, demos(task), ACTION_MODES, oracle_set)
    for mode in ACTION_MODES:
        for oracle in oracle_set:
            assert scores[mode][oracle] == 1.0, (mode, oracle, scores[mode]["failed"])


def test_replay_reproduces_the_recorded_torque_contact_included(demos):
    task = "usb_insertion"  # contact the whole second half: face, slot, seating
    env = Env(get_task(task), render=False)
    demo = demos(task)[0]
    for mode in ACTION_MODES:
        result = oracles.run_oracle(env, demo, "replay", mode)
        assert result.success
        rms, ticks = oracles.torque_rms(result, demo)
        assert ticks == len(demo.torque) - 1
        # ee: each pose back through the IK (the null space may settle elsewhere)
        assert rms.max() <= (0.5 if mode == "ee" else 0.2), (mode, rms)
        if mode == "absolute":  # the very commands teleoperation sent: bit-identical physics
            assert rms.max() == 0.0
    # the torque does carry contact: its per-tick changes are far above free motion's
    assert np.abs(np.diff(demo.torque, axis=0)).max() > 0.5


def test_demo_chunks_are_the_training_labels_and_hold_past_the_end(demos):
    from stages.policy.dataset import chunk_actions, with_tool_poses

    d = demos("shaft_in_hole")[0].as_demos()
    n = len(d)
    d = with_tool_poses(d)
    for mode in ACTION_MODES:
        labels, _ = chunk_actions(d, np.array([0, n // 2]), 16, mode)
        np.testing.assert_array_equal(oracles.demo_chunk(d, n // 2, 16, mode), labels[1])
        held = np.repeat(d.actions[-1:], 16, axis=0)
        np.testing.assert_array_equal(
            oracles.demo_commands(d, n + 3, 16, mode, {}, d.actions[-1]), held)
        if mode not in ("absolute", "relative"):  # from the measured joints: no label past it
            continue
        past = oracles.demo_chunk(d, n + 3, 16, mode)
        want = d.actions[-1].copy()
        if mode == "relative":
            want[:7] = 0.0
        np.testing.assert_array_equal(past, np.repeat(want[None], 16, axis=0))
