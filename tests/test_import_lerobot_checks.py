"""craft convert --from lerobot checks a directory against its own content: where the fingers
are, paths that lead out of it, an fps its timestamps do not keep, frames of another shape,
files that cannot be decoded. Each refusal is exit 2 with one line, and nothing published."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from lerobot_support import (  # noqa: F401  (source, exported: fixtures, by name)
    assert_same,
    convert,
    edit_info,
    exported,
    read,
    source,
)
from test_export_lerobot import SIZE

from stages.data import schema
from stages.data.interop import lerobot_format

pa = pytest.importorskip("pyarrow")  # the extra craft[lerobot] (in dev)
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")


def _split_state(directory: Path, gripper: bool) -> None:
    """observation.state cut to the arm's 7 joints, the fingers moved to observation.gripper
    (craft's exports before the state held them) or dropped."""
    data = directory / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    state = np.asarray(table.column("observation.state").to_pylist(), np.float32)
    i = table.column_names.index("observation.state")

    def column(values: np.ndarray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), pa.float32()),
                                                 values.shape[1])

    table = table.set_column(i, "observation.state", column(state[:, :7]))
    info = json.loads((directory / lerobot_format.INFO_PATH).read_text())
    ft = info["features"]
    ft["observation.state"] = {**ft["observation.state"], "shape": [7],
                               "names": ft["observation.state"]["names"][:7]}
    if gripper:
        table = table.append_column("observation.gripper", column(state[:, 7:]))
        ft["observation.gripper"] = {"dtype": "float32", "shape": [2],
                                     "names": list(lerobot_format.FINGER_JOINTS)}
    pq.write_table(table, data)
    (directory / lerobot_format.INFO_PATH).write_text(json.dumps(info))


def test_the_fingers_come_from_the_state_or_an_older_export(
    source: Path, exported: Path, tmp_path: Path
) -> None:
    """A 9-wide observation.state is q then the fingers (the round trip above); a state of the
    arm's joints alone, with the fingers in observation.gripper (an export of before), gives
    the same dataset; without the fingers anywhere the gripper is a missing stream."""
    want = read(source)
    for gripper in (True, False):
        directory = tmp_path / f"lerobot-{gripper}"
        shutil.copytree(exported, directory)
        _split_state(directory, gripper)
        code, summary, err = convert(tmp_path / "cache", directory, "--image-size", str(SIZE))
        assert code == 0, err
        got = read(Path(summary["artifact"]) / schema.DATASET_FILE)
        if gripper:
            assert summary["missing_streams"] == []
            assert_same(got, want)
        else:
            assert summary["missing_streams"] == ["robot0_gripper_qpos"]
            for name, (arrays, _) in want["demos"].items():
                back = got["demos"][name][0]
                np.testing.assert_array_equal(back["obs/robot0_joint_pos"],
                                              arrays["obs/robot0_joint_pos"])
                assert "obs/robot0_gripper_qpos" not in back


@pytest.mark.parametrize("key, template", [
    ("data_path", "../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
    ("data_path", "/tmp/outside/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
    ("video_path", "../outside/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"),
])
def test_a_path_out_of_the_directory_is_refused(
    exported: Path, tmp_path: Path, key: str, template: str
) -> None:
    """info.json's path templates name files inside the directory: one that leads out would be
    read from where the directory's content key does not look (a stale hit after it changed)."""
    directory = tmp_path / "lerobot"
    shutil.copytree(exported, directory)
    outside = tmp_path / "outside"
    shutil.copytree(directory / ("data" if key == "data_path" else "videos"), outside)
    edit_info(directory, lambda i: i.update({key: template}))
    code, _, err = convert(tmp_path / "cache", directory, "--image-size", str(SIZE))
    assert code == 2 and f"info.json's {key}" in err and "leads outside the directory" in err
    assert not (tmp_path / "cache" / "convert").exists() or not any(
        (tmp_path / "cache" / "convert").iterdir())


@pytest.mark.parametrize("fps, says", [
    (10, "info.json's fps is 10, but its timestamps advance at 20 Hz"),
    (20.5, "info.json's fps is 20.5, but its timestamps advance at 20 Hz"),
    (1e12, "fps 1000000000000.0 is not a rate in [0.1, 500] Hz"),
])
def test_an_fps_the_timestamps_do_not_keep_is_refused(
    exported: Path, tmp_path: Path, fps: float, says: str
) -> None:
    directory = tmp_path / "lerobot"
    shutil.copytree(exported, directory)
    edit_info(directory, lambda i: i.update(fps=fps))
    code, _, err = convert(tmp_path / "cache", directory, "--image-size", str(SIZE))
    assert code == 2 and says in err, err


def test_frames_that_are_not_the_declared_shape_are_refused(exported: Path, tmp_path: Path
                                                           ) -> None:
    directory = tmp_path / "lerobot"
    shutil.copytree(exported, directory)
    big = 2 * SIZE
    edit_info(directory, lambda i: [i["features"][k].update(shape=[big, big, 3])
                                     for k in lerobot_format.CAMERAS.values()])
    code, _, err = convert(tmp_path / "cache", directory, "--image-size", str(SIZE))
    assert code == 2, err
    assert f"are {SIZE}x{SIZE}x3, info.json's features say {big}x{big}x3" in err


@pytest.mark.parametrize("damage", ["empty mp4", "truncated mp4", "garbled mp4",
                                    "garbled parquet"])
def test_a_file_that_cannot_be_decoded_is_named(exported: Path, tmp_path: Path,
                                                damage: str) -> None:
    """Damage the metadata does not show, found when the frames or rows are read: one line
    naming the directory and the decoder's complaint, exit 2, nothing published."""
    directory = tmp_path / "lerobot"
    shutil.copytree(exported, directory)
    if damage.endswith("mp4"):
        victim = next((directory / "videos").rglob("*.mp4"))
        raw = victim.read_bytes()
        victim.write_bytes({"empty mp4": b"", "truncated mp4": raw[:len(raw) // 3],
                            "garbled mp4": raw[:64] + bytes(len(raw) - 64)}[damage])
    else:
        victim = directory / "data/chunk-000/file-000.parquet"
        raw = bytearray(victim.read_bytes())
        raw[8:len(raw) // 2] = bytes(len(raw) // 2 - 8)  # the pages; the footer stays
        victim.write_bytes(bytes(raw))
    code, _, err = convert(tmp_path / "cache", directory, "--image-size", str(SIZE))
    assert code == 2, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: ") and str(directory) in line and "Traceback" not in err
    convert_dir = tmp_path / "cache" / "convert"
    assert not convert_dir.exists() or not [p for p in convert_dir.iterdir()
                                             if (p / "manifest.json").is_file()]
