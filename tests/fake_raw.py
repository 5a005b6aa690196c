"""A tiny raw episode writer for tests, following docs/ARCHITECTURE.md ("Raw episode file").

Signals are affine in time (so interpolation is exact), the command stream runs at 20 Hz from
t = 0, and every camera frame k is filled with the value k (so tests can see which frame a
policy step took).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

FOLLOWER_HZ, LEADER_HZ, CAMERA_HZ, COMMAND_HZ = 500.0, 250.0, 30.0, 20.0
CAMERA_T0_S = 0.01  # cameras start a little late: the policy clock starts at the next command
Q_SLOPE = np.linspace(0.1, 0.7, 7)  # [rad/s]
Q_OFFSET = np.linspace(-1.0, 1.0, 7)  # [rad]


def follower_q(t: np.ndarray) -> np.ndarray:
    """The follower's joint positions [rad], (N, 7)."""
    return Q_OFFSET + np.outer(t, Q_SLOPE)


def leader_q(t: np.ndarray) -> np.ndarray:
    """The leader's joint positions [rad], (N, 7): the follower's, 10 mrad ahead."""
    return follower_q(t) + 0.01


def command_q(t: np.ndarray) -> np.ndarray:
    """The commands sent [rad], (N, 7): the leader's, plus a ripple that interpolation of the
    leader could not give, so a test can tell the command stream from the leader's."""
    return leader_q(t) + 0.001 * np.sin(40.0 * t)[:, None]


def write_raw_episode(
    episodes_dir: Path,
    seed: int,
    *,
    success: bool = True,
    duration_s: float = 1.0,
    camera_size: int = 32,
    task: str = "shaft_in_hole",
    variant: str = "nominal",
) -> Path:
    """Write ``episodes_dir/episode_<seed>.h5`` and return its path."""
    episodes_dir.mkdir(parents=True, exist_ok=True)
    path = episodes_dir / f"episode_{seed}.h5"
    t_f = np.arange(0.0, duration_s, 1 / FOLLOWER_HZ)
    t_l = np.arange(0.0, duration_s, 1 / LEADER_HZ)
    t_c = np.arange(CAMERA_T0_S, duration_s, 1 / CAMERA_HZ)
    t_a = np.arange(round(duration_s * COMMAND_HZ)) / COMMAND_HZ
    env_args = {
        "rates": {"follower": FOLLOWER_HZ, "leader": LEADER_HZ, "camera": CAMERA_HZ,
                  "command": COMMAND_HZ},
        "cameras": ["agentview", "robot0_eye_in_hand"],
        "camera_size": camera_size,
        "robot": "panda",
    }
    with h5py.File(path, "w") as f:
        f.attrs.update(
            schema="craft-raw/2",
            task=task,
            variant=variant,
            instruction="insert the shaft into the hole",
            seed=seed,
            success=success,
            operator="scripted",
            duration_s=duration_s,
            env_args=json.dumps(env_args),
        )
        n = len(t_f)
        fo = f.create_group("follower")
        fo["t"] = t_f
        fo["q"] = follower_q(t_f)
        fo["dq"] = np.tile(Q_SLOPE, (n, 1))
        fo["tau"] = np.outer(t_f, np.arange(7.0))
        fo["tau_ext"] = -np.outer(t_f, np.ones(7))
        fo["gripper_qpos"] = np.full((n, 2), 0.01)
        fo["eef_pos"] = np.column_stack([t_f, 2 * t_f, 0.5 + 0 * t_f])
        fo["object_pose"] = np.column_stack([t_f, -t_f, 0 * t_f, np.tile([1.0, 0, 0, 0, 1, 0], (n, 1))])
        le = f.create_group("leader")
        le["t"] = t_l
        le["q"] = leader_q(t_l)
        le["gripper"] = (t_l >= 0.5).astype(np.float64)
        le["tau_feedback"] = np.zeros((len(t_l), 7))
        co = f.create_group("command")
        co["t"] = t_a
        co["q"] = command_q(t_a)
        co["gripper"] = (t_a >= 0.5).astype(np.float64)
        for name in env_args["cameras"]:
            k = np.arange(len(t_c), dtype=np.uint8)
            rgb = np.broadcast_to(k[:, None, None, None], (len(t_c), camera_size, camera_size, 3))
            cam = f.create_group(f"camera/{name}")
            cam["t"] = t_c
            cam["rgb"] = np.ascontiguousarray(rgb)
    return path
