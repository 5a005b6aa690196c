"""roll_plasticine (build/reset/step, the flex blob included: test_tasks.py): the shape metric;
force is real; a scripted episode rolls a log that passes the success check.

A full scripted episode is ~36 s of simulated time and ~30 s of CPU time on this 2-core
machine: that single test is marked ``slow``; the rest take a few seconds.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import idle_episode, scripted_episode

from stages.common import seeds
from stages.sim.contact import geom_contact_force
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.tasks import get_task
from stages.tasks import roll_plasticine as rp

TASK_NAME = "roll_plasticine"


def _task():
    return get_task(TASK_NAME)


@pytest.fixture(scope="module")
def env():
    e = Env(_task(), "nominal", camera_size=32, render=False)
    yield e
    e.close()


def test_reset_places_the_blob_from_the_seed(env):
    env.reset(1, split="train")
    a = env.data.flexvert_xpos.mean(0).copy()
    env.reset(2, split="train")
    b = env.data.flexvert_xpos.mean(0).copy()
    env.reset(1, split="train")
    assert np.allclose(env.data.flexvert_xpos.mean(0), a, atol=1e-6)
    assert np.linalg.norm(a[:2] - b[:2]) > 1e-3
    assert np.allclose(a[:2], env.state.pos[:2], atol=1e-4)


def test_shape_metric_tells_a_log_from_a_blob():

    blob = rp.log_shape(rp.MESH_VERTS)
    assert blob["l_over_d"] == pytest.approx(1.53, abs=0.02)
    assert blob["volume_ratio"] == pytest.approx(1.0) and blob["inverted_tets"] == 0
    s = 1.6  # stretch along the axis, shrink across it at constant volume
    log = rp.log_shape(rp.MESH_VERTS * np.array([1 / np.sqrt(s), s, 1 / np.sqrt(s)]))
    assert log["l_over_d"] > rp.MIN_LD and log["volume_ratio"] == pytest.approx(1.0)
    assert log["ovality"] == pytest.approx(1.0, abs=0.01)
    flat = rp.log_shape(rp.MESH_VERTS * np.array([1.3, s, 1 / (1.3 * s)]))
    assert flat["ovality"] > rp.MAX_OVALITY


def test_idle_arm_fails(env):
    idle_episode(env, 0, 0.0, duration_s=0.2)
    assert not env.success()


def test_palm_press_is_felt_in_tau_ext(env):
    """Press the palm on the blob: the observer's tau_ext matches the contact ground truth and
    is clearly larger than in free air."""
    from stages.sim.contact import contact_joint_torque

    env.reset(0, split="train")
    centre, yaw = env.state.pos, env.state.yaw
    R = rot_z(yaw) @ GRIPPER_DOWN
    q = np.r_[env.follower.q[:7], 0.0, 0.0]
    free_tau = None
    for gap_m in (0.030, 0.024, 0.0185):  # the blob's top is at ~20.5 mm
        target = np.r_[centre[:2], gap_m + rp.PALM_BOTTOM_M]
        q = env.kinematics.solve(q, target, R, iters=100)
        env.move(np.r_[q[:7], 0.0], 0.3)
        if free_tau is None:
            free_tau = env.follower.tau_ext.copy()
    env.move(np.r_[q[:7], 0.0], 0.1)
    palm_force = geom_contact_force(env.model, env.data, env.model.geom("robot/palm").id)
    truth = contact_joint_torque(env.model, env.data, env.follower.dof_idx[:7])
    tau_ext = env.follower.tau_ext
    assert np.linalg.norm(palm_force) > 2.0  # pressing on the clay
    assert np.linalg.norm(tau_ext - truth) < 0.25 * np.linalg.norm(truth)
    assert np.linalg.norm(tau_ext) > 5 * np.linalg.norm(free_tau) + 0.1


def test_operator_is_deterministic_per_seed(env):
    env.reset(0, split="train")
    a = _task().make_operator(env, seeds.rng("train", 0, seeds.OPERATOR))
    b = _task().make_operator(env, seeds.rng("train", 0, seeds.OPERATOR))
    assert np.allclose(a.centre, b.centre) and a.yaw == b.yaw


def test_operator_strokes_across_the_logs_current_axis():
    """The operator looks at the log at each stroke's end: a log turned by 0.2 rad turns the
    strokes after it (halfway per look), and its length is read from the clay."""
    yaw = 0.1
    clay = (rot_z(yaw + 0.2) @ rp.MESH_VERTS.T).T + np.array([0.5, 0.0, 0.0105])
    op = rp.RollOperator(np.array([0.5, 0.0, 0.0105]), yaw, np.array([0.45, 0.0, 0.1]),
                         seeds.rng("train", 0, seeds.OPERATOR), look=lambda: clay)
    before = op.yaw
    op._look_at_log()
    assert op.yaw - before == pytest.approx(0.1, abs=0.01)
    for _ in range(8):
        op._look_at_log()
    assert op.yaw == pytest.approx(yaw + 0.2 + op.yaw_err, abs=2e-3)
    assert abs(op.across @ rot_z(yaw + 0.2)[:2, 1]) < 0.06  # across the axis, within the eye's error
    assert op.length_seen_m == pytest.approx(rp.BLOB_LENGTH_M, abs=0.0015)


def test_operator_feels_the_cap_ahead_of_a_rising_force():
    """A force rising through the cap is eased off before the low-passed force reaches it."""
    from stages.sim.teleop import OperatorView

    op = rp.RollOperator(np.array([0.5, 0.0, 0.0105]), 0.0, np.array([0.45, 0.0, 0.1]),
                         seeds.rng("train", 0, seeds.OPERATOR))
    op.phase, op.t_roll, op.z_tcp = "roll", 0.0, 0.05
    tcp = np.array([0.5, 0.0, 0.0175 + rp.PALM_BOTTOM_M])
    for k in range(60):  # felt force ramps 0 -> 12 N over 0.6 s
        op.act(OperatorView(0.1 + 0.01 * k, tcp, np.array([0.0, 0.0, 0.2 * k]), tcp))
        if op.eased:
            break
    assert op.eased and op.fz < op.CAP_N < op.fz_ahead


@pytest.mark.slow
def test_scripted_episode_rolls_a_log(env):
    """Seed 0: the operator rolls the blob into a log that passes every criterion, having felt
    the clay (the felt force reached the flow threshold and the cap made it ease off)."""
    seed = 0
    env.reset(seed, split="train")
    operator, _ = scripted_episode(env, seed)
    m = env.task.metrics(env)
    assert env.success(), (m, env.peak_force_n)
    assert m["l_over_d"] >= rp.MIN_LD and m["ovality"] <= rp.MAX_OVALITY
    assert operator.peak_fz > 3.0 and operator.eased > 0


def test_operator_keeps_a_lighter_gap_after_a_stroke_felt_too_hard():
    """A stroke whose felt force passed HARD_N raises the gap schedule for the strokes after it;
    a light stroke leaves it."""
    from stages.sim.teleop import OperatorView

    op = rp.RollOperator(np.array([0.5, 0.0, 0.0105]), 0.0, np.array([0.45, 0.0, 0.1]),
                         seeds.rng("train", 0, seeds.OPERATOR))
    op.phase, op.t_roll, op.z_tcp = "roll", 0.0, 0.05
    tcp = np.array([0.5, 0.0, 0.02 + rp.PALM_BOTTOM_M])
    for k in range(1, 601):  # three strokes: hard, light, light
        felt = op.HARD_N + 2.0 if k <= 150 else 1.0
        op.act(OperatorView(0.01 * k, tcp, np.array([0.0, 0.0, felt]), tcp))
        if k == 210:
            assert op.strokes_seen == 1 and op.gap_offset_m == pytest.approx(op.BACK_OFF_M)
    assert op.strokes_seen == 3 and op.gap_offset_m == pytest.approx(op.BACK_OFF_M)


def test_operator_presses_into_the_log_as_thick_as_it_is_seen():
    """The gap schedule (``SCHEDULE = "diameter"``) is the log's thickness last seen less
    ``PRESS_INTO_M``: what the images show, not a count of strokes; a thinner log is pressed
    lower from the same view."""
    from stages.sim.teleop import OperatorView

    assert rp.RollOperator.SCHEDULE == "diameter"
    heights = {}
    for scale in (1.0, 0.85):
        clay = rp.MESH_VERTS * np.array([1.0, 1.0, scale]) + np.array([0.5, 0.0, 0.0105])
        op = rp.RollOperator(np.array([0.5, 0.0, 0.0105]), 0.0, np.array([0.45, 0.0, 0.1]),
                             seeds.rng("train", 0, seeds.OPERATOR), look=lambda c=clay: c)
        op._look_at_log()
        assert op.diameter_seen_m == pytest.approx(np.ptp(clay[:, 2]))
        op.phase, op.t_roll, op.z_tcp = "roll", 0.0, 0.05
        tcp = np.array([0.5, 0.0, 0.019 + rp.PALM_BOTTOM_M])  # the palm 19 mm above the table
        for k in range(1, 51):
            op.act(OperatorView(0.01 * k, tcp, np.zeros(3), tcp))
        heights[scale] = op.z_tcp
    # 20 mm thick: its goal (19.55 mm) is above the palm, so it rises; 17 mm: it presses down
    assert heights[0.85] < 0.05 < heights[1.0]


def test_the_stroke_tool_counts_reversals_and_time_on_the_log() -> None:
    """tools/roll_strokes.py on palm paths of known strokes: ±24 mm every 2 s (the
    demonstrator's) reverses 0.5 times a second over a span near 48 mm, on the log; the same
    stroke with a reversal every 0.5 s counts four times as many; a palm 2 cm up is off it;
    the lowest height is the path's."""
    from tools_support import load_tool

    tool = load_tool("roll_strokes")
    t = np.arange(0.0, 40.0, 0.05)
    axis = np.array([np.cos(0.3), np.sin(0.3)])  # any direction in the table's plane

    def path(along: np.ndarray, z: float) -> np.ndarray:
        return np.c_[0.5 + along * axis[0], 0.1 + along * axis[1], np.full_like(t, z)]

    demo = -0.024 * np.cos(np.pi * t / 2.0)  # one stroke (−A → +A) every 2 s
    span, reversals, on, lowest = tool._strokes(path(demo, 0.034), t, z_roll=0.034)
    assert 0.045 < span < 0.049 and abs(reversals - 0.5) < 0.05 and on == 1.0
    assert lowest == pytest.approx(0.034)
    jitter = -0.024 * np.cos(np.pi * t / 0.5)
    assert abs(tool._strokes(path(jitter, 0.034), t, 0.034)[1] - 2.0) < 0.1
    assert tool._strokes(path(demo, 0.054), t, z_roll=0.034)[2] == 0.0  # above the log
