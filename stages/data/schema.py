"""The HDF5 dataset contract (robomimic-style): every key name, the writer, the stats reader.

Layout (fixed by DESIGN.md; ``SCHEMA_VERSION`` bumps on any change)::

    /data                    attrs: total, env_args (JSON), schema_version
    /data/demo_<i>           attrs: num_samples, task, instruction, seed, success, operator
      actions                float32 [T, 8]   a_k: the command sent at t_k, reached at t_{k+1}:
                                              q_d (7) [rad] + gripper command (1) (stages.command)
      obs/<image key>        uint8   [T, H, W, 3]   one frame per chunk, gzip
      obs/<lowdim key>       float32 [T, D]   D from ``OBS_LOWDIM_KEYS``
      timestamps             float64 [T]      [s] since episode start, strictly increasing
      rewards                float32 [T]      1 at the last step of a successful demo, else 0
      dones                  uint8   [T]      1 at the last step
    /mask/train, /mask/valid demo names (fixed-length bytes)
    /stats/actions/{mean,std,min,max}        float32 [8], over the train demos
    /stats/obs/<lowdim key>/{mean,std,min,max}  float32 [D], over the train demos

``std`` is the population standard deviation and may be 0 for a constant signal: consumers
floor it before dividing. Both convert (after writing) and train (before reading) call
the one validator, ``stages.data.validate.validate_dataset`` (also importable from here).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import TracebackType
from typing import Any, final

import h5py
import numpy as np

from stages.data.files import memory_name, write_bytes_atomic
from stages.errors import BadInput

SCHEMA_VERSION = 2  # 2: actions a_k are the commands sent at t_k (stages.command); object pose

# --- key names --------------------------------------------------------------------------------
DATA = "data"
MASK = "mask"
STATS = "stats"
ACTIONS = "actions"
OBS = "obs"
TIMESTAMPS = "timestamps"
REWARDS = "rewards"
DONES = "dones"
TRAIN = "train"
VALID = "valid"
STAT_NAMES = ("mean", "std", "min", "max")

OBS_IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
OBS_LOWDIM_KEYS = {
    "robot0_joint_pos": 7,  # [rad]
    "robot0_joint_vel": 7,  # [rad/s]
    "robot0_joint_torque": 7,  # [N·m] applied at the follower joints, after limits
    "robot0_tau_ext": 7,  # [N·m] estimated torque the environment exerts on the joints
    "robot0_gripper_qpos": 2,  # [m] finger joint positions
    "robot0_eef_pos": 3,  # [m] end-effector position in the world frame
    # the task object's pose in the tcp frame: position [m] (3) + first two rotation columns (6);
    # privileged (simulation state, no sensor gives it): for the `privileged` upper-bound variant
    "privileged_object_pose": 9,
}
ACTION_DIM = 8
PROPRIO_JOIN = "+"  # a proprioception spec names one obs key or several joined: "a+b"


def proprio_keys(spec: str) -> tuple[str, ...]:
    """The obs keys of a proprioception spec ("robot0_joint_pos+privileged_object_pose")."""
    keys = tuple(spec.split(PROPRIO_JOIN))
    unknown = [k for k in keys if k not in OBS_LOWDIM_KEYS]
    if unknown:
        raise BadInput(f"proprioception {spec!r}: unknown obs keys {unknown}; "
                       f"known {', '.join(OBS_LOWDIM_KEYS)}")
    return keys


def proprio_dim(spec: str) -> int:
    """Width of the proprioception vector: the keys' widths, concatenated in order."""
    return sum(OBS_LOWDIM_KEYS[k] for k in proprio_keys(spec))

# attrs every demo group carries (besides num_samples, which the writer sets)
DEMO_ATTRS = ("task", "instruction", "seed", "success", "operator")
DATA_ATTRS = ("total", "env_args", "schema_version")

_GZIP_LEVEL = 4


def demo_name(i: int) -> str:
    """The group name of the i-th demo: ``demo_<i>``."""
    return f"demo_{i}"


def stat_dims() -> dict[str, int]:
    """The keys of the statistics (``"actions"``, ``"obs/<lowdim key>"``) and their widths."""
    return {ACTIONS: ACTION_DIM, **{f"{OBS}/{k}": d for k, d in OBS_LOWDIM_KEYS.items()}}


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
    (:func:`stages.data.files.write_bytes_atomic`) when the ``with`` block ends without an
    exception (or on :meth:`close`); on an exception nothing is written.

    Example::

        with DatasetWriter(out / "dataset.hdf5") as w:
            w.set_env_args({"task": "shaft_in_hole", ...})
            w.add_demo("demo_0", obs, actions, timestamps, attrs)
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        # built in memory, written by write_bytes_atomic at close (a full disk: one OSError)
        self._file: h5py.File | None = h5py.File(memory_name(self.path), "w", driver="core",
                                                 backing_store=False)
        self._data = self._file.create_group(DATA)
        self._env_args: dict[str, Any] = {}
        self._names: dict[str, list[str]] = {TRAIN: [], VALID: []}
        self._total = 0
        self._stats = {key: _RunningStats(d) for key, d in stat_dims().items()}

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
            ([T, D], stored float32); other keys are rejected.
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
        expected = set(OBS_IMAGE_KEYS) | set(OBS_LOWDIM_KEYS)
        if set(obs) != expected:
            raise ValueError(
                f"{name}: obs keys missing {sorted(expected - set(obs))}, "
                f"unknown {sorted(set(obs) - expected)}"
            )
        lowdim = {k: np.asarray(obs[k], np.float32) for k in OBS_LOWDIM_KEYS}
        for k, d in OBS_LOWDIM_KEYS.items():
            if lowdim[k].shape != (n, d):
                raise ValueError(f"{name}: obs/{k} shape {lowdim[k].shape}, expected {(n, d)}")
        for k in OBS_IMAGE_KEYS:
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
        for k in OBS_IMAGE_KEYS:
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


# --- reading ----------------------------------------------------------------------------------
def read_stats(
    h5file_or_path: h5py.File | str | os.PathLike[str],
) -> dict[str, dict[str, np.ndarray]]:
    """Normalisation statistics: ``{"actions": {...}, "obs/<key>": {...}}``, each with
    ``mean, std, min, max`` float32 [D] computed over the train demos."""
    if isinstance(h5file_or_path, h5py.File):
        return _read_stats(h5file_or_path)
    with h5py.File(h5file_or_path, "r") as f:
        return _read_stats(f)


def _read_stats(f: h5py.File) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in stat_dims():
        out[key] = {}
        for s in STAT_NAMES:
            skey = f"{STATS}/{key}/{s}"
            if skey not in f:
                raise BadInput(f"{f.filename}: missing key '/{skey}'")
            out[key][s] = f[skey][()]
    return out


def __getattr__(name: str):
    """``validate_dataset`` and ``DatasetInfo`` from ``stages.data.validate`` (imported on first
    use: that module imports this one)."""
    if name in ("validate_dataset", "DatasetInfo"):
        from stages.data import validate

        return getattr(validate, name)
    raise AttributeError(f"module 'stages.data.schema' has no attribute {name!r}")
