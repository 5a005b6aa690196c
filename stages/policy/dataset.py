"""The training set in memory, and (observation at t, action chunk t..t+H−1) windows from it.

The whole split is read once into flat arrays (every demo back to back; images stay uint8), so
drawing a batch is a few fancy-indexing operations: no workers, no per-sample Python.

The chunk of sample k is (a_k, ..., a_{k+H-1}), the commands sent at t_k and after (the action
contract, :mod:`stages.sim.command`), written in one of the action modes of
:mod:`stages.policy.actions`: ``absolute`` joint targets q_d [rad] as they are; ``relative``
a_{k+i} − a_{k-1}, from the last command sent before the observation (a_{-1} = the joints at
the reset; the gripper stays absolute), which the executor adds back to the last command it
actually sent; ``measured`` a_{k+i} − q_k, from the joints measured at the observation; ``ee``
the tool poses the commands place the tcp at, in the frame of the measured tool pose at o_k.
A policy whose input carries no joint positions (CRAFT's torque token) cannot know where the
arm is except by eye, so absolute targets make it regress the arm's pose from images; the
other modes ask only where to move from where the arm is (or was last told to be).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.nn import functional as F

from stages.common.errors import BadInput
from stages.data import schema
from stages.data.files import attr_text
from stages.policy import actions as action_space
from stages.policy.variants import ACTION_MODES, COMMAND_OFFSET_KEY, proprio_dim, proprio_keys


@dataclass(frozen=True)
class Demos:
    """N samples of one split, demos concatenated in mask order."""

    # camera key -> uint8 (N, S, S, 3), or with a frozen encoder its cached features
    # float32 (N, 1 + copies, D) (stages.features: copy 0 unshifted)
    images: dict[str, np.ndarray]
    proprio: np.ndarray  # float32 (N, P), the variant's proprioception key
    actions: np.ndarray  # float32 (N, 8)
    demo_end: np.ndarray  # int64 (N,): exclusive end index of the sample's demo
    instruction: np.ndarray  # int64 (N,): index into ``instructions``
    instructions: tuple[str, ...]  # distinct instruction texts, sorted
    joint_pos: np.ndarray  # float32 (N, 7): measured q at the observation
    anchor: np.ndarray  # float32 (N, 7): a_{k-1}, the last command before sample k (relative mode)
    aux: np.ndarray | None = None  # float32 (N, D): auxiliary targets (pretraining), if any
    # the ee action mode's frames (with_tool_poses): float64 (N, 4, 4) tcp poses of the
    # measured joints at each observation and of each command a_k
    tool_pose: np.ndarray | None = None
    command_pose: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)

    @functools.cached_property
    def demo_start(self) -> np.ndarray:
        """int64 (N,): the index of each sample's demo's first sample."""
        n = len(self.demo_end)
        first = np.r_[True, self.demo_end[1:] != self.demo_end[:-1]] if n else np.zeros(0, bool)
        return np.maximum.accumulate(np.where(first, np.arange(n), 0)).astype(np.int64)

    def history(self, idx: np.ndarray, steps: int) -> np.ndarray:
        """int64 (B, steps): the samples k−steps+1 … k for each k of ``idx`` (B,), oldest
        first, at the policy rate; before its demo's start a sample repeats the first (as a
        rollout's first observation stands for the ones before it)."""
        back = np.arange(steps - 1, -1, -1)[None]  # (1, n): n−1 … 0
        return np.maximum(idx[:, None] - back, self.demo_start[idx][:, None])

    @property
    def default_instruction(self) -> str:
        """The most frequent instruction over samples (ties: the first in sorted order)."""
        counts = Counter(self.instruction.tolist())
        return self.instructions[max(sorted(counts), key=lambda i: counts[i])]


