"""The one validator of the HDF5 dataset contract (``stages.data.schema``).

:func:`validate_dataset` checks a dataset file against the layout ``schema`` documents and
names what is wrong in one line (:class:`BadInput`); convert calls it after writing, train
before reading.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stages.common.errors import BadInput
from stages.data.files import demo_sort_key, one_line, open_hdf5
from stages.data.schema import (
    ACTION_DIM,
    ACTIONS,
    DATA,
    DATA_ATTRS,
    DEMO_ATTRS,
    DONES,
    MASK,
    MAX_RATE_HZ,
    MIN_RATE_HZ,
    MISSING_STREAMS,
    OBS,
    READ_VERSIONS,
    REWARDS,
    SCHEMA_VERSION,
    STAT_NAMES,
    STATS,
    TIMESTAMPS,
    TRAIN,
    VALID,
    check_missing,
    lowdim_keys,
    stat_dims,
)
from stages.data.schema import cameras as camera_keys


@dataclass(frozen=True)
class DatasetInfo:
    """What :func:`validate_dataset` learned about a dataset file."""

    path: Path
    num_demos: int
    total_samples: int
    env_args: dict[str, Any]
    train_demos: tuple[str, ...]
    valid_demos: tuple[str, ...]
    image_size: int  # H = W of every image key [px]
    demos: tuple[str, ...] = ()  # every demo group, in index order
    missing_streams: tuple[str, ...] = ()  # the optional streams it lacks (schema order)

    @property
    def cameras(self) -> tuple[str, ...]:
        """The image keys the dataset holds."""
        return camera_keys(self.missing_streams)


def validate_dataset(path: str | os.PathLike[str], *, check_data: bool = False) -> DatasetInfo:
    """Check a dataset file against the contract; raise :class:`BadInput` (one line) if not.

    Checks structure, dtypes and shapes of every demo, that actions, low-dim observations and
    statistics are finite, the timestamps, ``num_samples`` and ``total``, the schema version,
    the named missing streams (absent from every demo and the statistics, every other key
    present), the masks (train non-empty) and the statistics. A truncated
    file fails at open. With ``check_data`` every dataset is also read in full, which verifies
    its fletcher32 checksums (slower: decompresses every image).
    """
    path = Path(path)
    f = open_hdf5(path, "no such dataset file")
    try:
        with f:
            return _validate(path, f, check_data)
    except (TypeError, ValueError) as e:  # an attr of the wrong type
        raise BadInput(f"{path}: malformed dataset ({one_line(e)})") from None
    except OSError as e:  # a damaged chunk or checksum mismatch while reading
        raise BadInput(
            f"{path}: unreadable data, file truncated or corrupt ({one_line(e)})"
        ) from None



def _validate(path: Path, f: h5py.File, check_data: bool) -> DatasetInfo:
    def fail(msg: str) -> BadInput:
        return BadInput(f"{path}: {msg}")

    if DATA not in f:
        raise fail(f"missing group '/{DATA}'")
    data = f[DATA]
    if "schema_version" not in data.attrs:
        if "env_args" in data.attrs or any("actions" in g and "obs" in g for g in
                                            (data[k] for k in list(data)[:3])
                                            if isinstance(g, h5py.Group)):
            raise fail(f"a robomimic-style file (/{DATA}/demo_N/{{actions, obs}}), not a craft "
                       f"dataset: convert it first, `craft convert --from robomimic {path} "
                       f"--map KEY=OBSKEY ...` (craft convert --help)")
        raise fail(f"missing attr 'schema_version' of /{DATA}")
    version = int(data.attrs["schema_version"])
    if version not in READ_VERSIONS:
        raise fail(f"schema version {version}, this craft reads versions "
                   f"{', '.join(map(str, READ_VERSIONS))} (writes {SCHEMA_VERSION})")
    for a in DATA_ATTRS:
        if a not in data.attrs and not (a == MISSING_STREAMS and version < 3):
            raise fail(f"missing attr '{a}' of /{DATA}")
    missing: tuple[str, ...] = ()
    if version >= 3:
        try:
            missing = check_missing(json.loads(data.attrs[MISSING_STREAMS]))
        except (TypeError, ValueError) as e:
            raise fail(f"/{DATA} attr {MISSING_STREAMS}: {one_line(e)}") from None
    try:
        env_args = json.loads(data.attrs["env_args"])
    except (TypeError, ValueError) as e:
        raise fail(f"/{DATA} attr env_args is not JSON ({one_line(e)})") from None
    if not isinstance(env_args, dict):
        raise fail(f"/{DATA} attr env_args is not a JSON object")
    rate = env_args.get("rate_hz")
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or \
            not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        what = "has no rate_hz" if rate is None else f"rate_hz {rate!r} is not a rate in " \
            f"[{MIN_RATE_HZ}, {MAX_RATE_HZ}] Hz"
        raise fail(f"/{DATA} attr env_args {what} (the demos' command rate, which the policy "
                   "runs at)")

    demos = tuple(sorted(data.keys(), key=demo_sort_key))
    if not demos:
        raise fail("no demos under /data")
    image_hw: tuple[int, int] | None = None
    total = 0
    for name in demos:
        if not isinstance(data[name], h5py.Group):
            raise fail(f"/{DATA}/{name} is not a group")
        n, hw = _validate_demo(data[name], name, fail, missing)
        if check_data:
            data[name].visititems(_read_dataset)
        if image_hw is None:
            image_hw = hw
        elif hw != image_hw:
            raise fail(f"{name}: image size {hw}, other demos have {image_hw}")
        total += n
    if int(data.attrs["total"]) != total:
        raise fail(f"/{DATA} attr total = {int(data.attrs['total'])}, demos hold {total} samples")

    masks: dict[str, tuple[str, ...]] = {}
    for split in (TRAIN, VALID):
        key = f"{MASK}/{split}"
        if key not in f:
            raise fail(f"missing key '/{key}'")
        names = tuple(s.decode() if isinstance(s, bytes) else str(s) for s in f[key][()])
        unknown = [s for s in names if s not in data]
        if unknown:
            raise fail(f"/{key} names demos that do not exist: {unknown[:5]}")
        masks[split] = names
    if not masks[TRAIN]:
        raise fail(f"/{MASK}/{TRAIN} is empty (training needs at least one demo)")
    both = sorted(set(masks[TRAIN]) & set(masks[VALID]), key=demo_sort_key)
    if both:
        raise fail(f"/{MASK}/{TRAIN} and /{MASK}/{VALID} both name {both[:5]} (a validation "
                   "demo must be one training never sees)")

    for k in missing:
        if f"{STATS}/{OBS}/{k}" in f:
            raise fail(f"/{STATS}/{OBS}/{k}: statistics of a stream that /{DATA} attr "
                       f"{MISSING_STREAMS} names as missing")
    for key, dim in stat_dims(missing).items():
        for s in STAT_NAMES:
            skey = f"{STATS}/{key}/{s}"
            if skey not in f:
                raise fail(f"missing key '/{skey}'")
            if f[skey].shape != (dim,):
                raise fail(f"/{skey} shape {f[skey].shape}, expected {(dim,)}")
            _finite(f[skey], STATS, f"{key}/{s}", fail)

    assert image_hw is not None
    if image_hw[0] != image_hw[1]:
        raise fail(f"images are {image_hw[0]}x{image_hw[1]}, expected square")
    return DatasetInfo(
        path=path,
        num_demos=len(demos),
        total_samples=total,
        env_args=env_args,
        train_demos=masks[TRAIN],
        valid_demos=masks[VALID],
        image_size=image_hw[0],
        demos=demos,
        missing_streams=missing,
    )


def _read_dataset(_name: str, obj: h5py.HLObject) -> None:
    """Read a dataset chunk by chunk (h5py verifies each chunk's checksum); skip groups."""
    if isinstance(obj, h5py.Dataset):
        step = obj.chunks[0] if obj.chunks else max(1, len(obj))
        for i in range(0, len(obj), step):
            obj[i : i + step]


def _finite(ds: h5py.Dataset, name: str, key: str, fail: Any) -> None:
    """BadInput naming the demo, the key and the first sample unless every value is finite
    (a NaN action trains a NaN model)."""
    values = np.asarray(ds[()])
    bad = ~np.isfinite(values)
    if bad.any():
        first = np.argwhere(bad)[0]
        kind = "NaN" if np.isnan(values[tuple(first)]) else "Inf"
        raise fail(f"{name}: '{key}' holds {int(bad.sum())} non-finite value(s) "
                   f"({kind} first at sample {int(first[0])})")


def _validate_demo(g: h5py.Group, name: str, fail: Any,
                   missing: tuple[str, ...] = ()) -> tuple[int, tuple[int, int]]:
    """Check one demo group (lacking exactly the ``missing`` streams); return (num_samples,
    image (H, W))."""
    for a in ("num_samples", *DEMO_ATTRS):
        if a not in g.attrs:
            raise fail(f"{name}: missing attr '{a}'")
    n = int(g.attrs["num_samples"])

    def dataset(key: str, dtype: type, shape: tuple[int, ...] | None) -> h5py.Dataset:
        if key not in g or not isinstance(g[key], h5py.Dataset):
            raise fail(f"{name}: missing key '{key}'")
        ds = g[key]
        if ds.dtype != np.dtype(dtype):
            raise fail(f"{name}: '{key}' has dtype {ds.dtype}, expected {np.dtype(dtype)}")
        if ds.ndim == 0 or ds.shape[0] != n:
            got = ds.shape[0] if ds.ndim else 0
            raise fail(f"{name}: '{key}' has {got} samples, num_samples = {n}")
        if shape is not None and ds.shape != shape:
            raise fail(f"{name}: '{key}' has shape {ds.shape}, expected {shape}")
        return ds

    if n < 1:
        raise fail(f"{name}: num_samples = {n}")
    _finite(dataset(ACTIONS, np.float32, (n, ACTION_DIM)), name, ACTIONS, fail)
    t = dataset(TIMESTAMPS, np.float64, (n,))[()]
    if not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        bad = int(np.argmax(~(np.diff(t) > 0))) + 1 if n > 1 else 0
        raise fail(f"{name}: timestamps not strictly increasing (at index {bad})")
    dataset(REWARDS, np.float32, (n,))
    dataset(DONES, np.uint8, (n,))
    for k in missing:
        if f"{OBS}/{k}" in g:
            raise fail(f"{name}: holds '{OBS}/{k}', which /{DATA} attr {MISSING_STREAMS} names "
                       "as missing")
    for k, d in lowdim_keys(missing).items():
        _finite(dataset(f"{OBS}/{k}", np.float32, (n, d)), name, f"{OBS}/{k}", fail)
    hw: tuple[int, int] | None = None
    for k in camera_keys(missing):
        ds = dataset(f"{OBS}/{k}", np.uint8, None)
        if ds.ndim != 4 or ds.shape[3] != 3 or min(ds.shape[1:3]) < 1:
            raise fail(f"{name}: '{OBS}/{k}' has shape {ds.shape}, expected ({n}, H, W, 3) "
                       "with H, W >= 1")
        if hw is None:
            hw = (ds.shape[1], ds.shape[2])
        elif (ds.shape[1], ds.shape[2]) != hw:
            raise fail(f"{name}: '{OBS}/{k}' is {ds.shape[1]}x{ds.shape[2]}, other camera {hw}")
    assert hw is not None
    return n, hw
