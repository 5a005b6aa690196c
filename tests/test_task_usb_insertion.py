"""USB insertion (build/reset/step: test_tasks.py): the socket height per variant; success true
when seated, false when idle; the plug resting on the face 1 mm off the slot and the plug in the
slot differ plainly in tau_ext."""

import numpy as np
import pytest
from conftest import felt, idle_episode, scripted_episode

from stages.sim.contact import geom_contact_force
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.tasks import get_task

TASK = get_task("usb_insertion")
FINGER_M, TIP_M = TASK.finger_m, TASK.tip_m


@pytest.mark.parametrize("variant", TASK.variants)
def test_socket_height_is_the_variants(variant):
    env = Env(TASK, variant, render=False)
    env.reset(0)
    assert env.state.top == TASK.top_m[variant]


def test_success_true_when_seated_false_when_idle():
    env = Env(TASK, render=False)
    env.reset(1, split="train")
    assert not env.success()
    _, phases = scripted_episode(env, 1)
    assert env.success(), env.metrics()
    assert env.metrics()["depth_m"] >= 0.011
    assert env.metrics()["off_axis_m"] < 0.0005  # the slot's clearance is 0.3 mm per side
    assert phases[0] == "approach" and "insert" in phases and "seated" in phases
    idle_episode(env, 1, FINGER_M)  # a clear failure: the same scene, the arm left where it starts
    assert not env.success()


def _press(env, offset_socket_xy, yaw_offset=0.0):
    """Command the tip 3 mm below the face at an offset from the slot centre (socket frame),
    turned ``yaw_offset`` [rad] from the slot."""
    top, pos, yaw = env.state.top, env.state.pos, env.state.yaw
    xy = pos[:2] + (rot_z(yaw) @ np.r_[offset_socket_xy, 0.0])[:2]
    R = rot_z(yaw + yaw_offset) @ GRIPPER_DOWN
    q0 = env.follower.q.copy()
    above = env.kinematics.solve(q0, np.r_[xy, top + TIP_M + 0.005], R, iters=200)[:7]
    pressed = env.kinematics.solve(q0, np.r_[xy, top + TIP_M - 0.003], R, iters=200)[:7]
    env.move(np.r_[above, FINGER_M], 1.5)
    env.move(np.r_[pressed, FINGER_M], 0.5)
    env.move(np.r_[pressed, FINGER_M], 0.5)
    return felt(env)[:3]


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


@pytest.mark.parametrize("degrees, enters", [(0.0, True), (2.0, True), (5.0, False)])
def test_a_plug_turned_off_the_slot_by_more_than_its_clearance_stops_on_the_face(degrees, enters):
    """The slot's 0.3 mm clearance a side over its 12.6 mm width allows about 2.7° of turn: on
    the axis, the plug turned 2° slides in, turned 5° it rests on the face; the trial metric
    names the turn."""
    env = Env(TASK, render=False)
    env.reset(0)
    _press(env, [0.0, 0.0], yaw_offset=np.radians(degrees))
    metrics = TASK.metrics(env)
    assert (metrics["depth_m"] > 0.002) == enters and metrics["depth_m"] > -0.0005, metrics
    assert metrics["yaw_err_deg"] == pytest.approx(degrees, abs=0.3)


def test_the_end_state_tool_reads_where_each_trial_ended_from_its_traces(tmp_path):
    """tools/insertion_end_states.py, over an eval artifact of two trials made here: the plug
    pressed on the slot enters it; turned 5° (more than the ~2.7° the slot's clearance admits)
    it rests on the face, and the tool names the turn."""
    import json

    from tools_support import load_tool

    tool = load_tool("insertion_end_states")
    env = Env(TASK, render=False)
    (tmp_path / "traces").mkdir()
    records = []
    for seed, degrees in ((0, 0.0), (1, 5.0)):
        env.reset(seed)
        _press(env, [0.0, 0.0], yaw_offset=np.radians(degrees))
        np.savez(tmp_path / "traces" / f"trial_{seed:06d}.npz", q=env.follower.q[None].copy())
        records.append({"seed": seed, "success": False, **TASK.metrics(env)})
    (tmp_path / "results.json").write_text(json.dumps({
        "task": TASK.name, "variant": "nominal", "policy": "flow", "train_variant": "base",
        "seed_stream": "eval", "trial_records": records}))
    pressed, turned = tool.end_states(tmp_path)["trials"]
    assert pressed["where"] == "in the hole" and pressed["turn_deg"] < 0.3
    assert pressed["depth_mm"] == pytest.approx(1e3 * records[0]["depth_m"], abs=0.05)
    assert turned["where"] == "on the face" and turned["turn_deg"] == pytest.approx(5.0, abs=0.3)
