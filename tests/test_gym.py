"""The tasks as gymnasium environments (``stages.gym_env``): every task passes gymnasium's
``check_env``; a plain gymnasium loop and ``craft eval``'s trial, driving one policy on the same
seeds, give identical trials, torque trace included; replaying a scripted demo, the loop
terminates with success at the tick eval's executor stops; bad names are refused with what
exists; the guide's loops (docs/guide.md) run as written."""

from __future__ import annotations

import re
import runpy
import warnings
from dataclasses import asdict
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from policy_data import save_shaft_policy

import stages.gym_env
from stages.common.errors import BadInput, UnknownName
from stages.data import schema
from stages.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]
SIZE = 32  # [px] both cameras: check_env renders a handful of frames per env it makes
# check_env's advice on spaces, which a robot's do not follow: its signals are in physical
# units (unbounded: velocity, torque, tau_ext) and its action is joint targets in joint limits
SPACE_ADVICE = re.compile(r"A Box (observation|action) space (minimum|maximum) value is -?"
                          r"infinity|we recommend using a symmetric and normalized space")


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_passes_the_env_checker(task):
    env = gymnasium.make(stages.gym_env.env_id(task), camera_size=SIZE, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # reset seeding, step determinism, copies, render, close
    other = [str(w.message) for w in caught if not SPACE_ADVICE.search(str(w.message))]
    assert not other  # the passive checks (observation in its space, ...) only warn
    obs, info = env.reset(seed=7)
    assert info["seed"] == 7 and info["split"] == "eval" and obs in env.observation_space
    assert obs["instruction"] == TASKS[task].instruction
    assert {"success", "command", "time_s", "peak_force_n"} <= set(info)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (SIZE, SIZE, 3)
    np.testing.assert_array_equal(frame, obs["agentview_image"])
    env.close()


def test_ids_seed_streams_and_bad_names():
    assert stages.gym_env.ENV_IDS == [
        "craft/UsbInsertion-v0", "craft/ShaftInHole-v0", "craft/FlipCarton-v0",
        "craft/WipeWhiteboard-v0", "craft/RollPlasticine-v0"]
    assert stages.gym_env.register_envs() == stages.gym_env.ENV_IDS  # again: a no-op
    with pytest.raises(UnknownName, match=r"unknown variant of shaft_in_hole 'ood-object'; "
                                          r"known: nominal$"):
        gymnasium.make("craft/ShaftInHole-v0", variant="ood-object")
    with pytest.raises(UnknownName, match="known: nominal, ood-task"):
        gymnasium.make("craft/UsbInsertion-v0", variant="ood")
    with pytest.raises(UnknownName, match="unknown render mode 'human'; known: rgb_array"):
        stages.gym_env.CraftEnv("shaft_in_hole", render_mode="human")  # make would wrap it
    with pytest.raises(UnknownName, match=r"unknown argument of craft/FlipCarton-v0 'camera' "
                                          r"\(did you mean 'camera_size'\?\); known: "
                                          "camera_size, max_duration_s, "):
        gymnasium.make("craft/FlipCarton-v0", camera=32)
    with pytest.raises(UnknownName, match="unknown task 'peg'; known: flip_carton, "):
        stages.gym_env.CraftEnv("peg")
    privileged = gymnasium.make("craft/FlipCarton-v0", camera_size=8, privileged=True)
    obs, _ = privileged.reset()
    assert obs["privileged_object_pose"].shape == (9,) and obs in privileged.observation_space
    privileged.close()
    env = gymnasium.make("craft/ShaftInHole-v0", camera_size=8)
    seeds = [env.reset()[1]["seed"], env.reset()[1]["seed"], env.reset(seed=5)[1]["seed"],
             env.reset()[1]["seed"]]
    assert seeds == [1000, 1001, 5, 6]  # craft eval's first seed, then on from the last given
    obs, info = env.reset(options={"split": "train"})  # the collection stream: demo 0's scene
    assert (info["split"], info["seed"]) == ("train", 0)
    want = env.unwrapped.sim.reset(0, split="train")["robot0_joint_pos"]
    np.testing.assert_array_equal(obs["robot0_joint_pos"], want)
    with pytest.raises(UnknownName, match="unknown split 'test'; known: eval, train, valid"):
        env.reset(options={"split": "test"})
    with pytest.raises(UnknownName, match="unknown reset option 'scene'; known: split"):
        env.reset(options={"scene": 3})
    with pytest.raises(BadInput, match=r"shape \(8,\); got shape \(7,\)"):
        env.step(np.zeros(7))
    env.close()


H, IMAGE = 4, 16  # the tiny policy's chunk and image side [px]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained tiny flow policy for shaft_in_hole, relative actions: small joint steps
    from the last command sent, the fingers on the shaft."""
    return save_shaft_policy(tmp_path_factory.mktemp("gym") / "ckpt", IMAGE, SIZE, H)


def test_a_gymnasium_loop_gives_craft_evals_trials(checkpoint, tmp_path):
    from stages import evaluate
    from stages.data.images import resize_images
    from stages.policy.checkpoint import load_policy

    config = evaluate.EvalConfig(task="shaft_in_hole", trials=2, seed=1000, videos=0,
                                 max_duration_s=0.4, action_steps=3)
    (tmp_path / "traces").mkdir()
    records = [evaluate._trial((asdict(config), str(checkpoint), "shaft_in_hole", seed, False,
                                str(tmp_path))) for seed in (1000, 1001)]

    import torch

    policy = load_policy(checkpoint)
    env = gymnasium.make("craft/ShaftInHole-v0", camera_size=SIZE, rate_hz=20,
                         max_duration_s=config.max_duration_s)
    obs, info = env.reset(seed=1000)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as craft eval runs a policy: sums split over threads round apart
    for trial, record in enumerate(records):
        if trial:
            obs, info = env.reset()  # the next seed of the stream: 1001
        assert info["seed"] == record["seed"]
        policy.reset(info["seed"])
        q, tau, k, done = [], [], 0, False
        while not done:
            if k % config.action_steps == 0:
                seen = {**obs, **{key: resize_images(obs[key], IMAGE)
                                  for key in schema.OBS_IMAGE_KEYS}}
                chunk = policy.predict(seen, last_command=info["command"])
            obs, reward, terminated, truncated, info = env.step(chunk[k % config.action_steps])
            q.append(obs["robot0_joint_pos"])
            tau.append(obs["robot0_joint_torque"])
            k += 1
            done = terminated or truncated
        trace = np.load(tmp_path / "traces" / f"trial_{record['seed']:06d}.npz")
        assert terminated == record["success"] and reward == float(record["success"])
        assert truncated != record["success"]
        assert k == len(trace["q"]) == round(config.max_duration_s * 20)  # no success: the limit
        np.testing.assert_array_equal(np.array(q), trace["q"])  # bit for bit, every tick
        np.testing.assert_array_equal(np.array(tau), trace["tau"])
        assert round(info["time_s"], 3) == record["time_s"]
        assert round(info["peak_force_n"], 5) == record["peak_force_n"]
    torch.set_num_threads(threads)
    first, second = (np.load(tmp_path / "traces" / f"trial_{s:06d}.npz")["q"]
                     for s in (1000, 1001))
    assert not np.array_equal(first, second)  # two scenes, two trials
    env.close()


def test_a_success_terminates_where_craft_evals_executor_stops():
    """The scripted operator's commands on train scene 0 (shaft_in_hole), replayed: eval's
    executor and a gymnasium loop both stop at the first tick the task succeeds, identically."""
    from stages.common import seeds
    from stages.sim.rollout import rollout
    from stages.sim.teleop import run_episode

    env = gymnasium.make("craft/ShaftInHole-v0", camera_size=8)
    sim = env.unwrapped.sim
    sim.reset(0, split="train")
    operator = sim.task.make_operator(sim, seeds.rng("train", 0, seeds.OPERATOR))
    command = run_episode(sim, operator).arrays()["command"]
    actions = np.c_[command["q"], command["gripper"]].astype(np.float32)  # as collect stores

    def action(k: int) -> np.ndarray:  # past the demo's end: hold its last command
        return actions[min(k, len(actions) - 1)]

    executed = rollout(sim, lambda k, obs, last: np.stack([action(k + i) for i in range(8)]),
                       0, "train")
    assert executed.success
    obs, info = env.reset(seed=0, options={"split": "train"})
    k, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(action(k))
        k += 1
    assert terminated and not truncated and reward == 1.0 and info["success"]
    assert k == len(executed.commands) and info["time_s"] == executed.time_to_success_s
    np.testing.assert_array_equal(obs["robot0_joint_pos"], executed.trace["q"][-1])
    env.close()


def test_the_guides_loop_runs_as_written(tmp_path):
    text = (ROOT / "docs" / "guide.md").read_text(encoding="utf-8")
    section = text.split("## Gymnasium", 1)[1]
    script = tmp_path / "readme_gymnasium.py"
    script.write_text(re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1))
    namespace = runpy.run_path(str(script))
    assert namespace["frame"].shape == (128, 128, 3) and namespace["frame"].dtype == np.uint8


@pytest.mark.parametrize("temporal_ensemble", [0.0, 0.5])
def test_select_action_in_a_gymnasium_loop_gives_craft_evals_trial(checkpoint, tmp_path,
                                                                   temporal_ensemble):
    """``Policy.select_action`` (images at the camera's size, chunks queued or ensembled by the
    policy, the last command remembered) in a plain gymnasium loop reproduces eval's trial."""
    from stages import evaluate
    from stages.policy.checkpoint import load_policy

    config = evaluate.EvalConfig(task="shaft_in_hole", trials=1, seed=1000, videos=0,
                                 max_duration_s=0.4, action_steps=3,
                                 temporal_ensemble=temporal_ensemble)
    (tmp_path / "traces").mkdir()
    evaluate._trial((asdict(config), str(checkpoint), "shaft_in_hole", 1000, False,
                     str(tmp_path)))
    trace = np.load(tmp_path / "traces" / "trial_001000.npz")

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as craft eval runs it
    policy = load_policy(checkpoint)
    env = gymnasium.make("craft/ShaftInHole-v0", camera_size=SIZE, rate_hz=20,
                         max_duration_s=config.max_duration_s)
    obs, info = env.reset(seed=1000)
    policy.reset(1000, action_steps=config.action_steps, temporal_ensemble=temporal_ensemble)
    q, last, done = [], info["command"], False
    while not done:
        action = policy.select_action(obs, last_command=last)
        last = None  # from the second tick on, the policy's own last action is the anchor
        obs, _, terminated, truncated, info = env.step(action)
        q.append(obs["robot0_joint_pos"])
        done = terminated or truncated
    torch.set_num_threads(threads)
    env.close()
    np.testing.assert_array_equal(np.array(q), trace["q"])


def test_select_action_of_a_relative_policy_needs_the_first_command(checkpoint):
    from stages.policy.checkpoint import load_policy

    policy = load_policy(checkpoint)
    policy.reset(0)
    env = gymnasium.make("craft/ShaftInHole-v0", camera_size=SIZE, rate_hz=20)
    obs, _ = env.reset(seed=0)
    with pytest.raises(BadInput, match="last_command"):
        policy.select_action(obs)
    env.close()


def _publish(checkpoint: Path, root: Path):
    """The fixture's checkpoint as a train artifact of the cache at ``root``; its Outcome."""
    import shutil

    from craft_cli.cache.store import Cache

    def publish(config, inputs, out_dir, progress=None, **runtime):
        for f in Path(checkpoint).iterdir():
            shutil.copy(f, out_dir / f.name)
        return out_dir

    return Cache(root).run("train", publish, {"copy": 1})


def test_the_guides_policy_loop_runs_as_written(checkpoint, tmp_path, monkeypatch):
    outcome = _publish(checkpoint, tmp_path / "cache")
    monkeypatch.setenv("CRAFT_CACHE_DIR", str(tmp_path / "cache"))
    text = (ROOT / "docs" / "guide.md").read_text(encoding="utf-8")
    section = text.split("### A trained policy in a loop of your own", 1)[1]
    script = tmp_path / "readme_policy.py"
    script.write_text(re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1))
    namespace = runpy.run_path(str(script), init_globals={"CHECKPOINT": outcome.key[:8]})
    assert namespace["truncated"] or namespace["terminated"]
    assert namespace["action"].shape == (8,)


