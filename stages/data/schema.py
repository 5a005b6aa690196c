"""The HDF5 dataset contract (robomimic-style): every key name, the writer, the stats reader.

Layout (this docstring is its definition; ``SCHEMA_VERSION`` bumps on any change)::

    /data                    attrs: total, env_args (JSON), schema_version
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
floor it before dividing. :mod:`stages.data.writer` writes the file, :mod:`stages.data.validate`
checks it (convert after writing, train before reading).
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from stages.common.errors import BadInput

SCHEMA_VERSION = 2  # 2: actions a_k are the commands sent at t_k (stages.sim.command); object pose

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
DATA_ATTRS = ("total", "env_args", "schema_version")

def demo_name(i: int) -> str:
    """The group name of the i-th demo: ``demo_<i>``."""
    return f"demo_{i}"


def stat_dims() -> dict[str, int]:
    """The keys of the statistics (``"actions"``, ``"obs/<lowdim key>"``) and their widths."""
    return {ACTIONS: ACTION_DIM, **{f"{OBS}/{k}": d for k, d in OBS_LOWDIM_KEYS.items()}}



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
