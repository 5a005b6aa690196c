"""Checkpoints without pickle, and the inference-side :class:`Policy`.

A checkpoint directory holds
    model.safetensors   the network's state dict (weights + normalisation buffers) and
                        ``language.embeddings`` (N, 384): one row per training instruction
    config.json         {"format", "model": ModelConfig, "train": TrainConfig, "variant",
                         "env_args", "instructions": [N texts], "meta": {...}}
Training's periodic checkpoints add the optimizer's state (:mod:`stages.policy.train_state`).
Every file is written to a temporary name and ``os.replace``d. Weights with a NaN or an Inf are
never saved (StageFailed) nor loaded (BadInput).
"""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from stages.common.chunks import ACTION_STEPS, ChunkQueue
from stages.common.errors import BadInput, StageFailed
from stages.common.files import atomic_file, write_json_atomic
from stages.data.images import resize_images
from stages.policy.dataset import JOINT_POS_KEY, to_absolute
from stages.policy.model import ModelConfig, PolicyNet
from stages.policy.variants import COMMAND_OFFSET_KEY, proprio_keys

FORMAT = "craft-policy/2"  # 2: actions under the command contract of stages.sim.command
MODEL_FILE, CONFIG_FILE = "model.safetensors", "config.json"
LANG_KEY = "language.embeddings"


def save_tensors_atomic(path: Path, tensors: dict, metadata: dict | None = None) -> None:
    """``tensors`` as a safetensors file at ``path``, written atomically."""
    with atomic_file(path) as tmp:
        save_file({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()},
                  str(tmp), metadata=metadata)


def save_model(
    ckpt_dir: Path,
    net: PolicyNet,
    embeddings: torch.Tensor,
    config: dict,
    state: dict[str, torch.Tensor] | None = None,
) -> None:
    """Write model.safetensors and config.json (``config`` must already hold everything but
    the format tag and the model dims). state: the weights to store instead of ``net``'s own
    (e.g. their exponential moving average); same keys as ``net.state_dict()``."""
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.cpu() for k, v in (state or net.state_dict()).items()}
    tensors[LANG_KEY] = embeddings.cpu()
    bad = non_finite(tensors)
    if bad:
        raise StageFailed(f"refusing to save a policy with non-finite weights: {len(bad)} of "
                          f"{len(tensors)} tensors ({', '.join(bad[:3])}); training diverged")
    save_tensors_atomic(ckpt_dir / MODEL_FILE, tensors)
    model_cfg = {**dataclasses.asdict(net.cfg), "cameras": list(net.cfg.cameras)}
    write_json_atomic(ckpt_dir / CONFIG_FILE, {**config, "format": FORMAT, "model": model_cfg})


def non_finite(tensors: dict[str, torch.Tensor]) -> list[str]:
    """The names of the floating-point tensors that hold a NaN or an Inf, sorted."""
    return sorted(k for k, v in tensors.items()
                  if v.is_floating_point() and not bool(torch.isfinite(v).all()))


