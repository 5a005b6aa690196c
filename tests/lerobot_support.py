"""What the LeRobot import's tests share: a craft dataset whose every demo succeeded, its
export (module-scoped fixtures: import them into a test module to use them), the import as a
command, a dataset file read whole, and the comparison of two such reads."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_support import craft
from test_export_lerobot import FRAME_MAE, make_craft_dataset

from stages.data import schema
from stages.data.interop import lerobot, lerobot_format


def successful_dataset(path: Path) -> Path:
    """The export test's dataset, every demo a success (a failed one is dropped on import)."""
    make_craft_dataset(path)
    with h5py.File(path, "r+") as f:
        f["data/demo_2"].attrs["success"] = True
    return path


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return successful_dataset(tmp_path_factory.mktemp("craft") / "dataset.hdf5")


@pytest.fixture(scope="module")
def exported(source: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lerobot"
    lerobot.export_lerobot(source, out)
    return out


def convert(cache: Path, directory: Path, *args: str) -> tuple[int, dict, str]:
    """``craft convert --from lerobot DIRECTORY ARGS --json``: (exit code, summary, stderr)."""
    result = craft("--cache-dir", str(cache), "--json", "convert", "--from", "lerobot",
                   str(directory), *args)
    summary = json.loads(result.stdout) if result.exit_code == 0 else {}
    return result.exit_code, summary, result.stderr


def read(path: Path) -> dict:
    """Everything of a dataset file: per demo its arrays and attrs, the masks, the stats."""
    with h5py.File(path) as f:
        demos = {}
        for name, g in f["data"].items():
            arrays = {f"obs/{k}": g[f"obs/{k}"][()] for k in g["obs"]}
            arrays.update({k: g[k][()] for k in ("actions", "timestamps", "rewards", "dones")})
            demos[name] = (arrays, {a: g.attrs[a] for a in schema.DEMO_ATTRS})
        masks = {s: [n.decode() for n in f[f"mask/{s}"][()]] for s in ("train", "valid")}
        stats = {}
        f["stats"].visititems(lambda k, v: stats.update({k: v[()]}) if isinstance(
            v, h5py.Dataset) else None)
        return {"demos": demos, "masks": masks, "stats": stats,
                "missing": json.loads(f["data"].attrs["missing_streams"])}


def assert_same(got: dict, want: dict, *, rename: dict[str, str] | None = None) -> None:
    """``got`` holds ``want``'s demos (``rename``: want's name -> got's), arrays exactly but
    the frames (mean absolute error < FRAME_MAE each), attrs exactly."""
    rename = rename or {d: d for d in want["demos"]}
    assert sorted(got["demos"]) == sorted(rename.values())
    assert got["missing"] == want["missing"]
    for name, (arrays, attrs) in want["demos"].items():
        back, back_attrs = got["demos"][rename[name]]
        assert sorted(back) == sorted(arrays), name
        for key, value in arrays.items():
            if value.dtype == np.uint8 and value.ndim == 4:
                err = np.abs(back[key].astype(np.int16) - value).mean(axis=(1, 2, 3))
                assert back[key].shape == value.shape and err.max() < FRAME_MAE, (name, key)
            else:
                assert back[key].dtype == value.dtype, (name, key)
                np.testing.assert_array_equal(back[key], value, err_msg=f"{name} {key}")
        assert back_attrs == attrs, name


def edit_info(directory: Path, edit) -> None:
    """``info.json`` of a LeRobot directory changed in place by ``edit(info)``."""
    info = json.loads((directory / lerobot_format.INFO_PATH).read_text())
    edit(info)
    (directory / lerobot_format.INFO_PATH).write_text(json.dumps(info))
