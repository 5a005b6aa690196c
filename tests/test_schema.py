import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from stages.common.errors import BadInput
from stages.data import schema
from stages.data.validate import validate_dataset
from stages.data.writer import DatasetWriter

ATTRS = {
    "task": "shaft_in_hole",
    "instruction": "insert",
    "seed": 0,
    "success": True,
    "operator": "scripted",
}


def make_demo(rng: np.random.Generator, n: int, size: int = 16):
    obs = {
        k: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for k in schema.OBS_IMAGE_KEYS
    }
    obs.update({k: rng.normal(size=(n, d)) for k, d in schema.OBS_LOWDIM_KEYS.items()})
    return obs, rng.normal(size=(n, schema.ACTION_DIM)), np.arange(n) * 0.05


def write_dataset(path: Path, lengths=(5, 7, 3), valid=(2,)) -> dict:
    rng = np.random.default_rng(0)
    demos = {}
    with DatasetWriter(path) as w:
        w.set_env_args({"task": "shaft_in_hole", "rate_hz": 20.0})
        for i, n in enumerate(lengths):
            obs, actions, t = make_demo(rng, n)
            split = "valid" if i in valid else "train"
            w.add_demo(schema.demo_name(i), obs, actions, t, {**ATTRS, "seed": i}, split=split)
            demos[schema.demo_name(i)] = (obs, actions, t, split)
    return demos


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    demos = write_dataset(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset.hdf5"]  # temp file renamed
    info = validate_dataset(path)
    assert info.num_demos == 3 and info.total_samples == 15 and info.image_size == 16
    assert info.train_demos == ("demo_0", "demo_1") and info.valid_demos == ("demo_2",)
    assert info.env_args == {"task": "shaft_in_hole", "rate_hz": 20.0}
    with h5py.File(path) as f:
        assert f["data"].attrs["total"] == 15
        assert f["data"].attrs["schema_version"] == schema.SCHEMA_VERSION
        assert list(f["mask/train"][()]) == [b"demo_0", b"demo_1"]
        for name, (obs, actions, t, _) in demos.items():
            g = f[f"data/{name}"]
            n = len(t)
            assert g.attrs["num_samples"] == n and g.attrs["task"] == "shaft_in_hole"
            np.testing.assert_array_equal(g["actions"][()], actions.astype(np.float32))
            np.testing.assert_array_equal(g["timestamps"][()], t)
            for k in schema.OBS_IMAGE_KEYS:
                ds = g[f"obs/{k}"]
                assert ds.chunks == (1, 16, 16, 3) and ds.compression == "gzip" and ds.fletcher32
                np.testing.assert_array_equal(ds[()], obs[k])
            for k in schema.OBS_LOWDIM_KEYS:
                assert g[f"obs/{k}"].dtype == np.float32 and g[f"obs/{k}"].fletcher32
            assert g["rewards"].dtype == np.float32 and g["dones"].dtype == np.uint8
            assert list(g["dones"][()]) == [0] * (n - 1) + [1]
            assert list(g["rewards"][()]) == [0] * (n - 1) + [1]
        stats = schema.read_stats(f)
    train = [demos["demo_0"], demos["demo_1"]]  # statistics over train demos only
    acts = np.concatenate([d[1] for d in train]).astype(np.float32)
    np.testing.assert_allclose(stats["actions"]["mean"], acts.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["actions"]["std"], acts.std(0), rtol=1e-4)
    np.testing.assert_array_equal(stats["actions"]["min"], acts.min(0))
    tau = np.concatenate([d[0]["robot0_tau_ext"] for d in train]).astype(np.float32)
    np.testing.assert_array_equal(stats["obs/robot0_tau_ext"]["max"], tau.max(0))
    assert set(stats) == {"actions", *(f"obs/{k}" for k in schema.OBS_LOWDIM_KEYS)}
    assert schema.read_stats(path)["actions"]["mean"].shape == (8,)


def test_exception_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    with pytest.raises(RuntimeError), DatasetWriter(path) as w:
        obs, actions, t = make_demo(np.random.default_rng(0), 3)
        w.add_demo("demo_0", obs, actions, t, ATTRS)
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_writer_rejects_bad_demo(tmp_path: Path) -> None:
    obs, actions, t = make_demo(np.random.default_rng(0), 3)
    with (
        pytest.raises(ValueError, match="increasing"),
        DatasetWriter(tmp_path / "d.h5") as w,
    ):
        w.add_demo("demo_0", obs, actions, t[::-1].copy(), ATTRS)
    with (
        pytest.raises(ValueError, match="robot0_tau_ext"),
        DatasetWriter(tmp_path / "d.h5") as w,
    ):
        w.add_demo(
            "demo_0", {k: v for k, v in obs.items() if k != "robot0_tau_ext"}, actions, t, ATTRS
        )
    with (
        pytest.raises(ValueError, match="train demo"),
        DatasetWriter(tmp_path / "d.h5") as w,
    ):
        w.add_demo("demo_0", obs, actions, t, ATTRS, split="valid")
    assert list(tmp_path.iterdir()) == []


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="no such dataset file"):
        validate_dataset(tmp_path / "nope.hdf5")


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    path.write_text("hello")
    with pytest.raises(BadInput, match="not an HDF5 file or truncated"):
        validate_dataset(path)


