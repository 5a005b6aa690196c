"""Every task builds, resets and steps without NaN; success checks are true and false when due."""

import numpy as np
import pytest
from conftest import felt, idle_episode, scripted_episode

from stages.common.errors import UnknownName
from stages.sim.env import Env
from stages.tasks import TASKS, get_task

CASES = [(name, variant) for name, task in TASKS.items() for variant in task.variants]


@pytest.mark.parametrize(("name", "variant"), CASES)
def test_build_reset_step_no_nan(name, variant):
    env = Env(get_task(name), variant, camera_size=32)
    obs = env.reset(0)
    action = np.r_[obs["robot0_joint_pos"], obs["robot0_gripper_qpos"][0]]
    for _ in range(5):
        obs = env.step(action)
    for key, value in obs.items():
        assert np.all(np.isfinite(value)), key
    for array in ("qpos", "qvel", "flexvert_xpos"):  # the MuJoCo state, deformables included
        assert np.isfinite(getattr(env.data, array)).all(), array
    assert obs["agentview_image"].shape == (32, 32, 3)
    assert obs["agentview_image"].std() > 0  # a real picture, not a blank
    env.close()


def test_unknown_task_lists_the_known_ones_and_the_closest():
    with pytest.raises(UnknownName, match="shaft_in_hole"):
        get_task("peg_in_hole")
    with pytest.raises(UnknownName, match=r"^unknown task 'shaft_in_hol' \(did you mean "
                       r"'shaft_in_hole'\?\); known: flip_carton, "):
        get_task("shaft_in_hol")
    with pytest.raises(UnknownName) as far:
        get_task("xyz")
    assert "did you mean" not in str(far.value)


def test_shaft_success_true_on_scripted_insertion_false_when_idle():
    env = Env(get_task("shaft_in_hole"), render=False)
    env.reset(3, split="train")
    assert not env.success()  # start: high above the fixture
    _, phases = scripted_episode(env, 3)
    assert env.success(), env.metrics()
    assert env.metrics()["depth_m"] >= 0.025
    assert env.metrics()["off_axis_m"] < 0.0015  # 1 mm clearance in the 21 mm hole
    assert phases[0] == "approach" and "insert" in phases
    idle_episode(env, 3, 0.0095)  # a clear failure: the same scene, the arm left where it starts
    assert not env.success()


def _shaft_scene_0_searching(search: str):
    """shaft_in_hole's train scene 0 run by its operator with ``search``, which succeeds:
    (the operator that ran, its phases)."""

    def searching(operator):
        operator.SEARCH = search
        return operator

    env = Env(get_task("shaft_in_hole"), render=False)
    env.reset(0, split="train")
    operator, phases = scripted_episode(env, 0, wrap=searching)
    assert env.success(), env.metrics()
    return operator, phases


def test_servo_search_moves_on_the_seen_offset_and_finds_the_hole_in_one_search():
    """The insertions' other search (SEARCH = "servo"): each tick the hand moves against the
    tip's seen offset from the hole, no spiral angle or per-look bias; on scene 0 the shaft
    lands off the hole, touches the face and drops in after one short search."""
    from stages.sim.teleop import OperatorView
    from stages.tasks.insertion_operator import ShaftOperator

    operator, phases = _shaft_scene_0_searching("servo")
    assert phases.count("search") == 1 and "backoff" not in phases, phases
    # a first look with the tip 2 mm off along +x: the hand moves SERVO_GAIN of what is seen
    # (the true offset plus this look's eye error, drawn fresh) back along -x
    operator.xy, operator.offset = np.zeros(2), None
    operator.rng = np.random.default_rng(7)
    eye = np.random.default_rng(7).normal(0.0, ShaftOperator.SERVO_EYE_M, 2)
    tcp = np.r_[operator.hole_pos[:2] + [0.002, 0.0], 0.2]
    R = np.diag([1.0, -1.0, -1.0])  # the peg pointing down
    tip_z = operator.align(OperatorView(0.0, tcp, np.zeros(3), tcp, R))
    assert tip_z == pytest.approx(0.2 - operator.tip_m)
    np.testing.assert_allclose(operator.xy, -ShaftOperator.SERVO_GAIN * (np.r_[0.002, 0.0] + eye))


