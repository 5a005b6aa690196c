"""The dataset writer: demos streamed into the layout of :mod:`stages.data.schema`, with the
train split's normalisation statistics; the file is built in memory and written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import TracebackType
from typing import Any, final

import h5py
import numpy as np

from stages.common.files import write_bytes_atomic
from stages.data.files import memory_name
from stages.data.schema import (
    ACTION_DIM,
    ACTIONS,
    DATA,
    DEMO_ATTRS,
    DONES,
    MASK,
    MISSING_STREAMS,
    OBS,
    REWARDS,
    SCHEMA_VERSION,
    STATS,
    TIMESTAMPS,
    TRAIN,
    VALID,
    cameras,
    check_missing,
    lowdim_keys,
    stat_dims,
)

_GZIP_LEVEL = 4


class _RunningStats:
    """Per-dimension mean/variance/min/max over streamed [T, D] blocks (Chan et al. merge)."""

    def __init__(self, dim: int):
        self.n = 0
        self.mean = np.zeros(dim, np.float64)
        self.m2 = np.zeros(dim, np.float64)  # sum of squared deviations from the mean
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(len(x), -1)  # (T, D)
        n_b = len(x)
        if n_b == 0:
            return
        mean_b = x.mean(axis=0)
        m2_b = ((x - mean_b) ** 2).sum(axis=0)
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (n_b / n)
        self.m2 = self.m2 + m2_b + delta**2 * (self.n * n_b / n)
        self.n = n
        self.min = np.minimum(self.min, x.min(axis=0))
        self.max = np.maximum(self.max, x.max(axis=0))

    def result(self) -> dict[str, np.ndarray]:
        std = np.sqrt(self.m2 / self.n)
        return {
            "mean": self.mean.astype(np.float32),
            "std": std.astype(np.float32),
            "min": self.min.astype(np.float32),
            "max": self.max.astype(np.float32),
        }


@final
class DatasetWriter:
    """Streams demos into a dataset file; publishes it atomically on a clean exit.

    Builds the file in memory (compressed, as it will be on disk) and writes it atomically
    (:func:`stages.common.files.write_bytes_atomic`) when the ``with`` block ends without an
    exception (or on :meth:`close`); on an exception nothing is written.

    Example::

        with DatasetWriter(out / "dataset.hdf5") as w:
            w.set_env_args({"task": "shaft_in_hole", ...})
            w.add_demo("demo_0", obs, actions, timestamps, attrs)

    ``missing_streams``: the optional streams (``schema.OPTIONAL_STREAMS``) the demos lack, an
    imported dataset's; every demo then holds every other obs key and none of these.
    """

    def __init__(self, path: str | os.PathLike[str], missing_streams: tuple[str, ...] = ()):
        self.path = Path(path)
        self.missing_streams = check_missing(tuple(missing_streams))
        self._lowdim = lowdim_keys(self.missing_streams)
        self._cameras = cameras(self.missing_streams)
        # built in memory, written by write_bytes_atomic at close (a full disk: one OSError)
        self._file: h5py.File | None = h5py.File(memory_name(self.path), "w", driver="core",
                                                 backing_store=False)
        self._data = self._file.create_group(DATA)
        self._env_args: dict[str, Any] = {}
        self._names: dict[str, list[str]] = {TRAIN: [], VALID: []}
        self._total = 0
        self._stats = {key: _RunningStats(d)
                       for key, d in stat_dims(self.missing_streams).items()}

    # context manager ---------------------------------------------------------------------------
    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # public API --------------------------------------------------------------------------------
    def set_env_args(self, env_args: dict[str, Any]) -> None:
        """Set ``/data`` attr ``env_args`` (stored as JSON; must be JSON-serialisable)."""
        json.dumps(env_args)  # fail here, not at close
        self._env_args = dict(env_args)

    def add_demo(
        self,
        name: str,
        obs: dict[str, np.ndarray],
        actions: np.ndarray,
        timestamps: np.ndarray,
        attrs: dict[str, Any],
        *,
        split: str = TRAIN,
        rewards: np.ndarray | None = None,
        dones: np.ndarray | None = None,
    ) -> None:
        """Write one demo group ``/data/<name>``.

        obs: every key of ``OBS_IMAGE_KEYS`` (uint8 [T, H, W, 3]) and ``OBS_LOWDIM_KEYS``
            ([T, D], stored float32) but the missing streams; other keys are rejected.
        actions: [T, 8] (stored float32). timestamps: [T] seconds, strictly increasing.
        attrs: ``task, instruction, seed, success, operator`` (``num_samples`` is set here).
        split: ``"train"`` or ``"valid"``; only train demos enter the statistics.
        rewards/dones: default to 1 at the last step (rewards only if ``attrs["success"]``).
        """
        f = self._require_open()
        if split not in self._names:
            raise ValueError(f"split must be 'train' or 'valid', got {split!r}")
        if name in self._data:
            raise ValueError(f"demo {name!r} written twice")
        missing = [a for a in DEMO_ATTRS if a not in attrs]
        if missing:
            raise ValueError(f"{name}: missing attrs {missing}")
        actions = np.asarray(actions, np.float32)
        timestamps = np.asarray(timestamps, np.float64)
        n = len(timestamps)
        if n == 0 or timestamps.shape != (n,):
            raise ValueError(f"{name}: timestamps must be a non-empty 1-D array")
        if not np.all(np.diff(timestamps) > 0):
            raise ValueError(f"{name}: timestamps are not strictly increasing")
        if actions.shape != (n, ACTION_DIM):
            raise ValueError(f"{name}: actions shape {actions.shape}, expected {(n, ACTION_DIM)}")
        expected = set(self._cameras) | set(self._lowdim)
        if set(obs) != expected:
            raise ValueError(
                f"{name}: obs keys missing {sorted(expected - set(obs))}, "
                f"unknown {sorted(set(obs) - expected)}"
            )
        lowdim = {k: np.asarray(obs[k], np.float32) for k in self._lowdim}
        for k, d in self._lowdim.items():
            if lowdim[k].shape != (n, d):
                raise ValueError(f"{name}: obs/{k} shape {lowdim[k].shape}, expected {(n, d)}")
        for k in self._cameras:
            img = obs[k]
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != n or img.shape[3] != 3:
                raise ValueError(
                    f"{name}: obs/{k} must be uint8 [{n}, H, W, 3], got {img.dtype} {img.shape}"
                )
        if rewards is None:
            rewards = np.zeros(n, np.float32)
            rewards[-1] = 1.0 if attrs["success"] else 0.0
        if dones is None:
            dones = np.zeros(n, np.uint8)
            dones[-1] = 1

        g = self._data.create_group(name)
        _write(g, ACTIONS, actions)
        _write(g, TIMESTAMPS, timestamps)
        _write(g, REWARDS, np.asarray(rewards, np.float32))
        _write(g, DONES, np.asarray(dones, np.uint8))
        og = g.create_group(OBS)
        for k in self._cameras:
            img = obs[k]
            og.create_dataset(
                k,
                data=img,
                chunks=(1, *img.shape[1:]),
                compression="gzip",
                compression_opts=_GZIP_LEVEL,
                shuffle=False,
                fletcher32=True,
            )
        for k, v in lowdim.items():
            _write(og, k, v)
        for a in DEMO_ATTRS:
            g.attrs[a] = attrs[a]
        g.attrs["num_samples"] = n
        f.flush()

        self._names[split].append(name)
        self._total += n
        if split == TRAIN:
            self._stats[ACTIONS].update(actions)
            for k, v in lowdim.items():
                self._stats[f"{OBS}/{k}"].update(v)

    def close(self) -> Path:
        """Write the dataset attrs, masks and statistics, and publish the file. Returns its path."""
        f = self._require_open()
        try:
            if not self._names[TRAIN]:
                raise ValueError("a dataset needs at least one train demo")
            self._data.attrs["total"] = self._total
            self._data.attrs["env_args"] = json.dumps(self._env_args, sort_keys=True)
            self._data.attrs["schema_version"] = SCHEMA_VERSION
            self._data.attrs[MISSING_STREAMS] = json.dumps(list(self.missing_streams))
            mask = f.create_group(MASK)
            for split, names in self._names.items():
                arr = np.array([s.encode() for s in names], dtype=f"S{_max_len(names)}")
                mask.create_dataset(
                    split, data=arr, maxshape=(None,), chunks=(64,), fletcher32=True
                )
            stats = f.create_group(STATS)
            for key, rs in self._stats.items():
                sg = stats.create_group(key)
                for stat, value in rs.result().items():
                    _write(sg, stat, value)
            f.flush()
            image = f.id.get_file_image()
        except BaseException:
            self.abort()
            raise
        self.abort()  # frees the in-memory file
        write_bytes_atomic(self.path, image)
        return self.path

    def abort(self) -> None:
        """Drop the in-memory file; the target path is left untouched."""
        if self._file is not None:
            try:
                self._file.close()
            finally:
                self._file = None

    def _require_open(self) -> h5py.File:
        if self._file is None:
            raise ValueError(f"DatasetWriter for {self.path} is closed")
        return self._file


def _max_len(names: list[str]) -> int:
    return max([len(s.encode()) for s in names] + [1])


def _write(group: h5py.Group, key: str, value: np.ndarray) -> None:
    """A chunked, checksummed dataset (fletcher32 needs chunks)."""
    group.create_dataset(key, data=value, chunks=True, fletcher32=True)
