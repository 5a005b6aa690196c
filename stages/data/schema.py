"""The HDF5 dataset contract (robomimic-style): every key name, the writer, the stats reader.

Layout (this docstring is its definition; ``SCHEMA_VERSION`` bumps on any change)::

    /data                    attrs: total, env_args (JSON), schema_version,
                                    missing_streams (JSON list, ``[]`` when none is missing)
    /data/demo_<i>           attrs: num_samples, task, instruction, seed, success, operator
      actions                float32 [T, 8]   a_k: the command sent at t_k, reached at t_{k+1}:
                                              q_d (7) [rad] + gripper command (1) (stages.sim.command)
      obs/<image key>        uint8   [T, H, W, 3]   one frame per chunk, gzip
      obs/<lowdim key>       float32 [T, D]   D from ``OBS_LOWDIM_KEYS``
      timestamps             float64 [T]      [s] since episode start, strictly increasing
      rewards                float32 [T]      1 at the last step of a successful demo, else 0
      dones                  uint8   [T]      1 at the last step
    /mask/train, /mask/valid demo names (fixed-length bytes)
    /stats/actions/{mean,std,min,max}        float32 [8], over the train demos
    /stats/obs/<lowdim key>/{mean,std,min,max}  float32 [D], over the train demos

``std`` is the population standard deviation and may be 0 for a constant signal: consumers
floor it before dividing.

Optional streams (``OPTIONAL_STREAMS``): a dataset imported from another recorder (``craft
convert --from robomimic``) may lack some obs keys — every low-dim key but
``robot0_joint_pos``, and either camera (one is required). Those it lacks are *named* in the
``/data`` attr ``missing_streams`` and *absent* (never zero-filled): no ``obs/<key>`` in any
demo, no ``/stats/obs/<key>``. A dataset of ``craft convert RAW`` lacks none. A consumer that
needs a missing key refuses, naming it (``stages.policy.variants.check_streams``). An imported
demo keeps the file's own rewards and dones when it has them.

:mod:`stages.data.writer` writes the file, :mod:`stages.data.validate` checks it (convert after
writing, train before reading).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import h5py
import numpy as np

from stages.common.errors import BadInput

# 2: actions a_k are the commands sent at t_k (stages.sim.command); object pose
# 3: optional streams, named in /data attr missing_streams (a version-2 file lacks none)
SCHEMA_VERSION = 3
READ_VERSIONS = (2, 3)  # the versions the validator accepts

# --- key names --------------------------------------------------------------------------------
DATASET_FILE = "dataset.hdf5"  # in a convert artifact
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
# env_args as robomimic's EnvUtils reads them: type (EnvType.GYM_TYPE), env_name (the task's
# gymnasium id, stages.gym_env) and env_kwargs (what gymnasium.make takes beside it)
GYM_ENV_TYPE = 2


def env_id(task: str) -> str:
    """The gymnasium id of ``task``: ``shaft_in_hole`` -> ``craft/ShaftInHole-v0``."""
    return "craft/" + "".join(word.capitalize() for word in task.split("_")) + "-v0"

REQUIRED_OBS_KEYS = ("robot0_joint_pos",)  # the anchor of relative actions (stages.policy.dataset)
# what an imported dataset may lack (named in /data attr missing_streams); at most one camera
# the command rates a dataset may have [Hz] (env_args rate_hz, convert --rate)
MIN_RATE_HZ, MAX_RATE_HZ = 0.1, 500
OPTIONAL_STREAMS = (*OBS_IMAGE_KEYS, *(k for k in OBS_LOWDIM_KEYS if k not in REQUIRED_OBS_KEYS))
MISSING_STREAMS = "missing_streams"  # the /data attr
PROPRIO_JOIN = "+"  # a proprioception spec names one obs key or several joined: "a+b"


def dataset_file(path: str | os.PathLike[str]) -> Path:
    """The dataset file of a convert artifact (a directory), or ``path`` itself."""
    p = Path(path)
    return p / DATASET_FILE if p.is_dir() else p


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
DATA_ATTRS = ("total", "env_args", "schema_version", MISSING_STREAMS)

def demo_name(i: int) -> str:
    """The group name of the i-th demo: ``demo_<i>``."""
    return f"demo_{i}"


def stat_dims(missing: tuple[str, ...] | list[str] = ()) -> dict[str, int]:
    """The keys of the statistics (``"actions"``, ``"obs/<lowdim key>"``) and their widths,
    without those of the ``missing`` streams."""
    return {ACTIONS: ACTION_DIM,
            **{f"{OBS}/{k}": d for k, d in OBS_LOWDIM_KEYS.items() if k not in missing}}


def check_missing(missing: object) -> tuple[str, ...]:
    """``missing`` (a list of stream names) checked and in schema order: ValueError naming a
    name that is not an optional stream, or both cameras (a dataset has at least one)."""
    if not isinstance(missing, (list, tuple)) or not all(isinstance(m, str) for m in missing):
        raise ValueError(f"missing streams must be a list of names, got {missing!r}")
    wrong = [m for m in missing if m not in OPTIONAL_STREAMS]
    if wrong:
        required = [m for m in wrong if m in (*REQUIRED_OBS_KEYS, ACTIONS)]
        what = "required" if required else "not an obs key"
        raise ValueError(f"missing streams {wrong}: {what} (optional: {', '.join(OPTIONAL_STREAMS)})")
    if all(k in missing for k in OBS_IMAGE_KEYS):
        raise ValueError(f"missing streams {sorted(missing)}: both cameras; a dataset needs one")
    return tuple(k for k in OPTIONAL_STREAMS if k in missing)


def cameras(missing: tuple[str, ...] | list[str] = ()) -> tuple[str, ...]:
    """The image keys of a dataset that lacks ``missing``, in schema order."""
    return tuple(k for k in OBS_IMAGE_KEYS if k not in missing)


def lowdim_keys(missing: tuple[str, ...] | list[str] = ()) -> dict[str, int]:
    """The low-dim obs keys (and widths) of a dataset that lacks ``missing``."""
    return {k: d for k, d in OBS_LOWDIM_KEYS.items() if k not in missing}


def missing_streams(h5file_or_path: h5py.File | str | os.PathLike[str]) -> tuple[str, ...]:
    """The ``missing_streams`` of a dataset file (``()`` for a version-2 file, which has no
    such attr); BadInput (one line) when the file cannot be read or the attr is malformed."""
    if isinstance(h5file_or_path, h5py.File):
        return _missing(h5file_or_path)
    try:
        with h5py.File(h5file_or_path, "r") as f:
            return _missing(f)
    except OSError as e:
        raise BadInput(f"{h5file_or_path}: not an HDF5 file or truncated "
                       f"({' '.join(str(e).split())})") from None


def _missing(f: h5py.File) -> tuple[str, ...]:
    if DATA not in f:
        raise BadInput(f"{f.filename}: missing group '/{DATA}'")
    raw = f[DATA].attrs.get(MISSING_STREAMS)
    if raw is None:
        return ()
    try:
        return check_missing(json.loads(raw))
    except ValueError as e:  # JSONDecodeError is one
        raise BadInput(f"{f.filename}: /{DATA} attr {MISSING_STREAMS}: {e}") from None



# --- reading ----------------------------------------------------------------------------------
def read_stats(
    h5file_or_path: h5py.File | str | os.PathLike[str],
) -> dict[str, dict[str, np.ndarray]]:
    """Normalisation statistics: ``{"actions": {...}, "obs/<key>": {...}}``, each with
    ``mean, std, min, max`` float32 [D] computed over the train demos (no entry for a missing
    stream)."""
    if isinstance(h5file_or_path, h5py.File):
        return _read_stats(h5file_or_path)
    with h5py.File(h5file_or_path, "r") as f:
        return _read_stats(f)


def _read_stats(f: h5py.File) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in stat_dims(_missing(f)):
        out[key] = {}
        for s in STAT_NAMES:
            skey = f"{STATS}/{key}/{s}"
            if skey not in f:
                raise BadInput(f"{f.filename}: missing key '/{skey}'")
            out[key][s] = f[skey][()]
    return out


def valid_indices(n: int, valid_fraction: float, seed: int) -> set[int]:
    """Indices of the valid demos: a seeded permutation; at least one train demo, and at least
    one valid demo when there are two or more and ``valid_fraction > 0``."""
    if n < 2 or valid_fraction <= 0:
        return set()
    n_valid = min(n - 1, max(1, math.floor(valid_fraction * n + 0.5)))
    perm = np.random.default_rng(seed).permutation(n)
    return {int(i) for i in perm[:n_valid]}