def test_field_search_moves_on_where_the_peg_is_and_finds_the_hole():
    """SEARCH = "field": the hand led FIELD_LEAD_M ahead of the seen peg, around the estimate
    and a little out; the same place gives the same move whatever came before."""
    from stages.sim.teleop import OperatorView
    from stages.tasks.insertion_operator import ShaftOperator

    operator, phases = _shaft_scene_0_searching("field")
    assert "search" in phases, phases
    R = np.diag([1.0, -1.0, -1.0])  # the peg pointing down
    operator.phase, operator.surface_z = "search", 0.1
    moves = []
    for before in ([0.0, 0.001], [0.002, 0.0]):  # another history, then the same place
        for offset in (before, [0.002, 0.0]):
            tcp = np.r_[operator.est[:2] - operator.eye_bias + offset, 0.2]
            operator.field(OperatorView(0.0, tcp, np.zeros(3), tcp, R), 0.1, 0.0)
        moves.append(operator.xy - (tcp[:2] + operator.eye_bias))
    np.testing.assert_array_equal(moves[0], moves[1])
    lead = moves[0]
    assert np.hypot(*lead) == pytest.approx(ShaftOperator.FIELD_LEAD_M)
    assert lead[1] > 0 and 0 < lead[0] < 0.1 * lead[1]  # around (+y at +x), a little out


def test_jam_is_plain_in_tau_ext():
    """Pressing the shaft on the fixture's top face (off the hole) shows in tau_ext."""
    from stages.sim.kinematics import GRIPPER_DOWN
    from stages.tasks.insertion import FIXTURE_HALF_M, FIXTURE_HEIGHT_M, SHAFT_TASK

    TIP_M = SHAFT_TASK.tip_m

    env = Env(get_task("shaft_in_hole"), render=False)
    env.reset(0)
    hole = env.state.pos
    on_wall = hole + np.array([0.0, (FIXTURE_HALF_M + 0.0105) / 2, 0.0])
    q0 = env.follower.q.copy()
    above = env.kinematics.solve(q0, np.r_[on_wall[:2], FIXTURE_HEIGHT_M + TIP_M + 0.01],
                                 GRIPPER_DOWN, iters=200)[:7]
    pressed = env.kinematics.solve(q0, np.r_[on_wall[:2], FIXTURE_HEIGHT_M + TIP_M - 0.004],
                                   GRIPPER_DOWN, iters=200)[:7]
    env.move(np.r_[above, 0.0095], 1.5)
    free = np.abs(env.follower.tau_ext).max()
    env.move(np.r_[pressed, 0.0095], 1.0)
    env.move(np.r_[pressed, 0.0095], 0.5)
    assert free < 0.5
    from stages.sim.contact import geom_contact_force

    force = felt(env)[:3]
    truth = np.linalg.norm(geom_contact_force(env.model, env.data, env.model.geom("robot/shaft").id))
    assert force[2] > 5.0, force  # the fixture pushes the shaft up
    assert abs(np.linalg.norm(force) - truth) < 0.1 * truth, (force, truth)


@pytest.mark.parametrize("rate_hz", [20.0, 50.0])  # 50 Hz: periods without a camera tick
def test_frames_not_looked_at_are_not_rendered_and_the_rest_are_the_same(rate_hz, monkeypatch):
    """``Env.step(look=False)`` skips the period's frame (unless a later observation holds it):
    every observation that is looked at has the same images, bit for bit, as when every
    period renders, and the state is untouched by what was not rendered."""
    task = get_task("shaft_in_hole")
    every, lazy = (Env(task, camera_size=32, rate_hz=rate_hz) for _ in range(2))
    renders = []
    monkeypatch.setattr(lazy, "render_frame", lambda: renders.append(lazy.ticks)
                        or Env.render_frame(lazy))
    obs = every.reset(3)
    lazy.reset(3)
    action = np.r_[obs["robot0_joint_pos"] + 0.05, 0.02]
    steps = 12
    for k in range(steps):
        look = k % 4 == 3
        a, b = every.step(action), lazy.step(action, look=look)
        assert (("agentview_image" in b) == look) and ("agentview_image" in a)
        for key in a if look else ("robot0_joint_pos", "robot0_joint_torque"):
            assert np.array_equal(a[key], b[key]), (k, key)
    assert np.array_equal(every.data.qpos, lazy.data.qpos)
    if rate_hz == 20.0:  # a camera tick in every period: only the looked-at ones rendered
        assert len(renders) == 1 + steps // 4
    else:
        assert 1 + steps // 4 < len(renders) < 1 + steps
    every.close()
    lazy.close()
