"""A person at the leader, headless: keys -> HumanOperator -> the same teleoperation loop and raw
episode as the scripted operator; the session's episode control and resume; the force overlay
drawn without a window. The viewer itself, under Xvfb: test_teleop_viewer.py."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_support import craft, last_line

from stages import collect
from stages.common.errors import BadInput, StageFailed
from stages.data import raw
from stages.sim import human
from stages.sim.human import HumanOperator, KeyQueue, KeyScript, ScriptedKeys, load_key_script
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.sim.teleop import OperatorView

TASK = "wipe_whiteboard"  # the cheapest world; its success is reachable by keys (below)


def view(t: float) -> OperatorView:
    return OperatorView(t, np.zeros(3), np.zeros(3), np.zeros(3))


def operator(keys: list[tuple[float, str]]) -> HumanOperator:
    return HumanOperator(ScriptedKeys(keys), np.array([0.4, 0.0, 0.2]), GRIPPER_DOWN, 0.01)


# --------------------------------------------------------------------------------------------
# the input layer


def test_each_press_steps_the_target_and_the_command_follows_at_a_hands_pace() -> None:
    op = operator([(0.0, "w"), (0.0, "w"), (0.0, "a"), (0.0, "r"), (0.5, "f")])
    first = op.act(view(0.0))
    np.testing.assert_allclose(op.goal_p, [0.41, 0.005, 0.205])  # 5 mm a press
    step = np.linalg.norm(first.W_p_tcp - [0.4, 0.0, 0.2])
    assert step == pytest.approx(human.SPEED_MPS / 100.0)  # one operator tick at the speed cap
    for k in range(1, 60):
        command = op.act(view(k / 100.0))
    np.testing.assert_allclose(command.W_p_tcp, [0.41, 0.005, 0.2], atol=1e-12)  # f at 0.5 s
    assert [name for _, name in op.log] == ["w", "w", "a", "r", "f"]
    assert op.log[-1][0] == 0.5 and not command.done and command.phase == "human"


def test_turns_gripper_step_size_workspace_and_episode_control() -> None:
    op = operator([(0.0, "c")] * 10 + [(0.0, "space"), (0.0, "equal"), (0.0, "equal"),
                                        (0.0, "equal"), (0.0, "minus")])
    op.act(view(0.0))
    # 10 presses of 5 mm: 2.5 deg each about world z
    np.testing.assert_allclose(op.goal_R, rot_z(np.deg2rad(25.0)) @ GRIPPER_DOWN, atol=1e-12)
    assert op.finger_m == human.FINGER_OPEN_M and op.step_m == 0.01  # capped at the top level
    for _ in range(200):
        op.press("s")
    assert op.goal_p[0] == human.WORKSPACE_M[0][0]
    for _ in range(60):  # the commanded orientation turns at most 60 deg/s
        command = op.act(view(0.0))
    np.testing.assert_allclose(command.W_R_tcp, op.goal_R, atol=1e-9)
    for key, outcome in (("right", "end"), ("left", "discard"), ("backspace", "discard"),
                         ("escape", "quit")):
        op = operator([(0.2, key), (0.3, "left")])
        assert not op.act(view(0.1)).done
        assert op.act(view(0.3)).done and op.outcome == outcome  # the first control key wins


def test_key_queue_takes_viewer_codes_and_scripts_replay_in_time(tmp_path: Path) -> None:
    keys = KeyQueue()
    for code in (87, 262, 999, 256, 32, 45, 259):  # W, right, -, escape, space, minus, backspace
        keys.push(code)
    assert keys.poll() == ["w", "right", "escape", "space", "minus", "backspace"]
    assert keys.poll() == []
    keys.push(65)
    assert keys.attempt(3) is keys and keys.poll() == []  # an attempt starts empty ...
    keys.push(259)
    assert keys.attempt(4).poll() == ["backspace"]  # ... but of a viewer reset on its way
    script = ScriptedKeys([(0.2, "d"), (0.1, "a")])
    assert script.poll(0.05) == [] and script.poll(0.2) == ["a", "d"] and script.poll(9) == []
    with pytest.raises(ValueError, match="unknown keys \\['tab'\\]"):
        ScriptedKeys([(0.0, "tab")])
    assert KeyScript([[(0.0, "w")]]).attempt(1).poll(0.0) == ["escape"]  # past the script
    path = tmp_path / "keys.json"
    path.write_text(json.dumps([[0.5, "w"], [1, "right"]]))  # one attempt, unwrapped
    assert load_key_script(path).attempts == [[(0.5, "w"), (1.0, "right")]]
    for text, match in (("{", "not a readable JSON"), ('[["w", 1]]', "expected a list"),
                        ('[[[0, "q!"]]]', "unknown keys")):
        path.write_text(text)
        with pytest.raises(BadInput, match=match):
            load_key_script(path)


def test_a_person_needs_a_session_and_a_device_that_is_built_in() -> None:
    with pytest.raises(BadInput, match="needs a session id"):
        collect.CollectConfig(task=TASK, operator="keyboard")
    with pytest.raises(BadInput, match="reproducible from its config"):
        collect.CollectConfig(task=TASK, session="s")
    for device in ("spacemouse", "gamepad"):
        with pytest.raises(BadInput, match="driver"):
            collect.CollectConfig(task=TASK, operator=device, session="s")
    a, b = collect.new_session(), collect.new_session()
    assert a != b and len(a) == len("20250101-120000-abcd")


# --------------------------------------------------------------------------------------------
# the overlay, drawn with no window


def test_force_overlay_arrow_target_scope_and_guarded_flags() -> None:
    import mujoco

    from stages.sim.viewer import ARROW_M_PER_N, ForceOverlay, guarded_flags

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    scn = mujoco.MjvScene(model, maxgeom=10)
    overlay = ForceOverlay(cap_n=25.0)
    for k in range(300):  # 3 s of readings at 100 Hz, the contact force ramping to 30 N
        overlay.update(k / 100.0, np.array([0.0, 0.0, k / 20.0]), k / 10.0)
    tcp = np.array([0.5, 0.0, 0.1])
    overlay.draw(scn, tcp, tcp + [0.0, 0.0, 0.01])
    assert scn.ngeom == 2
    arrow, target = scn.geoms[0], scn.geoms[1]
    assert arrow.type == mujoco.mjtGeom.mjGEOM_ARROW and target.type == mujoco.mjtGeom.mjGEOM_SPHERE
    np.testing.assert_allclose(arrow.pos, tcp, atol=1e-6)  # from the tool, along the felt force
    assert arrow.size[2] == pytest.approx(ARROW_M_PER_N * 299 / 20.0, rel=1e-5)
    assert tuple(arrow.rgba) == pytest.approx((0.95, 0.15, 0.1, 0.95))  # 29.9 N: past the cap
    fig = overlay.fill_figure()
    assert fig.linepnt[0] == fig.linepnt[1] == 150  # one point per 20 ms
    assert fig.linedata[0, 2 * 149 + 1] == pytest.approx(29.8)  # the latest point: 2.98 s
    np.testing.assert_allclose(fig.linedata[2, :4], [-5.0, 25.0, 0.0, 25.0])  # the cap line
    assert fig.range[1][1] == pytest.approx(37.5)  # full scale 1.5 x the cap
    overlay.update(3.0, np.zeros(3), 0.0)
    overlay.draw(scn, tcp, tcp)
    assert scn.ngeom == 1  # no force: no arrow, the target only
    assert "25 N" in overlay.readout(30.0) and ForceOverlay().readout(0.0).endswith("none")
    vis, rnd = guarded_flags()  # the keymap's letters are the viewer's shortcuts of these
    assert mujoco.mjtVisFlag.mjVIS_CONTACTFORCE in vis and mujoco.mjtVisFlag.mjVIS_JOINT not in vis
    assert mujoco.mjtRndFlag.mjRND_WIREFRAME in rnd and mujoco.mjtRndFlag.mjRND_SHADOW in rnd


def test_the_viewer_is_refused_without_a_display_or_beside_glfw_cameras(monkeypatch, tmp_path):
    config = collect.CollectConfig(task=TASK, episodes=1, camera_size=32, operator="keyboard",
                                   session="x")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(BadInput, match="needs a display: DISPLAY and WAYLAND_DISPLAY are unset"):
        collect.run(config, {}, tmp_path)
    out = craft("collect", TASK, "--operator", "keyboard", "--cache-dir", str(tmp_path / "c"))
    assert out.exit_code == 2 and not (tmp_path / "c").exists()  # refused before any work
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    with pytest.raises(BadInput, match="MUJOCO_GL=glfw"):
        collect.run(config, {}, tmp_path)


# --------------------------------------------------------------------------------------------
# sessions: the episode control, resume, replay


def test_discard_keep_quit_resume_and_replay(tmp_path: Path) -> None:
    config = collect.CollectConfig(task=TASK, episodes=2, camera_size=32, operator="keyboard",
                                   session="test")
    down = [(0.05 * i, "f") for i in range(1, 9)]
    script = KeyScript([[(0.2, "left")], [*down, (0.6, "right")], [(0.1, "escape")]])
    collect.run(config, {}, tmp_path, keys=script)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 1 and summary["discarded"] == 1 and summary["requested"] == 2
    assert summary["operator"] == "human" and summary["session"] == "test"
    path = raw.episode_path(tmp_path / "episodes", 0)
    attrs = raw.read_attrs(path)
    assert attrs["operator"] == "human" and attrs["device"] == "keyboard"
    assert attrs["ended"] == "end" and attrs["duration_s"] == pytest.approx(0.6)
    log = json.loads(attrs["keys"])
    assert [k for _, k in log] == ["f"] * 8 + ["right"]
    # a crash after the first kept episode: the same session records only the one missing
    collect.run(config, {}, tmp_path, keys=KeyScript([[(0.3, "right")]]))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["resumed"] == 1 and summary["seeds"] == [0, 1]
    # the key log replays its episode exactly
    replay = tmp_path / "replay"
    collect.run(collect.CollectConfig(**{**vars(config), "episodes": 1}), {}, replay,
                keys=KeyScript([[tuple(e) for e in log]]))
    with h5py.File(path) as a, h5py.File(raw.episode_path(replay / "episodes", 0)) as b:
        for key in ("follower/q", "follower/tau_ext", "leader/q", "command/q"):
            np.testing.assert_array_equal(a[key][()], b[key][()])
    with pytest.raises(StageFailed, match="no episode was kept"):
        collect.run(config, {}, tmp_path / "none", keys=KeyScript([[(0.1, "escape")]]))
    with pytest.raises(BadInput, match="workers 1"):
        collect.run(config, {}, tmp_path / "w", keys=script, workers=2)


# --------------------------------------------------------------------------------------------
# end to end: keys that wipe the board, through craft collect and craft convert


def wipe_keys(env, depth_m: float = 0.014) -> list[tuple[float, str]]:
    """Keys a person who knows the board's pose would press: steps of 1 mm, the pad turned
    with the board, lowered ``depth_m`` into the felt, three lanes over the marked area, then
    lifted; ``right``. Presses are spaced so that the target never runs ahead of the hand."""
    from stages.tasks.wipe_whiteboard import AREA_HALF_M, PAD_FACE_M, PAD_HALF_M

    s = env.state
    keys, t = [], 0.05

    def press(name: str, dt: float) -> None:
        nonlocal t
        keys.append((round(t, 4), name))
        t += dt

    for _ in range(human.DEFAULT_STEP - 1):
        press("minus", 0.02)
    step = human.STEPS_M[1]
    turns = round(float(s.yaw) / (step * human.TURN_PER_M))
    for _ in range(abs(turns)):
        press("c" if turns > 0 else "v", 0.02)
    goal = env.follower.tcp_pos.copy()

    def go(target: np.ndarray) -> None:
        nonlocal goal
        while True:
            err = target - goal
            axis = int(np.argmax(np.abs(err)))
            if abs(err[axis]) < step / 2:
                return
            direction = np.zeros(3)
            direction[axis] = np.sign(err[axis])
            press(next(k for k, v in human.MOVES.items() if np.allclose(v, direction)),
                  step / human.SPEED_MPS)
            goal = goal + step * direction

    centre = s.pos + s.rot @ np.r_[s.area_xy, 0.0]
    sweep = AREA_HALF_M[1] - PAD_HALF_M[1] + 0.012

    def at(x: float, y: float, z: float) -> np.ndarray:
        return np.r_[(centre + s.rot @ np.r_[x, y, 0.0])[:2], s.pos[2] + PAD_FACE_M + z]

    lanes = (-0.045, 0.0, 0.045)
    go(at(lanes[0], -sweep, 0.02))
    for i, x in enumerate(lanes):
        ends = (-sweep, sweep) if i % 2 == 0 else (sweep, -sweep)
        go(at(x, ends[0], -depth_m))
        go(at(x, ends[1], -depth_m))
    go(at(lanes[-1], ends[1], 0.02))
    press("right", 0.1)
    return keys


def test_keyed_demo_is_a_raw_episode_that_craft_convert_accepts(tmp_path: Path) -> None:
    from stages.data.validate import validate_dataset

    env = collect._env(collect.CollectConfig(task=TASK, camera_size=32))
    env.reset(0, split="train")
    path = tmp_path / "keys.json"
    path.write_text(json.dumps([wipe_keys(env)]))
    cache = str(tmp_path / "cache")
    out = craft("collect", TASK, "--operator", "keyboard", "--keys", str(path), "--episodes",
                "1", "--camera-size", "32", "--cache-dir", cache, "--json")
    assert out.exit_code == 0, out.output
    summary = json.loads(last_line(out.stdout))
    assert summary["operator"] == "human" and summary["successes"] == 1
    artifact = Path(summary["artifact"])
    manifest = json.loads((artifact / "manifest.json").read_text())
    assert manifest["config"]["session"] == summary["session"]  # the key has the session
    with h5py.File(raw.episode_path(artifact / "episodes", 0)) as f:
        assert f.attrs["operator"] == "human" and f.attrs["ended"] == "end" and f.attrs["success"]
        # the scripted episode's streams, fields and rates (test_collect.py checks those)
        assert sorted(f) == ["camera", "command", "follower", "leader"]
        assert sorted(f["follower"]) == sorted([*raw.FOLLOWER_OBS_KEYS, "t"])
        assert sorted(f["leader"]) == ["gripper", "q", "t", "tau_feedback"]
        assert sorted(f["command"]) == ["gripper", "q", "t"]
        assert sorted(f["camera"]) == sorted(raw.CAMERA_OBS_KEYS)
        for group, rate in (("follower", 500), ("leader", 250), ("command", 20),
                            ("camera/agentview", 30)):
            t = f[group]["t"][()]
            assert t[0] == 0.0 and abs(1.0 / np.median(np.diff(t)) - rate) < 0.05 * rate
        # the pad pressed on the board: the leader's hand felt it through the feedback torque
        assert np.abs(f["leader/tau_feedback"][()]).max() > 1.0
        assert json.loads(f.attrs["metrics"])["peak_force_n"] > 6.0
    converted = craft("convert", str(artifact), "--image-size", "16", "--cache-dir", cache)
    assert converted.exit_code == 0, converted.output
    dataset = Path(last_line(converted.stdout)) / "dataset.hdf5"
    assert validate_dataset(dataset).num_demos == 1
    with h5py.File(dataset) as f:
        assert f["data/demo_0"].attrs["operator"] == "human"
