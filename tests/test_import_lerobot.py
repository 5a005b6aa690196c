"""craft convert --from lerobot: a LeRobotDataset v3.0 directory back into a craft dataset.

A craft dataset exported (craft export lerobot) and imported again is the source: every
low-dim value and action, the rewards, dones, timestamps, masks, demo names, instructions and
attrs exactly, the frames within the export test's tolerance. A dataset with missing streams
exports without them and imports naming them; a directory stripped of craft's own columns
imports as anyone's would; the directory's content keys the artifact; the refusals name what
is wrong before any work."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_support import craft
from lerobot_support import (  # noqa: F401  (source, exported: fixtures, by name)
    assert_same,
    convert,
    edit_info,
    exported,
    read,
    source,
    successful_dataset,
)
from test_export_lerobot import SIZE, _frames
from test_import import MAP, robomimic_file

from craft_cli.cache.files import TREE_KEY_PREFIX, ContentDir, read_manifest, tree_key
from stages.data import schema
from stages.data.interop import lerobot_format, lerobot_read
from stages.data.validate import validate_dataset

pa = pytest.importorskip("pyarrow")  # the extra craft[lerobot] (in dev)
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def test_round_trip_is_the_source(source: Path, exported: Path, tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    code, summary, err = convert(cache, exported, "--image-size", str(SIZE))
    assert code == 0, err
    artifact = Path(summary["artifact"])
    assert read_manifest(artifact)["stage"] == "convert"  # a convert artifact like any other
    assert (summary["masks"], summary["kept"], summary["missing_streams"]) == \
        ("craft/split", 3, [])
    assert summary["obs_keys"]["robot0_joint_torque"] == "observation.effort"
    want, got = read(source), read(artifact / schema.DATASET_FILE)
    assert_same(got, want)  # values, timestamps, names, instructions, seeds, success ...
    assert got["masks"] == want["masks"] == {"train": ["demo_0", "demo_2"], "valid": ["demo_1"]}
    for key, value in want["stats"].items():  # the same train demos, in the same order
        np.testing.assert_array_equal(got["stats"][key], value, err_msg=key)
    info = validate_dataset(artifact / schema.DATASET_FILE)
    assert info.env_args["rate_hz"] == 20.0 and info.env_args["task"] == "shaft_in_hole"

    # the directory's content keys the artifact: the same files hit; a hidden one is no data;
    # a new file is another input
    manifest = read_manifest(artifact)
    assert manifest["inputs"]["lerobot"]["key"] == tree_key(exported)
    assert tree_key(exported).startswith(TREE_KEY_PREFIX)
    (exported / ".cache").mkdir()
    (exported / ".cache" / "download.metadata").write_text("etag")
    code, again, _ = convert(cache, exported, "--image-size", str(SIZE))
    assert code == 0 and again["artifact"] == summary["artifact"]
    (exported / "README.md").write_text("a dataset card")
    try:
        code, other, _ = convert(cache, exported, "--image-size", str(SIZE))
        assert code == 0 and other["artifact"] != summary["artifact"]
    finally:
        (exported / "README.md").unlink()
        shutil.rmtree(exported / ".cache")


def test_tree_key_follows_links_and_sees_every_change(tmp_path: Path) -> None:
    root = tmp_path / "d"
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text("{}")
    (root / "data.parquet").write_bytes(b"rows")
    key = tree_key(root)
    assert tree_key(root) == key and key.startswith(TREE_KEY_PREFIX)
    blob = tmp_path / "blob"  # a Hugging Face snapshot: links into the blob store
    blob.write_bytes(b"rows")
    (root / "data.parquet").unlink()
    os.symlink(blob, root / "data.parquet")
    assert tree_key(root) == key
    blob.write_bytes(b"other rows")
    assert tree_key(root) != key
    blob.write_bytes(b"rows")
    (root / "meta/info.json").rename(root / "meta/info2.json")
    assert tree_key(root) != key  # a renamed file
    assert ContentDir(root).__fspath__() == str(root) and Path(ContentDir(root)) == root


def test_missing_streams_export_and_import(tmp_path: Path) -> None:
    """An import without tau_ext, joint velocity, the object pose and the wrist camera exports
    without them (no KeyError) and imports back naming them; --map fills one in."""
    mine = tmp_path / "mine.hdf5"
    robomimic_file(mine)
    with h5py.File(mine, "r+") as f:  # smooth frames (yuv420p video keeps them), not noise
        for i in range(3):
            f[f"data/demo_{i}/obs/front_rgb"][...] = _frames(i, 10, 0)[:, ::2, ::2]
    cache = tmp_path / "cache"
    result = craft("--cache-dir", str(cache), "--json", "convert", "--from", "robomimic",
                   str(mine), *MAP, "--instruction", "insert the peg", "--image-size", "32")
    assert result.exit_code == 0, result.stderr
    imported = Path(json.loads(result.stdout)["artifact"]) / schema.DATASET_FILE
    missing = ["robot0_eye_in_hand_image", "robot0_joint_vel", "robot0_tau_ext",
               "privileged_object_pose"]
    assert validate_dataset(imported).missing_streams == tuple(missing)

    out = tmp_path / "lerobot"
    result = craft("--cache-dir", str(cache), "export", "lerobot", str(imported), "--out",
                   str(out))
    assert result.exit_code == 0, result.output
    info = json.loads((out / "meta/info.json").read_text())
    gone = ["observation.velocity", "observation.tau_ext", "observation.privileged_object_pose",
            "observation.images.eye_in_hand"]
    assert not set(gone) & set(info["features"])
    assert {"observation.state", "observation.effort", "observation.images.agentview"} <= \
        set(info["features"])
    stats = json.loads((out / "meta/stats.json").read_text())
    columns = pq.read_schema(out / "data/chunk-000/file-000.parquet").names
    episodes = pq.read_schema(out / EPISODES).names
    for feature in gone:
        assert feature not in stats and feature not in columns
        assert not any(c.startswith((f"videos/{feature}/", f"stats/{feature}/"))
                       for c in episodes)
    assert sorted(p.name for p in (out / "videos").iterdir()) == ["observation.images.agentview"]
    assert json.loads((out / "meta/craft.json").read_text())["missing_streams"] == missing
    back = lerobot_read.read_lerobot(out)
    assert [sorted(e.frames) for e in back.episodes] == [["observation.images.agentview"]] * 3

    code, summary, err = convert(cache, out, "--image-size", "32")
    assert code == 0, err
    assert summary["missing_streams"] == missing
    printed = craft("--cache-dir", str(cache), "convert", "--from", "lerobot", str(out),
                    "--image-size", "32")  # a hit: the same directory
    assert printed.exit_code == 0 and printed.stdout.splitlines()[-1] == summary["artifact"]
    assert f"missing_streams: {', '.join(missing)}" in printed.stdout
    got = read(Path(summary["artifact"]) / schema.DATASET_FILE)
    want = read(imported)
    assert_same(got, want)
    assert got["masks"] == want["masks"]
    # --map names a feature for a craft key: tau_ext from the effort column, not missing now
    code, mapped, err = convert(cache, out, "--image-size", "32", "--map",
                                "robot0_tau_ext=observation.effort")
    assert code == 0, err
    assert "robot0_tau_ext" not in mapped["missing_streams"]
    with h5py.File(Path(mapped["artifact"]) / schema.DATASET_FILE) as f:
        np.testing.assert_array_equal(f["data/demo_0/obs/robot0_tau_ext"][()],
                                      f["data/demo_0/obs/robot0_joint_torque"][()])


def _rename(directory: Path, old: str, new: str) -> None:
    """Feature ``old`` renamed ``new`` in info.json and the data parquet."""
    data = directory / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    pq.write_table(table.rename_columns([new if c == old else c for c in table.column_names]),
                   data)
    info = json.loads((directory / lerobot_format.INFO_PATH).read_text())
    info["features"] = {new if k == old else k: v for k, v in info["features"].items()}
    (directory / lerobot_format.INFO_PATH).write_text(json.dumps(info))


def _strip_craft(directory: Path, splits: dict[str, str]) -> None:
    """As anyone's dataset: no craft/ episode columns, no meta/craft.json, these splits."""
    table = pq.read_table(directory / EPISODES)
    table = table.select([c for c in table.column_names if not c.startswith("craft/")])
    pq.write_table(table, directory / EPISODES)
    (directory / lerobot_format.CRAFT_PATH).unlink(missing_ok=True)
    info = json.loads((directory / lerobot_format.INFO_PATH).read_text())
    (directory / lerobot_format.INFO_PATH).write_text(json.dumps({**info, "splits": splits}))


