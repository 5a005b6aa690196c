"""A tiny synthetic dataset for the policy and train tests (written with DatasetWriter)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.data import schema
from stages.data.writer import DatasetWriter

INSTRUCTION = "insert the shaft into the hole"


def make_dataset(
    path: Path, demos: int = 2, steps: int = 30, size: int = 32, valid: int = 0, seed: int = 0
) -> Path:
    """``demos`` train (+ ``valid``) demos of ``steps`` samples, ``size``² images.

    Actions are smooth functions of time; a bright square moves across the images with time
    and the torque carries the same phase, so every modality says where in the demo we are.
    """
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    with DatasetWriter(path) as w:
        w.set_env_args(
            {"task": "shaft_in_hole", "rate_hz": 10, "image_size": size, "camera_size": size}
        )
        for i in range(demos + valid):
            phase = np.linspace(0, 1, steps) + 0.1 * rng.standard_normal()
            q = 0.3 * np.sin(2 * np.pi * phase[:, None] + np.arange(7)[None])  # (T, 7) [rad]
            obs = {
                k: rng.normal(size=(steps, d)).astype(np.float32)
                for k, d in schema.OBS_LOWDIM_KEYS.items()
            }
            obs["robot0_joint_pos"] = q.astype(np.float32)
            obs["robot0_joint_torque"] = (
                5 * np.cos(2 * np.pi * phase[:, None]) + np.arange(7)[None]
            ).astype(np.float32)
            for k in schema.OBS_IMAGE_KEYS:
                img = np.full((steps, size, size, 3), 40, np.uint8)
                for t in range(steps):
                    x = int((size - 8) * np.clip(phase[t], 0, 1))
                    img[t, 8:16, x : x + 8] = 220
                obs[k] = img
            actions = np.concatenate([q + 0.05, (phase[:, None] > 0.5)], axis=1)
            w.add_demo(
                schema.demo_name(i),
                obs,
                actions.astype(np.float32),
                np.arange(steps) / 10.0,
                {
                    "task": "shaft_in_hole",
                    "instruction": INSTRUCTION,
                    "seed": i,
                    "success": True,
                    "operator": "scripted",
                },
                split="train" if i < demos else "valid",
            )
    return path
