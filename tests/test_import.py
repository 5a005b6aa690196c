"""Bring your own data: a file written by robomimic's conventions (no craft attribute, the
recorder's own key names) imported by ``craft convert --from robomimic``, its missing streams
named, trained on by ``craft train`` (an artifact or a plain .hdf5), and the refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import faults_support as fs
import h5py
import numpy as np
import pytest

from craft_cli.cache.files import read_manifest, sha256_file
from stages.common.errors import BadInput
from stages.data import schema
from stages.data.images import resize_images
from stages.data.validate import validate_dataset
from stages.data.writer import DatasetWriter

INSTRUCTION = "insert the peg"
ENV_ARGS = {"env_name": "PegInsert", "type": 1, "env_kwargs": {"control_freq": 20,
                                                                "robots": ["Panda"]}}
MAP = ["--map", "robot0_joint_torque=joint_effort", "--map", "agentview_image=front_rgb"]


def robomimic_file(path: Path, *, tau_ext: bool = False, wrist: bool = False,
                   action_dim: int = 8, env_args: dict | None = ENV_ARGS, masks: bool = True,
                   steps: int = 10, seed: int = 0) -> dict:
    """3 demos of ``steps`` samples as robomimic writes them: /data attrs total + env_args,
    demo attr num_samples only, actions/rewards/dones/states, obs and next_obs under the
    recorder's names, 32x32 images, /mask/train and /mask/valid. Returns the arrays."""
    rng = np.random.default_rng(seed)
    demos = {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if env_args is not None:
            data.attrs["env_args"] = json.dumps(env_args)
        for i in range(3):
            phase = np.linspace(0, 1, steps) + 0.1 * i
            q = 0.3 * np.sin(2 * np.pi * phase[:, None] + np.arange(7)[None])
            obs = {
                "robot0_joint_pos": q,
                "joint_effort": 5 * np.cos(2 * np.pi * phase[:, None]) + np.arange(7)[None],
                "robot0_gripper_qpos": rng.uniform(0, 0.04, (steps, 2)),
                "robot0_eef_pos": rng.normal(size=(steps, 3)),  # float64, as robosuite's
                "robot0_eef_quat": rng.normal(size=(steps, 4)),  # craft has no use for it
                "front_rgb": rng.integers(0, 256, (steps, 32, 32, 3), dtype=np.uint8),
            }
            if tau_ext:
                obs["robot0_tau_ext"] = rng.normal(size=(steps, 7))
            if wrist:
                obs["robot0_eye_in_hand_image"] = rng.integers(0, 256, (steps, 32, 32, 3),
                                                               dtype=np.uint8)
            actions = np.concatenate([q + 0.05, (phase[:, None] > 0.5)], axis=1)[:, :action_dim]
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = steps
            g.create_dataset("actions", data=actions)
            g.create_dataset("states", data=rng.normal(size=(steps, 20)))
            rewards = np.zeros(steps)
            rewards[-1] = 1
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=(rewards > 0).astype(np.int64))
            for group in ("obs", "next_obs"):
                for k, v in obs.items():
                    g.create_dataset(f"{group}/{k}", data=v)
            demos[f"demo_{i}"] = (obs, actions)
        data.attrs["total"] = 3 * steps
        if masks:
            f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_2"]))
            f.create_dataset("mask/valid", data=np.array([b"demo_1"]))
    return demos


def cli(capsys, cache: Path, *args: str) -> tuple[int, str, str]:
    return fs.cli(capsys, "--cache-dir", str(cache), *args)


@pytest.fixture(autouse=True)
def _fast_language(monkeypatch) -> None:
    """Fixed instruction embeddings instead of MiniLM's (its import alone takes ~10 s)."""
    from stages.policy import language

    def embed(texts):
        rng = np.random.default_rng(len(texts))
        v = rng.normal(size=(len(texts), language.EMBED_DIM)).astype(np.float32)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    monkeypatch.setattr(language, "embed_instructions", embed)


