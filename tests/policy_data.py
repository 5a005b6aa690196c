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


def tiny_policy_net(head: str = "flow", horizon: int = 4):
    """An untrained tiny policy (torch seed 0): torque proprioception, VIB, both cameras."""
    import torch

    from stages.policy.model import ModelConfig, PolicyNet

    torch.manual_seed(0)
    return PolicyNet(ModelConfig(
        head=head, cameras=schema.OBS_IMAGE_KEYS, proprio_key="robot0_joint_torque",
        proprio_dim=7, vib=True, horizon=horizon, d_model=32, heads=2, cnn_width=16,
        image_feat_dim=32, fused_dim=64, bottleneck_dim=16))


def save_shaft_policy(out: Path, image_size: int = 16, camera_size: int = 32,
                      horizon: int = 4) -> Path:
    """``tiny_policy_net("flow")`` saved as a shaft_in_hole checkpoint with relative actions:
    small joint steps from the last command sent, the fingers on the shaft."""
    import torch

    from stages.policy.checkpoint import save_model
    from stages.tasks import TASKS

    net = tiny_policy_net("flow", horizon)
    finger = TASKS["shaft_in_hole"].finger_m
    net.set_normalization(np.r_[np.zeros(7), finger], np.r_[np.full(7, 0.01), 1e-3],
                          np.zeros(7), np.full(7, 5.0))
    instruction = TASKS["shaft_in_hole"].instruction
    meta = {"rate_hz": 20, "image_size": image_size, "camera_size": camera_size,
            "task": "shaft_in_hole", "variant": "craft", "policy": "flow", "chunk": horizon,
            "instruction": instruction, "action_mode": "relative"}
    save_model(out, net, torch.nn.functional.normalize(torch.randn(1, 384), dim=-1),
               {"train": {}, "variant": {}, "env_args": {}, "instructions": [instruction],
                "meta": meta})
    return out