def test_load_policy_takes_a_cache_key_prefix_or_a_directory(checkpoint, tmp_path, monkeypatch):
    """``craft_cli.api.load_policy`` resolves a train artifact as the CLI does: key prefix (in
    ``$CRAFT_CACHE_DIR``), directory; anything else is BadInput naming the cache."""
    from craft_cli.api import load_policy

    root = tmp_path / "cache"
    outcome = _publish(checkpoint, root)
    monkeypatch.setenv("CRAFT_CACHE_DIR", str(root))
    by_key = load_policy(outcome.key[:8])
    by_dir = load_policy(outcome.path)
    assert by_key.meta == by_dir.meta and by_key.meta["task"] == "shaft_in_hole"
    with pytest.raises(BadInput, match=str(root)):
        load_policy("ffffffff")


def test_a_datasets_env_args_make_its_env_as_robomimics_env_utils_would(tmp_path):
    """robomimic's EnvUtils reads a dataset's env_args: ``type`` 2 (EnvType.GYM_TYPE) makes an
    EnvGym, which calls ``gym.make(env_name, **env_kwargs)``: the task's env, as collected."""
    import json

    import h5py

    from stages import collect, convert

    raw = collect.run(collect.CollectConfig(task="flip_carton", episodes=1, camera_size=16),
                      {}, tmp_path / "raw")
    out = convert.run(convert.ConvertConfig(image_size=16, valid_fraction=0.0), {"raw": raw},
                      tmp_path / "dataset")
    with h5py.File(out, "r") as f:  # convert.run returns the dataset file
        env_args = json.loads(f[schema.DATA].attrs["env_args"])
    assert env_args["type"] == 2 and env_args["env_name"] == "craft/FlipCarton-v0"
    env = gymnasium.make(env_args["env_name"], **env_args["env_kwargs"])
    obs, _ = env.reset(seed=0)
    assert obs["agentview_image"].shape == (16, 16, 3)
    assert env.unwrapped.sim.rate_hz == env_args["rate_hz"]
    env.close()