def test_import_carries_values_over_and_names_what_is_missing(tmp_path: Path, capsys) -> None:
    source = tmp_path / "mine.hdf5"
    demos = robomimic_file(source)
    cache = tmp_path / "cache"
    code, out, err = cli(capsys, cache, "convert", "--from", "robomimic", str(source), *MAP,
                         "--instruction", INSTRUCTION, "--image-size", "16", "--json")
    assert code == 0, err
    summary = json.loads(out)
    artifact = Path(summary["artifact"])
    missing = ["robot0_eye_in_hand_image", "robot0_joint_vel", "robot0_tau_ext",
               "privileged_object_pose"]
    assert summary["missing_streams"] == missing and summary["masks"] == "file"
    assert summary["obs_left_out"] == ["robot0_eef_quat"]  # read by no craft key: said so
    assert read_manifest(artifact)["stage"] == "convert"  # a convert artifact like any other
    info = validate_dataset(artifact / schema.DATASET_FILE)
    assert info.missing_streams == tuple(missing) and info.cameras == ("agentview_image",)
    assert info.train_demos == ("demo_0", "demo_2") and info.valid_demos == ("demo_1",)
    assert info.image_size == 16 and info.env_args["rate_hz"] == 20.0  # env_kwargs.control_freq
    with h5py.File(artifact / schema.DATASET_FILE) as f:
        assert json.loads(f["data"].attrs["missing_streams"]) == missing
        assert "obs/robot0_joint_vel" not in f["stats"] and "obs/robot0_joint_pos" in f["stats"]
        for name, (obs, actions) in demos.items():
            g = f[f"data/{name}"]
            assert sorted(g["obs"]) == ["agentview_image", "robot0_eef_pos",
                                        "robot0_gripper_qpos", "robot0_joint_pos",
                                        "robot0_joint_torque"]
            np.testing.assert_array_equal(g["actions"][()], actions.astype(np.float32))
            for craft_key, own in [("robot0_joint_pos", "robot0_joint_pos"),
                                   ("robot0_joint_torque", "joint_effort"),
                                   ("robot0_eef_pos", "robot0_eef_pos")]:
                np.testing.assert_array_equal(g[f"obs/{craft_key}"][()],
                                              obs[own].astype(np.float32))
            np.testing.assert_array_equal(g["obs/agentview_image"][()],
                                          resize_images(obs["front_rgb"], 16))
            np.testing.assert_allclose(g["timestamps"][()], np.arange(10) / 20.0)
            assert g.attrs["instruction"] == INSTRUCTION and g.attrs["task"] == "PegInsert"
            assert list(g["rewards"][()]) == [0] * 9 + [1]
    # printed too, before the artifact path
    code, out, _ = cli(capsys, cache, "convert", "--from", "robomimic", str(source), *MAP,
                       "--instruction", INSTRUCTION, "--image-size", "16")
    assert code == 0 and out.splitlines()[-1] == str(artifact)
    assert f"missing_streams: {', '.join(missing)}" in out
    # the file's content keys the artifact: the same bytes hit, changed bytes convert again
    robomimic_file(source, tau_ext=True)
    code, out, _ = cli(capsys, cache, "convert", "--from", "robomimic", str(source), *MAP,
                       "--instruction", INSTRUCTION, "--image-size", "16", "--json")
    again = json.loads(out)
    assert code == 0 and Path(again["artifact"]) != artifact
    assert "robot0_tau_ext" not in again["missing_streams"]
    manifest = read_manifest(Path(again["artifact"]))
    assert manifest["inputs"]["robomimic"]["key"] == "sha256:" + sha256_file(source)


def test_train_on_an_import_and_on_a_plain_file(tmp_path: Path, capsys) -> None:
    source = tmp_path / "mine.hdf5"
    robomimic_file(source, masks=False)  # no masks: convert's seeded split
    cache = tmp_path / "cache"
    # the robomimic file itself: the error names the command that makes it a craft dataset
    code, _, err = cli(capsys, cache, "train", str(source))
    assert code == 2 and "a robomimic-style file" in err
    assert f"craft convert --from robomimic {source}" in err
    code, out, err = cli(capsys, cache, "convert", "--from", "robomimic", str(source), *MAP,
                         "--instruction", INSTRUCTION, "--image-size", "16", "--json")
    assert code == 0, err
    imported = Path(json.loads(out)["artifact"])
    assert json.loads(out)["masks"] == "seeded"
    # torque present, one camera: the craft variant trains (a tiny run)
    code, out, err = cli(capsys, cache, "train", str(imported), "--variant", "craft",
                         "--steps", "2", "--json")
    assert code == 0, err
    trained = Path(json.loads(out)["artifact"])
    config = json.loads((trained / "config.json").read_text())
    assert config["model"]["cameras"] == ["agentview_image"]
    # a variant that needs a stream the import lacks: refused before any work, named
    code, _, err = cli(capsys, cache, "train", str(imported), "--variant", "privileged")
    assert code == 2
    assert fs.one_error_line(err) == (
        f"error: variant privileged needs obs 'privileged_object_pose', which {imported} lacks "
        "(missing streams: robot0_eye_in_hand_image, robot0_joint_vel, robot0_tau_ext, "
        "privileged_object_pose)")
    assert not (cache / ".work").exists() or not any((cache / ".work").iterdir())
    # pretraining's auxiliary target (on by default) is simulator state: the fix is named
    code, _, err = cli(capsys, cache, "pretrain", str(imported))
    assert code == 2 and "aux_pose_weight = 0 (--aux-pose-weight 0) pretrains without it" in err
    code, out, err = cli(capsys, cache, "pretrain", str(imported), "--aux-pose-weight", "0",
                         "--steps", "1", "--json")
    assert code == 0, err
    # a plain .hdf5 that passes the validator: its content hash keys the run
    plain = tmp_path / "elsewhere" / "data.hdf5"
    plain.parent.mkdir()
    shutil.copy(imported / schema.DATASET_FILE, plain)
    code, out, err = cli(capsys, cache, "train", str(plain), "--variant", "base", "--steps", "1",
                         "--json")
    assert code == 0, err
    manifest = read_manifest(Path(json.loads(out)["artifact"]))
    assert manifest["inputs"]["dataset"] == {"key": "sha256:" + sha256_file(plain),
                                             "path": str(plain)}


