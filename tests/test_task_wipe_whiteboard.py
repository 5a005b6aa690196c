"""wipe_whiteboard (build/reset/step: test_tasks.py): wipes with the scripted operator, fails
when idle or too light, and the felt normal force (from tau_ext) matches the contact solver's."""

import numpy as np
import pytest
from conftest import felt, idle_episode, scripted_episode

from stages.common import seeds
from stages.sim.env import Env
from stages.sim.teleop import run_episode
from stages.tasks import get_task
from stages.tasks.wipe_whiteboard import CLEAR_N, PAD_FACE_M, SUCCESS_COVERAGE, WipeOperator

TASK = get_task("wipe_whiteboard")


@pytest.mark.parametrize(("variant", "seed"), [("nominal", 0), ("ood-task", 0)])
def test_scripted_wipe_succeeds(variant, seed):
    env = Env(TASK, variant, render=False)
    env.reset(seed, split="train")
    _, phases = scripted_episode(env, seed)
    assert env.success(), env.metrics()
    assert env.metrics()["coverage"] >= SUCCESS_COVERAGE
    assert phases[:4] == ["approach", "lower", "press", "wipe"]
    dirt = env.model.geom("dirt0").id
    assert env.model.geom_rgba[dirt, 3] == 0.0  # wiped cells are no longer drawn
    env.reset(seed, split="train")  # a new episode: all the dirt is back
    assert env.metrics()["coverage"] == 0.0 and env.model.geom_rgba[dirt, 3] == 1.0


@pytest.mark.parametrize("variant", TASK.variants)
def test_idle_arm_fails(variant):
    env = Env(TASK, variant, render=False)
    idle_episode(env, 0)
    tilt = env.metrics()["board_tilt_deg"]
    assert (tilt == 0.0) if variant == "nominal" else (10.0 <= tilt <= 20.0)
    assert env.metrics()["coverage"] == 0.0  # nothing wiped
    assert not env.success()


def test_light_touch_fails():
    """The scripted sweep with too little pressure (below CLEAR_N): the dirt stays."""
    env = Env(TASK, render=False)
    env.reset(0, split="train")
    s = env.state
    light = WipeOperator(s.pos, s.yaw, s.tilt, s.area_xy,
                         env.follower.tcp_pos, seeds.rng("train", 0, seeds.OPERATOR),
                         target_n=CLEAR_N - 2.0)
    run_episode(env, light, record=False)
    assert not env.success()
    assert env.metrics()["coverage"] < 0.3, env.metrics()


def test_felt_normal_force_matches_contact_ground_truth():
    """Press the pad on the board: tau_ext mapped to the tcp matches the solver's normal force,
    and it is ~0 in free air."""
    from stages.sim.kinematics import GRIPPER_DOWN

    env = Env(TASK, render=False)
    env.reset(2)
    board = env.state.pos
    q0 = env.follower.q.copy()

    def settle(height_m: float) -> tuple[float, float]:
        q = env.kinematics.solve(q0, board + [0.0, 0.0, PAD_FACE_M + height_m], GRIPPER_DOWN,
                                 iters=200)[:7]
        env.move(np.r_[q, env.follower.q[7]], 1.5)
        env.move(np.r_[q, env.follower.q[7]], 0.5)
        return float(felt(env)[2]), TASK.contact_force(env)

    free_felt, free_truth = settle(0.01)
    pressed_felt, pressed_truth = settle(-0.008)
    assert free_truth == 0.0 and abs(free_felt) < 0.6  # the pad's own weight: ~0.3 N
    assert pressed_truth > CLEAR_N
    assert abs(pressed_felt - pressed_truth) < 0.1 * pressed_truth + 0.5, (pressed_felt,
                                                                           pressed_truth)