def test_anyones_dataset_splits_and_names(source: Path, exported: Path, tmp_path: Path) -> None:
    """Without craft's columns: demo_<episode index>, info.json's valid range, else (train
    alone, as most LeRobot datasets) convert's seeded split; the task from --task; a feature
    under the craft key's own name is found without --map."""
    theirs = tmp_path / "theirs"
    shutil.copytree(exported, theirs)
    _strip_craft(theirs, {"train": "0:2", "valid": "2:3"})
    _rename(theirs, "observation.velocity", "robot0_joint_vel")
    cache = tmp_path / "cache"
    code, summary, err = convert(cache, theirs, "--image-size", str(SIZE), "--task", "usb")
    assert code == 0, err
    assert summary["masks"] == "info.json" and summary["task"] == "usb"
    assert summary["obs_keys"]["robot0_joint_vel"] == "robot0_joint_vel"
    got = read(Path(summary["artifact"]) / schema.DATASET_FILE)
    # the export's episode order: demo_0, demo_2 (train), demo_1 (valid)
    assert got["masks"] == {"train": ["demo_0", "demo_1"], "valid": ["demo_2"]}
    want = read(source)
    for _, attrs in want["demos"].values():  # what only craft's columns carried
        attrs.update(task="usb", operator="imported")
    for i, (_, (_, attrs)) in enumerate(sorted(want["demos"].items())):
        attrs["seed"] = [0, 2, 1][i]  # the written index of each demo
    assert_same(got, want, rename={"demo_0": "demo_0", "demo_2": "demo_1", "demo_1": "demo_2"})

    _strip_craft(theirs, {"train": "0:3"})
    code, summary, err = convert(cache, theirs, "--image-size", str(SIZE))
    assert code == 0, err
    assert summary["masks"] == "seeded" and (summary["train"], summary["valid"]) == (2, 1)
    assert summary["task"] == "theirs"  # no craft/task, no --task: the directory's name
    _strip_craft(theirs, {"train": "0:2", "test": "2:3"})  # episodes in neither: left out
    code, summary, err = convert(cache, theirs, "--image-size", str(SIZE))
    assert code == 0 and (summary["left_out"], summary["kept"]) == (1, 2)