def test_a_variant_needing_a_missing_stream_is_refused(tmp_path: Path, capsys) -> None:
    """The craft variant on a dataset without joint torque (a plain file and the stage)."""
    from stages.train import TrainConfig, run

    path = tmp_path / "no_torque.hdf5"
    missing = ("robot0_eye_in_hand_image", "robot0_joint_torque")
    _write(path, missing)
    code, _, err = cli(capsys, tmp_path / "cache", "train", str(path), "--variant", "craft")
    assert code == 2 and fs.one_error_line(err) == (
        f"error: variant craft needs obs 'robot0_joint_torque', which {path} lacks "
        "(missing streams: robot0_eye_in_hand_image, robot0_joint_torque)")
    with pytest.raises(BadInput, match="variant force needs obs 'robot0_joint_torque'"):
        run(TrainConfig(variant="force", steps=1), {"dataset": path}, tmp_path / "out")


@pytest.mark.parametrize("content, says", [
    (b"not an hdf5 file\n", "not an HDF5 file or truncated"),
    (None, "not an HDF5 file or truncated"),  # a truncated dataset
    ("robomimic", "a robomimic-style file"),  # not imported first: the command is named
    ("absent", "DATASET data.hdf5: no such file"),
])
def test_train_refuses_a_file_that_is_not_a_dataset(tmp_path: Path, capsys, monkeypatch,
                                                     content, says) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / ("not_hdf5.txt" if isinstance(content, bytes) else "data.hdf5")
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is None:
        _write(tmp_path / "whole.hdf5", ())
        path.write_bytes((tmp_path / "whole.hdf5").read_bytes()[:5000])
    elif content == "robomimic":
        robomimic_file(path)
    code, _, err = cli(capsys, tmp_path / "cache", "train",
                       path.name if content == "absent" else str(path))
    assert code == 2 and says in fs.one_error_line(err)
    assert not (tmp_path / "cache").exists()  # refused before the cache is touched


@pytest.mark.parametrize("kwargs, args, says", [
    ({"action_dim": 7}, [], "demo_0: actions are 7 wide; craft's policies take 8"),
    ({}, ["--no-instruction"], "demo_0 carries no instruction; pass --instruction TEXT"),
    ({"env_args": None}, [], "no policy rate"),
    ({}, ["--map", "robot0_joint_torque=effort"], "demo_0 has no obs 'effort'"),
    ({}, ["--map", "torque=joint_effort"], "'torque' is no craft obs key"),
    ({}, ["--map", "robot0_joint_torque"], "expected KEY=OBSKEY"),
])
def test_import_refuses_what_craft_cannot_use(tmp_path: Path, capsys, kwargs, args,
                                              says) -> None:
    source = tmp_path / "mine.hdf5"
    robomimic_file(source, **kwargs)
    extra = [a for a in args if a != "--no-instruction"]
    instruction = [] if "--no-instruction" in args else ["--instruction", INSTRUCTION]
    code, _, err = cli(capsys, tmp_path / "cache", "convert", "--from", "robomimic",
                       str(source), *MAP[2:], *extra, *instruction)
    assert code == 2 and says in fs.one_error_line(err)
    assert not (tmp_path / "cache").exists()  # refused before any work


def test_import_options_are_refused_for_a_collect_artifact(tmp_path: Path, capsys) -> None:
    code, _, err = cli(capsys, tmp_path / "cache", "convert", "somewhere", *MAP[:2])
    assert code == 2 and "--map: for --from robomimic" in fs.one_error_line(err)