def concat_demos(parts: list[Demos]) -> Demos:
    """Several datasets' demos as one (pretraining over every task); instructions are merged
    into one sorted vocabulary. Every part must have the same image keys and sizes."""
    if len(parts) == 1:
        return parts[0]
    shapes = {tuple((k, v.shape[1:]) for k, v in sorted(p.images.items())) for p in parts}
    if len(shapes) != 1:
        raise BadInput(f"datasets differ in cameras or image sizes: {sorted(shapes)}")
    vocab = tuple(sorted({t for p in parts for t in p.instructions}))
    offsets = np.cumsum([0] + [len(p) for p in parts[:-1]])
    return Demos(
        images={k: np.concatenate([p.images[k] for p in parts]) for k in parts[0].images},
        proprio=np.concatenate([p.proprio for p in parts]),
        actions=np.concatenate([p.actions for p in parts]),
        joint_pos=np.concatenate([p.joint_pos for p in parts]),
        anchor=np.concatenate([p.anchor for p in parts]),
        aux=None if any(p.aux is None for p in parts) else np.concatenate([p.aux for p in parts]),
        **{name: (None if any(getattr(p, name) is None for p in parts)
                  else np.concatenate([getattr(p, name) for p in parts]))
           for name in ("tool_pose", "command_pose")},
        demo_end=np.concatenate([p.demo_end + o for p, o in zip(parts, offsets)]),
        instruction=np.concatenate([
            np.array([vocab.index(p.instructions[i]) for i in p.instruction], np.int64)
            for p in parts
        ]),
        instructions=vocab,
    )


JOINT_POS_KEY = "robot0_joint_pos"  # the measured q (a_{-1} of every demo)


