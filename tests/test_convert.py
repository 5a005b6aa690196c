import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from fake_raw import CAMERA_HZ, CAMERA_T0_S, command_q, follower_q, write_raw_episode

from stages import convert
from stages.common.errors import BadInput
from stages.data.validate import validate_dataset


@pytest.fixture
def raw_dir(tmp_path: Path) -> Path:
    raw = tmp_path / "raw"
    for seed in range(4):
        write_raw_episode(raw / "episodes", seed, success=seed != 2)
    (raw / "summary.json").write_text(json.dumps({"episodes": 4, "success_rate": 0.75}))
    return raw


def test_convert_tiny_episodes(raw_dir: Path, tmp_path: Path) -> None:
    calls = []
    out = tmp_path / "out"
    cfg = convert.ConvertConfig(rate_hz=20.0, image_size=16, valid_fraction=0.34, seed=0)
    path = convert.run(cfg, {"raw": raw_dir}, out, progress=lambda *a: calls.append(a))
    assert path == out / "dataset.hdf5"
    info = validate_dataset(path)
    assert info.num_demos == 3  # the failed episode is dropped
    assert len(info.train_demos) == 2 and len(info.valid_demos) == 1
    assert info.image_size == 16 and info.env_args["rate_hz"] == 20.0
    assert info.env_args["task"] == "shaft_in_hole" and info.env_args["camera_size"] == 32
    summary = json.loads((out / "summary.json").read_text())
    assert summary["demos"] == 4 and summary["kept"] == 3 and summary["dropped_failed"] == 1
    assert summary["samples"] == info.total_samples and "sync" in summary
    assert calls[-1][0] == calls[-1][1] == 3

    with h5py.File(path) as f:
        seeds = sorted(int(f[f"data/{d}"].attrs["seed"]) for d in info.demos)
        assert seeds == [0, 1, 3]
        g = f["data/demo_0"]
        t = g["timestamps"][()]
        # the clock: the command instants once every stream has started (the cameras at 10 ms)
        assert t[0] == pytest.approx(0.05) and t[-1] <= 1.0
        np.testing.assert_allclose(np.diff(t), 0.05)
        np.testing.assert_allclose(g["obs/robot0_joint_pos"][()], follower_q(t), atol=1e-6)
        actions = g["actions"][()]
        assert actions.shape == (len(t), 8)
        # a_k is the command sent at t_k, exactly: not an interpolation of the leader
        np.testing.assert_array_equal(actions[:, :7], command_q(t).astype(np.float32))
        np.testing.assert_array_equal(actions[:, 7], (t >= 0.5 - 1e-9).astype(np.float32))
        img = g["obs/agentview_image"][()]
        assert img.shape == (len(t), 16, 16, 3)
        frame = np.floor((t - CAMERA_T0_S) * CAMERA_HZ + 1e-9)  # index of the frame at or before t
        np.testing.assert_array_equal(img[:, 0, 0, 0], frame)
        assert g["rewards"][-1] == 1.0 and g["dones"][-1] == 1


def test_keep_failed_and_determinism(raw_dir: Path, tmp_path: Path) -> None:
    cfg = convert.ConvertConfig(successful_only=False, image_size=16, valid_fraction=0.5, seed=3)
    a = validate_dataset(convert.run(cfg, {"raw": raw_dir}, tmp_path / "a"))
    b = validate_dataset(convert.run(cfg, {"raw": raw_dir}, tmp_path / "b"))
    assert a.num_demos == 4 and a.valid_demos == b.valid_demos and len(a.valid_demos) == 2
    with h5py.File(a.path) as f:
        failed = [d for d in a.demos if not f[f"data/{d}"].attrs["success"]]
        assert len(failed) == 1 and f[f"data/{failed[0]}/rewards"][()].sum() == 0


def test_single_demo_has_empty_valid(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    write_raw_episode(raw / "episodes", 7)
    info = validate_dataset(
        convert.run(convert.ConvertConfig(image_size=8), {"raw": raw}, tmp_path / "o")
    )
    assert info.train_demos == ("demo_0",) and info.valid_demos == ()


def test_no_episodes(tmp_path: Path) -> None:
    (tmp_path / "raw" / "episodes").mkdir(parents=True)
    with pytest.raises(BadInput, match="no raw episodes"):
        convert.run(convert.ConvertConfig(), {"raw": tmp_path / "raw"}, tmp_path / "out")


def test_all_failed(tmp_path: Path) -> None:
    write_raw_episode(tmp_path / "raw" / "episodes", 0, success=False)
    with pytest.raises(BadInput, match="none of the 1 episodes succeeded"):
        convert.run(convert.ConvertConfig(), {"raw": tmp_path / "raw"}, tmp_path / "out")


def test_truncated_episode_is_named(raw_dir: Path, tmp_path: Path) -> None:
    bad = raw_dir / "episodes" / "episode_1.h5"
    with open(bad, "r+b") as f:
        f.truncate(bad.stat().st_size // 3)
    with pytest.raises(BadInput, match="episode_1.h5.*truncated"):
        convert.run(convert.ConvertConfig(image_size=16), {"raw": raw_dir}, tmp_path / "out")
    assert not (tmp_path / "out" / "dataset.hdf5").exists()


def test_missing_stream_is_named(raw_dir: Path, tmp_path: Path) -> None:
    with h5py.File(raw_dir / "episodes" / "episode_3.h5", "r+") as f:
        del f["command/q"]
    with pytest.raises(BadInput, match=r"episode_3.h5: missing key '/command/q'"):
        convert.run(convert.ConvertConfig(image_size=16), {"raw": raw_dir}, tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []  # the temp dataset was removed


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rate_hz", 0.0),
        ("rate_hz", float("nan")),
        ("image_size", 4),
        ("image_size", 96.0),
        ("successful_only", 1),
        ("valid_fraction", 1.0),
        ("seed", -1),
    ],
)
def test_config_names_the_field(field: str, value: object) -> None:
    with pytest.raises(BadInput, match=f"convert.{field}"):
        convert.ConvertConfig(**{field: value})


def test_another_rate_than_the_command_rate_is_refused(raw_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="commanded at 20 Hz"):
        convert.run(convert.ConvertConfig(rate_hz=10.0, image_size=16), {"raw": raw_dir},
                    tmp_path / "out")
    info = validate_dataset(convert.run(convert.ConvertConfig(image_size=16), {"raw": raw_dir},
                                        tmp_path / "ok"))
    assert info.env_args["rate_hz"] == 20.0  # the default: the demos' command rate


def test_an_old_raw_schema_is_named(raw_dir: Path, tmp_path: Path) -> None:
    with h5py.File(raw_dir / "episodes" / "episode_0.h5", "r+") as f:
        f.attrs["schema"] = "craft-raw/1"
    with pytest.raises(BadInput, match="craft-raw/1.*expected 'craft-raw/2'"):
        convert.run(convert.ConvertConfig(image_size=16), {"raw": raw_dir}, tmp_path / "out")


def test_config_is_canonical() -> None:
    assert convert.ConvertConfig(rate_hz=20) == convert.ConvertConfig(rate_hz=20.0)
    assert isinstance(convert.ConvertConfig(rate_hz=20).rate_hz, float)