@pytest.mark.parametrize("args, edit, says", [
    (["--map", "agentview_image=observation.images.front"], None,
     ("--map agentview_image=observation.images.front: no feature 'observation.images.front' "
      "(features: observation.images.agentview, observation.images.eye_in_hand, "
      "observation.state,")),
    (["--map", "front=observation.images.front"], None, "'front' is no craft obs key"),
    (["--map", "agentview_image"], None, "expected KEY=FEATURE"),
    ([], lambda i: i["features"]["action"].update(shape=[7]),
     "actions are 7 wide ('action' has shape [7]); craft's policies take 8"),
    ([], lambda i: i["features"].pop("observation.state"),
     "no feature 'observation.state' (robot0_joint_pos), which craft needs"),
    ([], lambda i: i["features"]["observation.state"].update(shape=[14], names=None),
     "feature 'observation.state' (robot0_joint_pos) is float32 [14], expected numbers [7]"),
    ([], lambda i: [i["features"].pop(k) for k in lerobot_format.CAMERAS.values()], "no camera"),
    ([], lambda i: i.update(codebase_version="v2.1"), "LeRobot dataset version v2.1"),
    ([], lambda i: i.update(splits={"train": "0:2", "valid": "1:3"}),
     "splits train and valid both hold episodes [1]"),
    (["--rate", "10"], None, "--rate 10: the dataset's fps is 20"),
    (["--rate", "10"], "not a directory", "no such directory"),
])
def test_refusals_name_what_is_wrong(exported: Path, tmp_path: Path, args, edit, says) -> None:
    theirs = tmp_path / "theirs"
    shutil.copytree(exported, theirs)
    if edit == "not a directory":
        theirs = tmp_path / "nothing"
    elif edit is not None:
        _strip_craft(theirs, {"train": "0:3"})
        edit_info(theirs, edit)
    code, _, err = convert(tmp_path / "cache", theirs, *args)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert says in lines[0], lines[0]
    assert not (tmp_path / "cache").exists()  # refused before any work


def test_episode_tasks_and_the_instruction(exported: Path, tmp_path: Path) -> None:
    """An episode of two tasks needs --instruction, which then is every demo's."""
    theirs = tmp_path / "theirs"
    shutil.copytree(exported, theirs)
    table = pq.read_table(theirs / EPISODES)
    tasks = table.column("tasks").to_pylist()
    tasks[1] = [*tasks[1], "wiggle"]
    table = table.set_column(table.column_names.index("tasks"), "tasks", pa.array(tasks))
    pq.write_table(table, theirs / EPISODES)
    code, _, err = convert(tmp_path / "cache", theirs)
    assert code == 2 and "episode 1 has 2 tasks (insert the usb plug; wiggle); " \
        "craft takes one instruction per demo: pass --instruction TEXT" in err
    code, summary, err = convert(tmp_path / "cache", theirs, "--instruction", "insert it",
                                 "--image-size", "32")
    assert code == 0, err
    with h5py.File(Path(summary["artifact"]) / schema.DATASET_FILE) as f:
        assert {f[f"data/{d}"].attrs["instruction"] for d in f["data"]} == {"insert it"}
        assert f["data/demo_0/obs/agentview_image"].shape[1:] == (32, 32, 3)  # resized