def _write(path: Path, missing: tuple[str, ...]) -> None:
    """A small craft dataset lacking ``missing`` (2 demos x 6 steps, 16 px)."""
    rng = np.random.default_rng(0)
    with DatasetWriter(path, missing) as w:
        w.set_env_args({"task": "t", "rate_hz": 10.0})
        for i in range(2):
            obs = {k: rng.integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)
                   for k in schema.cameras(missing)}
            obs |= {k: rng.normal(size=(6, d)) for k, d in schema.lowdim_keys(missing).items()}
            w.add_demo(schema.demo_name(i), obs, rng.normal(size=(6, 8)), np.arange(6) / 10,
                       {"task": "t", "instruction": "x", "seed": i, "success": True,
                        "operator": "o"})


def test_the_validator_holds_the_missing_streams_to_their_word(tmp_path: Path) -> None:
    path = tmp_path / "d.hdf5"
    _write(path, ("robot0_tau_ext",))
    assert validate_dataset(path).missing_streams == ("robot0_tau_ext",)
    for attr, says in [(["robot0_joint_pos"], "required"),
                       (["agentview_image", "robot0_eye_in_hand_image"], "both cameras"),
                       ([], "missing key 'obs/robot0_tau_ext'")]:
        bad = tmp_path / "bad.hdf5"
        shutil.copy(path, bad)
        with h5py.File(bad, "r+") as f:
            f["data"].attrs["missing_streams"] = json.dumps(attr)
        with pytest.raises(BadInput, match=says):
            validate_dataset(bad)
    with h5py.File(bad, "r+") as f:  # named missing, yet there
        f["data"].attrs["missing_streams"] = json.dumps(["robot0_tau_ext", "robot0_joint_vel"])
    with pytest.raises(BadInput, match="holds 'obs/robot0_joint_vel', which /data attr"):
        validate_dataset(bad)
    # a version-2 file (before optional streams) lacks none and still reads
    full = tmp_path / "full.hdf5"
    _write(full, ())
    with h5py.File(full, "r+") as f:
        f["data"].attrs["schema_version"] = 2
        del f["data"].attrs["missing_streams"]
    assert validate_dataset(full).missing_streams == ()


def _as_text(key: str):
    def edit(f: h5py.File) -> None:
        values = f[f"data/demo_0/{key}"][()]
        del f[f"data/demo_0/{key}"]
        f[f"data/demo_0/{key}"] = np.array([[f"{v:.6f}" for v in row] for row in values],
                                           dtype="S12")
    return edit


def _zero_images(f: h5py.File) -> None:
    for i in range(3):
        del f[f"data/demo_{i}/obs/front_rgb"]
        f[f"data/demo_{i}/obs/front_rgb"] = np.zeros((10, 0, 0, 3), np.uint8)


def _not_utf8(f: h5py.File) -> None:  # the demos carry their instructions, one not UTF-8
    for i in range(3):
        f[f"data/demo_{i}"].attrs["instruction"] = INSTRUCTION
    f["data/demo_1"].attrs["instruction"] = np.bytes_(b"\xff\xfe bad")


def _rate(value: float):
    def edit(f: h5py.File) -> None:
        env = json.loads(f["data"].attrs["env_args"])
        f["data"].attrs["env_args"] = json.dumps({**env, "env_kwargs": {
            **env["env_kwargs"], "control_freq": value}})
    return edit


@pytest.mark.parametrize("edit, says", [
    (_as_text("actions"), "demo_0: 'actions' holds |S12, expected numbers"),
    (_zero_images, "expected uint8 (10, H, W, 3) with H, W >= 1"),
    (_not_utf8, "demo_1: its instruction is not UTF-8 text (byte 0: b'\\xff')"),
    (_rate(1e300), "env_args' rate 1e+300 is not a rate in [0.1, 500] Hz"),
    (_rate(1e-300), "env_args' rate 1e-300 is not a rate in [0.1, 500] Hz"),
])
def test_import_refuses_values_it_would_have_to_guess(tmp_path: Path, capsys, edit,
                                                      says) -> None:
    """What the import took before and made up a value for: actions re-read from text, black
    frames of 0 x 0 images, the repr of bytes as the instruction, a rate of 1e300 Hz."""
    source = tmp_path / "mine.hdf5"
    robomimic_file(source)
    with h5py.File(source, "r+") as f:
        edit(f)
    instruction = [] if edit is _not_utf8 else ["--instruction", INSTRUCTION]
    code, _, err = cli(capsys, tmp_path / "cache", "convert", "--from", "robomimic",
                       str(source), *MAP[2:], *instruction)
    assert code == 2 and says in fs.one_error_line(err), err
    assert not (tmp_path / "cache").exists()