def test_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    write_dataset(path)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(BadInput, match="truncated") as e:
        validate_dataset(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def _edit(path: Path, fn) -> None:
    with h5py.File(path, "r+") as f:
        fn(f)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda f: f.__delitem__("data/demo_1/obs/robot0_tau_ext"),
            "demo_1: missing key 'obs/robot0_tau_ext'",
        ),
        (lambda f: f.__delitem__("data/demo_0/actions"), "demo_0: missing key 'actions'"),
        (
            lambda f: f["data/demo_0"].attrs.__delitem__("instruction"),
            "demo_0: missing attr 'instruction'",
        ),
        (lambda f: f.__delitem__("mask/valid"), "missing key '/mask/valid'"),
        (lambda f: f.__delitem__("stats/obs/robot0_joint_pos"), "stats/obs/robot0_joint_pos/mean"),
        (lambda f: f["data"].attrs.__setitem__("schema_version", 99), "schema version 99"),
        (lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 4), "num_samples = 4"),
        (lambda f: f["data"].attrs.__setitem__("total", 3), "attr total = 3"),
        # what eval would fail on after a fine-tune was cached (a rate of 0 divides by zero)
        *((lambda f, r=rate: f["data"].attrs.__setitem__("env_args", json.dumps(
            {**json.loads(f["data"].attrs["env_args"]), "rate_hz": r})), says)
          for rate, says in ((0, "rate_hz 0 is not a rate in .0.1, 500. Hz"),
                             ("fast", "rate_hz 'fast' is not a rate"),
                             (1e12, "rate_hz 1000000000000.0 is not a rate"),
                             (None, "env_args has no rate_hz"))),
        (lambda f: _replace(f, "data/demo_0/obs/agentview_image", np.zeros((5, 0, 0, 3), np.uint8)),
         "demo_0: 'obs/agentview_image' has shape .5, 0, 0, 3., expected .5, H, W, 3. with H, W >= 1"),
        (lambda f: _replace(f, "mask/valid", np.array([b"demo_0"])),
         "mask.train and .mask.valid both name \\['demo_0'\\]"),
    ],
)
def test_validator_names_the_problem(tmp_path: Path, edit, message: str) -> None:
    path = tmp_path / "dataset.hdf5"
    write_dataset(path)
    _edit(path, edit)
    with pytest.raises(BadInput, match=message.replace("/", ".")):
        validate_dataset(path)


def _replace(f: h5py.File, key: str, value: np.ndarray) -> None:
    del f[key]
    f[key] = value


def test_bad_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    write_dataset(path)
    _edit(
        path,
        lambda f: _replace(
            f, "data/demo_1/timestamps", np.array([0, 0.1, 0.2, 0.2, 0.3, 0.4, 0.5])
        ),
    )
    with pytest.raises(BadInput, match="demo_1: timestamps not strictly increasing"):
        validate_dataset(path)


def test_wrong_dtype_and_shape(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    write_dataset(path)
    _edit(path, lambda f: _replace(f, "data/demo_0/actions", np.zeros((5, 8), np.float64)))
    with pytest.raises(BadInput, match="demo_0: 'actions' has dtype float64"):
        validate_dataset(path)
    _edit(path, lambda f: _replace(f, "data/demo_0/actions", np.zeros((5, 6), np.float32)))
    with pytest.raises(BadInput, match=r"demo_0: 'actions' has shape \(5, 6\)"):
        validate_dataset(path)


def test_empty_train_mask(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    write_dataset(path)
    _edit(path, lambda f: _replace(f, "mask/train", np.array([], dtype="S1")))
    with pytest.raises(BadInput, match="mask.train is empty"):
        validate_dataset(path)


def test_check_data_catches_a_flipped_byte(tmp_path: Path) -> None:
    path = tmp_path / "dataset.hdf5"
    write_dataset(path, lengths=(40, 5), valid=())
    with h5py.File(path) as f:
        offset = f["data/demo_0/obs/agentview_image"].id.get_chunk_info(20).byte_offset
    validate_dataset(path, check_data=True)
    with open(path, "r+b") as f:  # corrupt one image chunk in place, size unchanged
        f.seek(offset + 10)
        byte = f.read(1)
        f.seek(offset + 10)
        f.write(bytes([byte[0] ^ 0xFF]))
    validate_dataset(path)  # metadata is intact
    with pytest.raises(BadInput, match="truncated or corrupt"):
        validate_dataset(path, check_data=True)


def test_convert_rate_bounds_are_the_schemas() -> None:
    from stages.common.settings import spec_of
    from stages.convert import ConvertConfig

    field = next(f for f in dataclasses.fields(ConvertConfig) if f.name == "rate_hz")
    spec = spec_of(field)
    assert (spec.low, spec.high) == (schema.MIN_RATE_HZ, schema.MAX_RATE_HZ)