def training_settings(ckpt_dir: Path) -> dict | None:
    """The training settings a checkpoint (a train or pretrain artifact) was trained with, from
    its config.json; None where it records none."""
    try:
        trained = json.loads((Path(ckpt_dir) / CONFIG_FILE).read_text())["train"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not isinstance(trained, dict):
        return None
    # what a diffusion head was trained to predict before it was a setting: x0 ("sample")
    return {"diffusion_prediction": LEGACY_PREDICTION, **trained}


LEGACY_PREDICTION = "sample"  # a checkpoint's diffusion_prediction where it records none


def load_model(ckpt_dir: Path) -> tuple[PolicyNet, torch.Tensor, dict]:
    """-> (network in eval mode, instruction embeddings (N, 384), config.json contents)."""
    ckpt_dir = Path(ckpt_dir)
    try:
        config = json.loads((ckpt_dir / CONFIG_FILE).read_text())
        tensors = load_file(str(ckpt_dir / MODEL_FILE))
    except (OSError, ValueError) as e:  # missing file, bad JSON, truncated safetensors
        raise BadInput(f"not a policy checkpoint: {ckpt_dir} ({e})") from e
    if config.get("format") != FORMAT:
        old = config.get("format") == "craft-policy/1"
        raise BadInput(
            f"{ckpt_dir / CONFIG_FILE}: format {config.get('format')!r}, expected {FORMAT!r}"
            + ("; it was trained on actions of the old contract (one step late), train again"
               if old else "")
        )
    bad = non_finite(tensors)
    if bad:
        raise BadInput(f"{ckpt_dir / MODEL_FILE}: {len(bad)} of {len(tensors)} tensors hold "
                       f"NaN or Inf ({', '.join(bad[:3])}); not a usable policy")
    embeddings = tensors.pop(LANG_KEY)
    net = PolicyNet(ModelConfig.from_json(config["model"]))
    net.load_state_dict(tensors)
    return net.eval(), embeddings, config


class Policy:
    """A trained policy for closed-loop use: ``reset(seed)``, then each policy tick either
    ``select_action(obs)`` (one action, chunks queued and images resized as ``craft eval``
    does) or ``predict(obs)`` (the whole chunk, for an executor of your own).

    meta: rate_hz, image_size, camera_size, task, variant, policy, chunk, instruction (the
    training instruction used when predict gets none). The network stays on the CPU unless
    moved (``policy.net.to(device)``); the sampling noise is drawn on the CPU either way.
    """

    def __init__(self, net: PolicyNet, embeddings: torch.Tensor, config: dict):
        self.net = net.eval()
        self.config = config
        self._embeddings = {text: embeddings[i] for i, text in enumerate(config["instructions"])}
        self.meta = dict(config["meta"])
        self._generator = torch.Generator().manual_seed(0)
        self._queue = ChunkQueue()
        self._last_action: np.ndarray | None = None
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=self.obs_steps - 1)

    @property
    def obs_steps(self) -> int:
        """Observations per prediction: > 1 when trained with a history (``obs_steps``)."""
        return int(self.net.cfg.obs_steps)

    def reset(self, seed: int = 0, *, action_steps: int = ACTION_STEPS,
              temporal_ensemble: float = 0.0) -> None:
        """Start an episode: re-seed the sampler's noise (same seed -> same actions) and empty
        :meth:`select_action`'s queue; ``action_steps`` / ``temporal_ensemble``: how it uses
        the chunks, as ``craft eval``'s options of the same names (their defaults too)."""
        self._generator = torch.Generator().manual_seed(int(seed))
        self._queue = ChunkQueue(action_steps, temporal_ensemble)
        self._last_action = None
        self._history.clear()

    def observe(self, obs: dict[str, np.ndarray], last_command: np.ndarray | None = None) -> None:
        """Keep this tick's observation for the next predictions' history (a policy trained
        with ``obs_steps`` > 1; a no-op otherwise). Call it once per policy tick, after the
        tick's :meth:`predict` if there is one: ``craft eval`` does (``rollout``'s
        ``observe``), and so does :meth:`select_action`. ``last_command``: as for predict,
        needed when the proprioception has the command offset."""
        if self.obs_steps > 1:
            self._history.append(self._frame(self.resized(obs), last_command))

    def resized(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """``obs`` with its camera images (any square size) resized to ``meta["image_size"]``,
        as the dataset's were (:func:`stages.data.images.resize_images`)."""
        size = int(self.meta["image_size"])
        out = dict(obs)
        for key in self.net.cfg.cameras:
            if key in out:
                out[key] = resize_images(np.asarray(out[key])[None], size)[0]
        return out

    def select_action(self, obs: dict[str, np.ndarray], instruction: str | None = None,
                      last_command: np.ndarray | None = None) -> np.ndarray:
        """One observation -> the command to send now (8,) (q_d [rad], gripper [m]),
        exactly as ``craft eval`` chooses it: a chunk is predicted when the last one's
        ``action_steps`` are spent (or every tick, ensembled); camera images of any square size
        are resized to ``meta["image_size"]`` as eval resizes them. ``last_command``: the
        command the follower holds (a relative policy's anchor); by default the action this
        method returned last, so only the episode's first call of a relative policy needs it.
        Runs on the torch threads it is given: ``craft eval`` uses one (results are identical
        across thread counts only up to rounding)."""
        if self._queue.due():
            if last_command is None:
                last_command = self._last_action
            self._queue.add(self.predict(self.resized(obs), instruction, last_command))
        self.observe(obs, self._last_action if last_command is None else last_command)
        self._last_action = np.array(self._queue.pop())  # float32; float64 when ensembled
        return self._last_action.copy()

    def _language(self, instruction: str | None) -> torch.Tensor:
        text = self.meta["instruction"] if instruction is None else instruction
        if text not in self._embeddings:  # unseen instruction: embed it (slow import, once)
            from stages.policy.language import embed_instructions

            self._embeddings[text] = torch.from_numpy(embed_instructions([text])[0])
        return self._embeddings[text]

    @property
    def action_mode(self) -> str:
        return self.meta.get("action_mode", "absolute")

    def _frame(self, obs: dict[str, np.ndarray],
               last_command: np.ndarray | None) -> dict[str, np.ndarray]:
        """One observation as the network reads it: each camera's uint8 (S, S, 3) image and
        the proprioception vector float32 (P,) (``PROPRIO``), derived keys computed."""
        cfg, size = self.net.cfg, self.meta.get("image_size")
        keys = proprio_keys(cfg.proprio_key)
        if COMMAND_OFFSET_KEY in keys and COMMAND_OFFSET_KEY not in obs:
            if last_command is None or JOINT_POS_KEY not in obs:
                raise BadInput(f"this policy's proprioception has {COMMAND_OFFSET_KEY}: "
                               f"pass last_command and the observation's {JOINT_POS_KEY!r}")
            nq = len(obs[JOINT_POS_KEY])
            offset = np.asarray(last_command, np.float32)[:nq] - np.asarray(obs[JOINT_POS_KEY])
            obs = {**obs, COMMAND_OFFSET_KEY: offset}
        missing = [k for k in (*cfg.cameras, *keys) if k not in obs]
        if missing:
            raise BadInput(f"observation lacks {missing}; has {sorted(obs)}")
        frame = {}
        for key in cfg.cameras:
            img = np.asarray(obs[key])
            if img.dtype != np.uint8 or img.ndim != 3 or (size and img.shape[:2] != (size, size)):
                raise BadInput(
                    f"{key}: expected uint8 ({size}, {size}, 3), got {img.dtype} {img.shape}"
                )
            frame[key] = np.ascontiguousarray(img)
        frame[PROPRIO] = np.concatenate([np.asarray(obs[k], np.float32).reshape(-1)
                                         for k in keys])
        return frame

    def predict(self, obs: dict[str, np.ndarray], instruction: str | None = None,
                last_command: np.ndarray | None = None, steps: int | None = None) -> np.ndarray:
        """One observation -> the commands a_k..a_{k+H-1}, float32 (H, 8), absolute, in dataset
        units (q_d [rad], gripper [m]); execute them under the action contract (:mod:`stages.sim.command`).

        obs: HDF5 obs keys -> arrays of one time step: images uint8 (S, S, 3) with
        S = meta["image_size"] and the proprioception key float (P,); ``robot0_joint_pos``
        too for the measured and ee action modes (``action_mode``), whose chunks start from
        the measured joints. last_command: the last command sent to the follower (7 or 8,),
        which a relative chunk is added to and an ee chunk's IK starts from (``Env.command``
        in the simulation). A policy with an observation history (``obs_steps`` > 1) reads
        the frames :meth:`observe` kept before this one too. steps: only the chunk's first
        ``steps`` commands (those executed before the next prediction: an ee chunk's IK solves
        no more; the same numbers as the whole chunk's first rows); None: all H.
        """
        dev = self.net.device
        if self.action_mode in ("relative", "ee") and last_command is None:
            raise BadInput(f"this policy predicts {self.action_mode} actions: pass "
                           "last_command, the last command sent to the follower")
        joint_pos = obs.get(JOINT_POS_KEY)
        if self.action_mode in ("measured", "ee") and joint_pos is None:
            raise BadInput(f"this policy predicts {self.action_mode} actions: the observation "
                           f"needs {JOINT_POS_KEY!r}, the measured joint positions")
        frames = [self._frame(obs, last_command)]
        if self.obs_steps > 1:  # the history before it, its oldest repeated back to n frames
            frames = [*self._history, *frames][-self.obs_steps:]
            frames = [frames[0]] * (self.obs_steps - len(frames)) + frames

        def stacked(key: str) -> torch.Tensor:  # (1, ...) or (1, n, ...) with a history
            x = torch.from_numpy(np.stack([f[key] for f in frames]))
            return (x[None] if self.obs_steps > 1 else x).to(dev)

        images = {key: stacked(key) for key in self.net.cfg.cameras}
        proprio = stacked(PROPRIO)
        lang = self._language(instruction)[None]  # (1, 384)
        sampled = self.net.sample(images, lang.to(dev), proprio.to(dev), self._generator)
        chunk = sampled[0].cpu().numpy().astype(np.float32)[:steps]  # (H or steps, A)
        return to_absolute(chunk, self.action_mode, last_command, joint_pos)


PROPRIO = "proprio"  # a frame's proprioception vector (Policy._frame)


def load_policy(checkpoint_dir: Path) -> Policy:
    """The policy saved in ``checkpoint_dir`` (a train artifact); BadInput if it is not one."""
    net, embeddings, config = load_model(Path(checkpoint_dir))
    return Policy(net, embeddings, config)
