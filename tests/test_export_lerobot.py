"""craft export lerobot: a craft dataset as a LeRobotDataset v3.0 directory, read back (with
pyarrow and PyAV, through stages.data.interop.lerobot_read.read_lerobot) against the source HDF5."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_support import craft, last_line

from stages.data import schema
from stages.data.interop import lerobot, lerobot_format, lerobot_read
from stages.data.writer import DatasetWriter

pa = pytest.importorskip("pyarrow")  # the extra craft[lerobot] (in dev)
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

FPS = 20
SIZE = 64
LENGTHS = (7, 12, 9)  # demo_0, demo_1, demo_2
SPLITS = ("train", "valid", "train")  # so the export's order is demo_0, demo_2, demo_1
INSTRUCTIONS = ("insert the shaft into the hole", "insert the usb plug", "insert the usb plug")
ORDER = ("demo_0", "demo_2", "demo_1")
FRAME_MAE = 3.0  # [0..255] mean absolute error of a decoded frame; a neighbour frame is > 20


def _frames(demo: int, n: int, camera: int) -> np.ndarray:
    """uint8 [n, SIZE, SIZE, 3] frames that tell every (demo, frame, camera) apart: brightness
    steps 16 a frame, a block at a column given by the demo, smooth gradients (yuv420p keeps
    them), the second camera mirrored."""
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    out = np.empty((n, SIZE, SIZE, 3), np.uint8)
    for k in range(n):
        img = np.empty((SIZE, SIZE, 3))
        img[..., 0] = 30 + 16 * k + 40 * xx / SIZE
        img[..., 1] = 200 - 12 * k - 50 * yy / SIZE
        img[..., 2] = 60 + 25 * demo + 30 * camera
        x = 8 + 16 * demo
        img[8:24, x:x + 16] = (230, 40 + 60 * camera, 120)
        out[k] = np.clip(img, 0, 255)[:, ::-1] if camera else np.clip(img, 0, 255)
    return out


def make_craft_dataset(path: Path) -> Path:
    """Three demos of different lengths, two instructions, demo_1 valid, at FPS Hz."""
    rng = np.random.default_rng(7)
    with DatasetWriter(path) as w:
        w.set_env_args({"task": "shaft_in_hole", "rate_hz": float(FPS), "image_size": SIZE,
                        "instruction": INSTRUCTIONS[0], "instructions": sorted(set(INSTRUCTIONS))})
        for i, n in enumerate(LENGTHS):
            obs = {k: rng.normal(size=(n, d)).astype(np.float32)
                   for k, d in schema.OBS_LOWDIM_KEYS.items()}
            for c, key in enumerate(schema.OBS_IMAGE_KEYS):
                obs[key] = _frames(i, n, c)
            actions = rng.normal(size=(n, schema.ACTION_DIM)).astype(np.float32)
            w.add_demo(schema.demo_name(i), obs, actions, np.arange(n) / FPS,
                       {"task": "shaft_in_hole", "instruction": INSTRUCTIONS[i], "seed": 100 + i,
                        "success": i != 2, "operator": "scripted"}, split=SPLITS[i])
    return path


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return make_craft_dataset(tmp_path_factory.mktemp("craft") / "dataset.hdf5")


@pytest.fixture(scope="module")
def exported(source: Path, tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("export") / "lerobot"
    result = craft("export", "lerobot", str(source), "--out", str(out))
    assert result.exit_code == 0, result.output
    return out, result


def _demo(f: h5py.File, name: str) -> dict[str, np.ndarray]:
    g = f[f"data/{name}"]
    d = {k: g[f"obs/{k}"][()] for k in (*schema.OBS_LOWDIM_KEYS, *schema.OBS_IMAGE_KEYS)}
    d.update(actions=g["actions"][()], timestamps=g["timestamps"][()],
             rewards=g["rewards"][()], dones=g["dones"][()])
    return d


def check_round_trip(source: Path, out: Path) -> lerobot_read.LeRobotData:
    """Everything read back from ``out`` equals the source (frames within FRAME_MAE, each the
    nearest of all the source's frames of its camera to the one it should be)."""
    back = lerobot_read.read_lerobot(out)
    assert back.fps == FPS and [e.index for e in back.episodes] == [0, 1, 2]
    with h5py.File(source) as f:
        demos = {name: _demo(f, name) for name in ORDER}
    every = {key: np.concatenate([demos[n][key] for n in ORDER]).astype(np.int16)
             for key in schema.OBS_IMAGE_KEYS}
    start = 0
    for ep, (episode, name) in enumerate(zip(back.episodes, ORDER, strict=True)):
        demo, n = demos[name], len(demos[name]["actions"])
        i = int(name.rsplit("_", 1)[1])
        assert episode.length == n and episode.meta["craft/demo"] == name
        assert episode.meta["craft/split"] == SPLITS[i]
        assert episode.tasks == [INSTRUCTIONS[i]]
        assert [back.tasks[t] for t in episode.data["task_index"]] == [INSTRUCTIONS[i]] * n
        assert (episode.meta["dataset_from_index"], episode.meta["dataset_to_index"]) == \
            (start, start + n)
        data = episode.data
        np.testing.assert_array_equal(data["index"], np.arange(start, start + n))
        np.testing.assert_array_equal(data["frame_index"], np.arange(n))
        np.testing.assert_array_equal(data["episode_index"], np.full(n, ep))
        np.testing.assert_array_equal(data["timestamp"], demo["timestamps"].astype(np.float32))
        for feature, parts in lerobot_format.layout(lerobot_format.FEATURES).items():
            width = len(lerobot_format.names_of(parts))
            assert data[feature].dtype == np.float32 and data[feature].shape == (n, width)
            np.testing.assert_array_equal(data[feature], np.concatenate(
                [demo[craft_key] for craft_key, _ in parts], axis=1))
        np.testing.assert_array_equal(data["action"], demo["actions"])
        np.testing.assert_array_equal(data["next.reward"], demo["rewards"])
        np.testing.assert_array_equal(data["next.done"], demo["dones"].astype(bool))
        for craft_key, key in lerobot_format.CAMERAS.items():
            got = episode.frames[key]
            assert got.shape == (n, SIZE, SIZE, 3) and got.dtype == np.uint8
            err = np.abs(got.astype(np.int16) - demo[craft_key]).mean(axis=(1, 2, 3))
            assert err.max() < FRAME_MAE, (name, key, err)
            nearest = [int(np.abs(every[craft_key] - g).mean(axis=(1, 2, 3)).argmin())
                       for g in got.astype(np.int16)]
            assert nearest == list(range(start, start + n)), (name, key)
        start += n
    return back


def test_export_writes_lerobot_v3_and_reads_back(source: Path, exported) -> None:
    out, result = exported
    assert last_line(result.stdout) == str(out.absolute())
    assert "episodes: 3" in result.stdout and "splits: train 0:2, valid 2:3" in result.stdout
    assert not list(out.parent.glob(f".{out.name}.*"))  # the temp dir was renamed away
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/craft.json", "meta/episodes/chunk-000/file-000.parquet", "meta/info.json",
        "meta/stats.json", "meta/tasks.parquet",
        "videos/observation.images.agentview/chunk-000/file-000.mp4",
        "videos/observation.images.eye_in_hand/chunk-000/file-000.mp4",
    ]
    back = check_round_trip(source, out)

    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "panda"
    assert info["fps"] == FPS and isinstance(info["fps"], int)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == \
        (3, sum(LENGTHS), 2)
    assert info["splits"] == {"train": "0:2", "valid": "2:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == \
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert (info["chunks_size"], info["data_files_size_in_mb"],
            info["video_files_size_in_mb"]) == (1000, 100, 200)
    ft = info["features"]
    shapes = {k: v["shape"] for k, v in ft.items()}
    assert shapes == {
        "observation.images.agentview": [SIZE, SIZE, 3],
        "observation.images.eye_in_hand": [SIZE, SIZE, 3],
        "observation.state": [9], "observation.velocity": [7], "observation.effort": [7],
        "observation.tau_ext": [7], "observation.eef_pos": [3],
        "observation.privileged_object_pose": [9], "action": [8],
        "next.reward": [1], "next.done": [1],
        "timestamp": [1], "frame_index": [1], "episode_index": [1], "index": [1],
        "task_index": [1],
    }
    # the arm's joints, then the fingers': LeRobot's policies read the gripper in the state
    assert ft["observation.state"]["names"] == [*(f"panda_joint{i}" for i in range(1, 8)),
                                                "panda_finger_joint1", "panda_finger_joint2"]
    assert ft["action"]["names"][-1] == "gripper" and ft["timestamp"]["dtype"] == "float32"
    for key in lerobot_format.CAMERAS.values():
        assert ft[key]["dtype"] == "video"
        assert ft[key]["names"] == ["height", "width", "channels"]
        assert ft[key]["info"] == {
            "video.height": SIZE, "video.width": SIZE, "video.codec": "h264",
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
            "video.channels": 3, "has_audio": False}

    # the files as LeRobot reads them: tasks as the index, episodes with video time ranges
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == [INSTRUCTIONS[0], INSTRUCTIONS[1]]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ends = np.cumsum([0, *(LENGTHS[int(n[-1])] for n in ORDER)])
    for ep, row in enumerate(rows):
        assert row["episode_index"] == ep and row["length"] == ends[ep + 1] - ends[ep]
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        for key in lerobot_format.CAMERAS.values():
            assert (row[f"videos/{key}/chunk_index"], row[f"videos/{key}/file_index"]) == (0, 0)
            assert row[f"videos/{key}/from_timestamp"] == pytest.approx(ends[ep] / FPS)
            assert row[f"videos/{key}/to_timestamp"] == pytest.approx(ends[ep + 1] / FPS)
        assert row["stats/action/count"] == [ends[ep + 1] - ends[ep]]
        assert np.shape(row["stats/observation.images.agentview/mean"]) == (3, 1, 1)
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 9)
    assert data.column("index").to_pylist() == list(range(sum(LENGTHS)))

    # stats over every episode: vectors per dimension, images per channel in [0, 1]
    stats = json.loads((out / "meta/stats.json").read_text())
    with h5py.File(source) as f:
        q = np.concatenate([np.concatenate([f[f"data/{n}/obs/robot0_joint_pos"][()],
                                            f[f"data/{n}/obs/robot0_gripper_qpos"][()]], 1)
                            for n in ORDER])
        img = np.concatenate([f[f"data/{n}/obs/agentview_image"][()] for n in ORDER])
    st = stats["observation.state"]
    np.testing.assert_allclose(st["mean"], q.astype(np.float64).mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(st["std"], q.astype(np.float64).std(axis=0), rtol=1e-12)
    np.testing.assert_array_equal(st["min"], q.min(axis=0))
    assert st["count"] == [sum(LENGTHS)] and len(st["q50"]) == 9
    si = stats["observation.images.agentview"]
    assert np.shape(si["mean"]) == (3, 1, 1) and si["count"] == [sum(LENGTHS)]
    np.testing.assert_allclose(np.ravel(si["mean"]), (img / 255.0).mean(axis=(0, 1, 2)),
                               rtol=1e-12)
    np.testing.assert_allclose(np.ravel(si["max"]), img.max(axis=(0, 1, 2)) / 255.0)
    assert back.meta.stats is not None and back.meta.stats["action"]["mean"].shape == (8,)


def test_episodes_spread_over_files_read_back(source: Path, tmp_path: Path) -> None:
    """Size limits of 0 MB: one data and one video file per episode (chunk-000/file-00i), as
    a large dataset spreads; the reader follows the episodes parquet's indices."""
    out = tmp_path / "spread"
    summary = lerobot.export_lerobot(source, out, data_files_size_in_mb=0,
                                     video_files_size_in_mb=0)
    assert (summary.episodes, summary.frames) == (3, sum(LENGTHS))
    for key in ("data", f"videos/{lerobot_format.CAMERAS['agentview_image']}"):
        assert sorted(p.name for p in (out / key / "chunk-000").iterdir()) == \
            [f"file-00{i}.{'parquet' if key == 'data' else 'mp4'}" for i in range(3)]
    back = check_round_trip(source, out)
    assert [e.meta["data/file_index"] for e in back.episodes] == [0, 1, 2]
    assert all(e.meta["videos/observation.images.eye_in_hand/from_timestamp"] == 0.0
               for e in back.episodes)
    one = lerobot_read.read_lerobot(out, episodes=[2], decode_video=False)
    assert [e.index for e in one.episodes] == [2] and not one.episodes[0].frames


def test_av1_json_and_force(source: Path, exported, tmp_path: Path) -> None:
    out, _ = exported
    again = craft("export", "lerobot", str(source), "--out", str(out))
    assert again.exit_code == 2 and again.stdout == ""
    assert again.stderr.startswith("error: --out ") and "--force" in again.stderr
    assert len(again.stderr.splitlines()) == 1

    import av

    codec = "av1" if "libsvtav1" in av.codecs_available else "h264"  # not in every PyAV
    target = tmp_path / codec  # a previous export (it holds meta/info.json): --force replaces it
    (target / "meta").mkdir(parents=True)
    (target / "meta/info.json").write_text("{}")
    (target / "stale.txt").write_text("replaced")
    result = craft("--json", "export", "lerobot", str(source), "--out", str(target),
                   "--codec", codec, "--crf", "20", "--force")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["out"] == str(target.absolute()) and summary["codec"] == codec
    assert (summary["episodes"], summary["frames"], summary["fps"]) == (3, sum(LENGTHS), FPS)
    assert not (target / "stale.txt").exists()
    info = json.loads((target / "meta/info.json").read_text())
    assert info["features"]["observation.images.agentview"]["info"]["video.codec"] == codec
    check_round_trip(source, target)


@dataclass(frozen=True)
class _CopyConfig:
    source: str


def test_dataset_by_artifact_dir_and_key_prefix(source: Path, tmp_path: Path) -> None:
    from craft_cli.cache.store import Cache

    def copy(config, inputs, out_dir, progress=None):
        shutil.copy(config.source, out_dir / schema.DATASET_FILE)
        return out_dir

    cache = tmp_path / "cache"
    artifact = Cache(cache).run("convert", copy, _CopyConfig(str(source))).path
    for i, ref in enumerate((str(artifact), artifact.name[:8])):
        out = tmp_path / f"by-ref-{i}"
        result = craft("--cache-dir", str(cache), "export", "lerobot", ref, "--out", str(out))
        assert result.exit_code == 0, result.output
        assert json.loads((out / "meta/craft.json").read_text())["source"] == \
            str(artifact / schema.DATASET_FILE)
    inside = craft("--cache-dir", str(cache), "export", "lerobot", str(artifact),
                   "--out", str(artifact / "lerobot"))
    assert inside.exit_code == 2 and "inside the convert artifact" in inside.stderr


def test_bad_input_exits_2_with_one_line(source: Path, tmp_path: Path, monkeypatch) -> None:
    missing = craft("--cache-dir", str(tmp_path / "cache"), "export", "lerobot",
                    str(tmp_path / "nothing.hdf5"), "--out", str(tmp_path / "o"))
    assert missing.exit_code == 2 and len(missing.stderr.splitlines()) == 1
    assert missing.stderr.startswith("error: DATASET ") and "no such artifact" in missing.stderr
    not_h5 = tmp_path / "notes.hdf5"
    not_h5.write_text("not hdf5")
    bad = craft("export", "lerobot", str(not_h5), "--out", str(tmp_path / "o"))
    assert bad.exit_code == 2 and "not an HDF5 file" in bad.stderr
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    onto = craft("export", "lerobot", str(source), "--out", str(a_file))
    assert onto.exit_code == 2 and "exists and is not a directory" in onto.stderr
    codec = craft("export", "lerobot", str(source), "--out", str(tmp_path / "o"),
                  "--codec", "vp9")
    assert codec.exit_code == 2 and "unknown codec 'vp9'; known: h264, av1" in codec.stderr
    assert not (tmp_path / "o").exists()

    odd = tmp_path / "odd.hdf5"  # a rate LeRobot cannot say (its fps is an integer)
    shutil.copy(source, odd)
    with h5py.File(odd, "r+") as f:
        env = json.loads(f["data"].attrs["env_args"])
        f["data"].attrs["env_args"] = json.dumps({**env, "rate_hz": 12.5})
    rate = craft("export", "lerobot", str(odd), "--out", str(tmp_path / "o"))
    assert rate.exit_code == 2 and "12.5 Hz is not a whole number" in rate.stderr
    with h5py.File(odd, "r+") as f:  # a whole rate the timestamps are not on
        f["data"].attrs["env_args"] = json.dumps({**env, "rate_hz": 10})
    clock = craft("export", "lerobot", str(odd), "--out", str(tmp_path / "o"))
    assert clock.exit_code == 2 and "demo_0: timestamps are not on the 10 Hz clock" in clock.stderr
    home = craft("export", "lerobot", str(odd), "--out", str(tmp_path), "--force")
    assert home.exit_code == 2 and odd.is_file()
    assert "--force replaces a previous LeRobot export (a directory holding meta/info.json)" \
        in home.stderr
    assert not list(tmp_path.glob(".o.*")) and not (tmp_path / "o").exists()

    monkeypatch.setitem(sys.modules, "av", None)  # `import av` raises ImportError
    no_av = craft("export", "lerobot", str(source), "--out", str(tmp_path / "o"))
    assert no_av.exit_code == 2
    assert no_av.stderr == ("error: craft export lerobot needs pyarrow and av: "
                            "pip install 'craft[lerobot]'\n")


def test_the_mapping_covers_the_schema() -> None:
    assert set(lerobot_format.FEATURES) == set(schema.OBS_LOWDIM_KEYS)
    assert set(lerobot_format.CAMERAS) == set(schema.OBS_IMAGE_KEYS)
    assert all(len(names) == schema.OBS_LOWDIM_KEYS[k]
               for k, (_, names) in lerobot_format.FEATURES.items())
    assert len(lerobot_format.ACTION_NAMES) == schema.ACTION_DIM


def test_export_help_names_the_options() -> None:
    group = craft("export", "--help")
    assert group.exit_code == 0 and "lerobot" in group.stdout
    sub = craft("export", "lerobot", "--help")
    assert sub.exit_code == 0
    for option in ("--out", "--codec", "--crf", "--force", "--json", "--cache-dir"):
        assert option in sub.stdout


def test_a_failed_write_leaves_nothing(source: Path, tmp_path: Path, monkeypatch) -> None:
    """A full disk late in the export (the videos and data already written): exit 1 naming
    --out, which does not exist; the temp directory beside it is gone."""
    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(lerobot, "write_tasks", full)
    out = tmp_path / "full"
    result = craft("export", "lerobot", str(source), "--out", str(out))
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.exit_code == 1 and errors == [result.stderr.splitlines()[-1]]
    assert errors[0].startswith(f"error: writing {out}: ") and "No space" in errors[0]
    assert list(tmp_path.iterdir()) == []