def chunk_actions(demos: Demos, idx: np.ndarray, horizon: int, mode: str = "absolute"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The action chunks t..t+H−1 for the samples ``idx`` (B,) in action mode ``mode``.

    The chunk is cut at the demo's end and padded by repeating its last action. ->
    (actions float32 (B, H, A), mask bool (B, H): False on the padding); A = 7 for ``ee``
    (which needs :func:`with_tool_poses`), 8 otherwise.
    """
    if mode not in ACTION_MODES:
        raise BadInput(f"action mode {mode!r}: known {', '.join(ACTION_MODES)}")
    steps = idx[:, None] + np.arange(horizon)[None]  # (B, H)
    end = demos.demo_end[idx][:, None]  # (B, 1)
    mask = steps < end
    at = np.minimum(steps, end - 1)
    actions = demos.actions[at]  # (B, H, 8)
    nq = demos.anchor.shape[1]
    if mode in ("relative", "measured"):
        actions = actions.copy()
        actions[..., :nq] -= (demos.anchor if mode == "relative" else demos.joint_pos)[idx][:, None]
    elif mode == "ee":
        if demos.tool_pose is None or demos.command_pose is None:
            raise ValueError("ee labels need the demos' tool poses: with_tool_poses(demos)")
        pose = action_space.ee_labels(demos.tool_pose[idx], demos.command_pose[at])  # (B, H, 6)
        actions = np.concatenate([pose, actions[..., nq:]], axis=-1)
    return actions, mask


def with_tool_poses(demos: Demos) -> Demos:
    """``demos`` with the tcp poses of its measured joints and of its commands (the ee action
    mode's frames; forward kinematics, about 10 µs a sample). Unchanged if they are there."""
    if demos.tool_pose is not None and demos.command_pose is not None:
        return demos
    nq = demos.joint_pos.shape[1]
    return dataclasses.replace(demos, tool_pose=action_space.tool_poses(demos.joint_pos),
                               command_pose=action_space.tool_poses(demos.actions[:, :nq]))


def previous_commands(actions: np.ndarray, joint_pos: np.ndarray) -> np.ndarray:
    """a_{k-1} (T, 7) for one demo's commands ``actions`` (T, 8): the joint positions at the
    reset for k = 0 (where the follower's reference starts), the previous command after."""
    nq = joint_pos.shape[1]
    return np.concatenate([joint_pos[:1], actions[:-1, :nq]]).astype(np.float32)


def to_absolute(chunk: np.ndarray, mode: str, last_command: np.ndarray | None,
                joint_pos: np.ndarray | None = None) -> np.ndarray:
    """A predicted chunk (H, A) in ``mode`` as absolute commands (H, 8), the inverse of
    :func:`chunk_actions` (:func:`stages.policy.actions.to_commands`): ``last_command`` the
    last command sent (7 or 8,), ``joint_pos`` the joints measured at the observation (7,).
    A new float32 array."""
    return action_space.to_commands(chunk, mode, last_command, joint_pos)


def demo_stats(demos: Demos, horizon: int = 1, mode: str = "absolute", norm: str = "pooled"
               ) -> dict[str, dict[str, np.ndarray]]:
    """Mean and std of the actions and the proprioception over ``demos``, in the layout of
    ``schema.read_stats`` (keys "actions" and "proprio"). Actions in a mode other than
    absolute depend on the offset i in the chunk, so their statistics run over every
    (t, i < horizon) pair: pooled over the offsets (A,), or with ``norm = "per_offset"`` one
    mean and std per offset (H, A) — the first steps, the ones executed, move least."""
    if mode == "absolute" and norm == "pooled":
        actions = demos.actions
    else:
        chunks, mask = chunk_actions(demos, np.arange(len(demos)), horizon, mode)
        if norm == "per_offset":
            w = mask[..., None].astype(np.float64)  # (N, H, 1)
            mean = (chunks * w).sum(0) / w.sum(0).clip(min=1)
            std = np.sqrt((((chunks - mean) ** 2) * w).sum(0) / w.sum(0).clip(min=1))
            return {"actions": {"mean": mean.astype(np.float32), "std": std.astype(np.float32)},
                    "proprio": {"mean": demos.proprio.mean(0), "std": demos.proprio.std(0)}}
        actions = chunks[mask]  # (M, A): the real (unpadded) entries
    return {
        name: {"mean": arr.mean(axis=0), "std": arr.std(axis=0)}
        for name, arr in (("actions", actions), ("proprio", demos.proprio))
    }


def load_demos(
    path: Path,
    names: tuple[str, ...],
    proprio_key: str,
    instructions: tuple[str, ...] | None = None,
    features: Path | None = None,
    aux_key: str | None = None,
) -> Demos:
    """Read the demos ``names`` (e.g. ``DatasetInfo.train_demos``) of a validated dataset.

    instructions: the vocabulary to index into (e.g. the train split's, for the valid split);
    None builds it from these demos. Instructions outside a given vocabulary map to index 0.
    features: a ``stages.features`` file; its cached encoder features stand for the images.
    aux_key: an obs key read as auxiliary targets (``Demos.aux``), e.g. the privileged object
    pose for pretraining's auxiliary loss.
    """
    feature_file = h5py.File(features, "r") if features is not None else None
    with h5py.File(path, "r") as f:
        groups = [f[f"{schema.DATA}/{n}"] for n in names]
        lengths = [int(g.attrs["num_samples"]) for g in groups]
        texts = [attr_text(g.attrs["instruction"]) for g in groups]
        vocab = tuple(sorted(set(texts))) if instructions is None else instructions
        n_total = sum(lengths)
        first = groups[0][schema.OBS]
        if feature_file is None:
            images = {k: np.empty((n_total, *first[k].shape[1:]), np.uint8)
                      for k in schema.OBS_IMAGE_KEYS if k in first}  # the cameras it has
        else:
            cached = feature_file[names[0]]
            images = {k: np.empty((n_total, *cached[k].shape[1:]), np.float32) for k in cached}
        keys = proprio_keys(proprio_key)
        proprio = np.empty((n_total, proprio_dim(proprio_key)), np.float32)
        actions = np.empty((n_total, schema.ACTION_DIM), np.float32)
        joint_pos = np.empty((n_total, schema.OBS_LOWDIM_KEYS[JOINT_POS_KEY]), np.float32)
        anchor = np.empty_like(joint_pos)
        aux = (np.empty((n_total, schema.OBS_LOWDIM_KEYS[aux_key]), np.float32)
               if aux_key is not None else None)
        demo_end = np.empty(n_total, np.int64)
        instruction = np.empty(n_total, np.int64)
        start = 0
        for g, n, text in zip(groups, lengths, texts):
            end = start + n
            source = g[schema.OBS] if feature_file is None else feature_file[g.name.rsplit("/")[-1]]
            for k in images:
                if source[k].shape[0] != n:
                    raise BadInput(f"{features}: {k} of {g.name} has {source[k].shape[0]} "
                                   f"frames, the dataset {n}")
                source[k].read_direct(images[k], dest_sel=np.s_[start:end])
            actions[start:end] = g[schema.ACTIONS][()]
            joint_pos[start:end] = g[schema.OBS][JOINT_POS_KEY][()]
            anchor[start:end] = previous_commands(actions[start:end], joint_pos[start:end])
            derived = {COMMAND_OFFSET_KEY: anchor[start:end] - joint_pos[start:end]}
            proprio[start:end] = np.concatenate(
                [derived[k] if k in derived else g[schema.OBS][k][()] for k in keys], axis=1)
            if aux is not None:
                aux[start:end] = g[schema.OBS][aux_key][()]
            demo_end[start:end] = end
            instruction[start:end] = vocab.index(text) if text in vocab else 0
            start = end
    if feature_file is not None:
        feature_file.close()
    return Demos(images, proprio, actions, demo_end, instruction, vocab, joint_pos, anchor, aux)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Shift each image by up to ±pad px in x and y, replicating the border (DrQ-style).

    images: uint8 (B, S, S, 3) -> uint8 (B, S, S, 3).
    """
    if pad <= 0:
        return images
    b, h, w, _ = images.shape
    shift = torch.randint(-pad, pad + 1, (b, 2), generator=generator)  # (B, 2) [px]
    rows = (torch.arange(h)[None] + shift[:, :1]).clamp(0, h - 1)  # (B, S)
    cols = (torch.arange(w)[None] + shift[:, 1:]).clamp(0, w - 1)  # (B, S)
    return images[torch.arange(b)[:, None, None], rows[:, :, None], cols[:, None, :]]


def gaussian_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Blur each image with an isotropic Gaussian of std ``sigma`` [px] (FACTR's curriculum).

    images: uint8 (B, S, S, 3) -> float32 (B, S, S, 3) in [0, 255] (the network takes both);
    σ ≤ 0.05 px returns ``images`` unchanged. Separable kernel of radius ⌈3σ⌉, replicated
    borders, so a constant image stays constant.
    """
    if sigma <= 0.05:
        return images
    _, h, w, c = images.shape
    radius = min(math.ceil(3.0 * sigma), h - 1, w - 1)
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()  # (2r + 1,)
    img = images.permute(0, 3, 1, 2).to(torch.float32)  # (B, 3, S, S)
    img = F.pad(img, (radius, radius, radius, radius), mode="replicate")
    img = F.conv2d(img, k.view(1, 1, 1, -1).repeat(c, 1, 1, 1), groups=c)  # along x
    img = F.conv2d(img, k.view(1, 1, -1, 1).repeat(c, 1, 1, 1), groups=c)  # along y
    return img.permute(0, 2, 3, 1).contiguous()  # (B, S, S, 3)


def window_batch(
    demos: Demos,
    index: torch.Tensor,
    horizon: int,
    language: torch.Tensor,
    image_shift: int = 0,
    generator: torch.Generator | None = None,
    action_mode: str = "absolute",
    obs_steps: int = 1,
) -> dict:
    """The batch for sample indices ``index`` (B,), in the layout ``PolicyNet.loss`` takes.

    The chunk t..t+H−1 in ``action_mode`` (:func:`chunk_actions`); ``mask`` is False on the
    padding. language: (num_instructions, 384) embeddings. obs_steps n > 1: each observation
    is its last n (:meth:`Demos.history`), images (B, n, S, S, 3) or features (B, n, D) and
    proprio (B, n, P), oldest first; a sample's cached-feature copy (its augmentation) is
    the same over its history.
    """
    idx = index.numpy()
    actions, mask = chunk_actions(demos, idx, horizon, action_mode)
    at = demos.history(idx, obs_steps) if obs_steps > 1 else idx  # (B, n) or (B,)
    images = {}
    for k, arr in demos.images.items():
        if arr.ndim == 3:  # cached features (N, 1 + copies, D): a random copy, or copy 0
            copy = (torch.randint(arr.shape[1], (len(idx),), generator=generator).numpy()
                    if generator is not None else np.zeros(len(idx), np.int64))
            images[k] = torch.from_numpy(arr[at, copy[:, None] if at.ndim == 2 else copy])
            continue
        img = torch.from_numpy(arr[at])  # (B, S, S, 3) or (B, n, S, S, 3)
        if generator is not None:
            img = random_shift(img.reshape(-1, *img.shape[-3:]), image_shift,
                               generator).reshape(img.shape)
        images[k] = img
    extra = {"aux": torch.from_numpy(demos.aux[idx])} if demos.aux is not None else {}
    return {
        **extra,
        "images": images,
        "language": language[torch.from_numpy(demos.instruction[idx])],  # (B, 384)
        "proprio": torch.from_numpy(demos.proprio[at]),  # (B, P) or (B, n, P)
        "actions": torch.from_numpy(actions),  # (B, H, A)
        "mask": torch.from_numpy(mask),  # (B, H)
    }
