"""The policy's training configuration: one small typed config per concern, and its schedules.

    ChoiceConfig       policy (the action head), variant, proprio, encoder
    OptimConfig        steps, batch size, AdamW, the learning-rate schedule, EMA, seed
    DataConfig         the chunk, the action space and its normalisation, history, augmentation
    ArchConfig         the network's widths and the camera encoders' stride
    BottleneckConfig   the VIB: width of F_c, λ(0) (or its calibration), T_decay, initial σ
    BlurConfig         FACTR's image-blur curriculum
    SamplingConfig     inference steps (flow: Euler, diffusion: DDIM)
    DiffusionConfig    the diffusion head's noise levels and β schedule
    ActConfig          ACT's CVAE
    MonitorConfig      periodic checkpoints, snapshots, the reliance diagnostic
    AuxConfig          pretraining's auxiliary pose loss (the pretrain stage's config only)

:class:`PolicyTrainingConfig` composes them; the train stage's config (``stages.train``) is
one, and the pretrain stage's adds :class:`AuxConfig`. A recipe's ``[train.options]`` and
the command line name every field flat (``lr``, ``d_model``): the names are unique across
the concerns. The policy modules type what they read with the concern it belongs to, and
the schedules (:func:`learning_rate`, :func:`blur_at`, :func:`t_decay_steps`,
:func:`checkpoint_every`) are functions of a config, not methods, so a config is data.

Each field is a setting (:func:`stages.common.settings.setting`): its default, bounds and help
live here once; the composed config checks them all when it is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from stages.common.errors import BadInput
from stages.common.schedules import (
    BETA_SCHEDULES,
    BLUR_SCHEDULES,
    DIFFUSION_PREDICTIONS,
    blur_sigma,
    warmup_cosine_lr,
    warmup_lr,
)
from stages.common.settings import MAX_SEED, check, setting
from stages.policy.variants import ACTION_MODES, ACTION_NORMS, check_policy, get_variant

LR_SCHEDULES = ("cosine", "constant")
PRECISIONS = ("fp32", "bf16")  # stages.policy.trainer.forward_precision
ENCODERS = ("train", "frozen")
KEYPOINT_STRIDES = (8, 16)  # stages.policy.encoders.ConvEncoder's total stride


@dataclass(frozen=True)
class ChoiceConfig:
    """What is trained: the backbone, the variant and what the encoders do."""

    PANEL: ClassVar[str] = "What is trained"  # the group of its options in --help

    policy: str = setting(
        "flow", "Backbone: flow (pi0-style flow matching, Euler sampling) | diffusion (RDT-style "
        "diffusion transformer, DDPM/DDIM) | act (ACT-style chunking decoder, L1).",
        choices=check_policy)
    variant: str = setting(
        "craft", "craft (VIB + torque: the paper's) | craft-q (VIB + torque + joint positions, "
        "for absolute actions) | base (joint positions) | vib (VIB + positions) | force "
        "(torque, no VIB) | factr (torque token, images blurred by a decaying Gaussian "
        "curriculum) | privileged (base + the object's true pose: an upper bound) | "
        "privileged-force (privileged + torque: the upper bound with force).",
        choices=get_variant)
    proprio: str = setting(
        "", "The proprioception token's obs keys joined by '+', in place of the variant's "
        "(e.g. robot0_joint_pos+robot0_joint_vel; robot0_joint_torque is CRAFT's; "
        "robot0_command_offset, derived: the last command minus the measured joints, how far "
        "the impedance spring is stretched); a leading '+' adds the keys to the variant's "
        "(+robot0_joint_vel: every variant also gets the joint velocities); '': the "
        "variant's own.")
    encoder: str = setting(
        "train", "train: the image encoders learn with the rest, on images | frozen: the base's "
        "encoders stay as pretrained; their features of the dataset are computed once and "
        "cached (the features stage), and training reads them (needs a base).",
        choices=ENCODERS)


@dataclass(frozen=True)
class OptimConfig:
    """The optimisation: AdamW, its learning-rate schedule, the weights' EMA, the seed."""

    PANEL: ClassVar[str] = "Optimisation"  # the group of its options in --help

    steps: int = setting(2000, "Optimizer steps.", low=1, high=10_000_000)
    batch_size: int = setting(32, "Samples (windows) per optimizer step.", low=1, high=65_536)
    lr: float = setting(3e-4, "AdamW peak learning rate, after a linear warm-up.", above=0)
    warmup_steps: int = setting(50, "Steps of the learning rate's linear warm-up.", low=0)
    lr_schedule: str = setting("cosine", "After the warm-up: cosine (decay to lr_min_ratio * "
                               "lr) | constant.", choices=LR_SCHEDULES)
    lr_min_ratio: float = setting(0.1, "The cosine decay's final lr / peak lr.", low=0, high=1)
    weight_decay: float = setting(1e-4, "AdamW's decoupled weight decay.", low=0)
    grad_clip: float = setting(1.0, "Max global gradient norm.", above=0)
    seed: int = setting(0, "Training seed.", low=0, high=MAX_SEED)
    ema: float = setting(0.999, "EMA decay of the weights; 0 = off. On: the artifact's "
                         "weights are the EMA.", low=0, below=1)
    precision: str = setting(
        "fp32", "The training forward's arithmetic: fp32 | bf16 (torch.autocast: the matrix "
        "products in bfloat16; the weights, gradients, optimizer state and losses stay float32; "
        "inference stays float32). bf16 about halves a cached-feature step on a CPU with "
        "AVX512-BF16 or AMX and on a GPU, and slows a CPU without them (emulated): measure with "
        "benchmarks/train_throughput.py --precision bf16.", choices=PRECISIONS)


@dataclass(frozen=True)
class DataConfig:
    """What a training sample is: the chunk, its action space, the observations, augmentation."""

    PANEL: ClassVar[str] = "Samples and actions"  # the group of its options in --help

    chunk: int = setting(16, "H, actions predicted per observation.", low=1, high=1000)
    action_mode: str = setting(
        "ee", "What a chunk is written in (stages.policy.actions): relative: joint "
        "targets minus the last command sent before the observation | measured: minus the "
        "joints measured at it | absolute: as recorded | ee: the tool poses the commands "
        "place the tcp at, in the measured tool frame, turned into joint targets by IK at "
        "execution.", choices=ACTION_MODES)
    action_norm: str = setting(
        "per_offset", "Action normalisation: pooled (one mean/std per action dimension over the "
        "chunk) | per_offset (one per chunk step and dimension: the executed first steps get "
        "the resolution their small moves need).", choices=ACTION_NORMS)
    obs_steps: int = setting(
        1, "Observations per prediction (Diffusion Policy's n_obs_steps): the last n frames' "
        "camera features and proprioception at the policy rate, oldest first (a demo's first "
        "frame repeated before its start, as a rollout's first observation is).", low=1,
        high=16)
    image_shift: int = setting(4, "Random-shift augmentation; 0 turns it off.", low=0,
                               unit="px")
    max_demos: int = setting(
        0, "Train on the first n training demos of each dataset only (in index order, so a "
        "smaller n is a subset of a larger; the validation demos unchanged): a curve of "
        "success against the number of demos from one dataset. 0: all.", low=0)


@dataclass(frozen=True)
class ArchConfig:
    """The network's widths (:class:`stages.policy.model.ModelConfig` takes them by name)."""

    PANEL: ClassVar[str] = "Architecture"  # the group of its options in --help

    d_model: int = setting(
        128, "Width of the action head's tokens (a multiple of its 4 attention heads); the "
        "head's arithmetic, most of a cached-feature step's, grows with its square.", low=4,
        high=4096)
    cnn_width: int = setting(32, "Channels of the camera encoders' second stage (W/2, W, 2W, "
                             "2W); a multiple of 16 (group norms of 8).", low=16,
                             high=1024)
    keypoint_stride: int = setting(8, "The camera encoders' total stride: 8 (a 12x12 keypoint "
                                   "map at 96 px, 8x8 at 64) | 16 (6x6: coarser, about half "
                                   "the arithmetic).", choices=KEYPOINT_STRIDES)
    image_feat_dim: int = setting(128, "Features per camera after the spatial-softmax "
                                  "keypoints.", low=1, high=4096)


@dataclass(frozen=True)
class BottleneckConfig:
    """The variational information bottleneck and CRAFT's KL weight λ(t) (VIB variants)."""

    PANEL: ClassVar[str] = "Bottleneck (VIB variants)"  # the group of its options in --help

    bottleneck_dim: int = setting(64, "Width of F_c.", low=1, high=4096)
    lambda_init: float = setting(0.1, "λ(0), the initial KL weight (VIB variants only).", low=0)
    lambda_calibrate: float = setting(
        0.0, "> 0: λ(0) is instead calibrated on the first batch so that λ(0)·KL = "
        "lambda_calibrate · L_task there (the KL term matters from step 0 whatever the "
        "bottleneck's width); the value used goes to calibration.json and the summary.", low=0)
    t_decay: float | None = setting(None, "T_decay [steps]; None: t_decay_fraction · steps.",
                                    above=0)
    t_decay_fraction: float = setting(0.2, "T_decay as a share of the run's steps (t_decay "
                                      "unset).", above=0)
    vib_init_sigma: float = setting(
        0.1, "σ of the fresh VIB's posterior, input-independent (log σ² weights 0): small = the "
        "bottleneck starts open, F_c ≈ μ carries the (pretrained) feature; 0: torch's default "
        "initialisation (σ ≈ 1, F_c noise from step 0).", low=0)


@dataclass(frozen=True)
class BlurConfig:
    """FACTR's curriculum: the images blurred by a Gaussian whose σ decays (factr variant)."""

    PANEL: ClassVar[str] = "Blur curriculum (factr)"  # the group of its options in --help

    blur_sigma: float = setting(5.0, "FACTR blur σ at the start [px at the dataset's image "
                                "size] (factr).", low=0)
    blur_schedule: str = setting("linear", "σ → 0: constant | linear | cosine | exponential | "
                                 "step.", choices=BLUR_SCHEDULES)
    blur_hold: float = setting(0.0, "Share of the run held at blur_sigma before the decay "
                               "starts.", low=0, high=1)


@dataclass(frozen=True)
class SamplingConfig:
    """Inference of the generative heads (flow and diffusion)."""

    PANEL: ClassVar[str] = "Sampling (flow, diffusion)"  # the group of its options in --help

    sample_steps: int = setting(10, "Euler (flow) / DDIM (diffusion) steps at inference.",
                                low=1, high=1000)


@dataclass(frozen=True)
class DiffusionConfig:
    """The diffusion head's training noise (diffusion backbone)."""

    PANEL: ClassVar[str] = "Diffusion head"  # the group of its options in --help

    diffusion_steps: int = setting(100, "DDPM noise levels K (diffusion backbone).", low=1,
                                   high=10_000)
    beta_schedule: str = setting("cosine", "DDPM β schedule (diffusion backbone).",
                                 choices=BETA_SCHEDULES)
    diffusion_prediction: str = setting(
        "v", "What the denoiser predicts (diffusion backbone): v (√ᾱ·ε − √(1−ᾱ)·x0, Salimans "
        "& Ho 2022; chosen on usb_insertion's validation scenes, docs/fit.md), sample (x0, as "
        "RDT) or epsilon (the noise, as DDPM and Diffusion Policy).",
        choices=DIFFUSION_PREDICTIONS)


@dataclass(frozen=True)
class ActConfig:
    """ACT's conditional VAE (act backbone)."""

    PANEL: ClassVar[str] = "ACT head"  # the group of its options in --help

    act_kl_weight: float = setting(10.0, "ACT's CVAE: weight of KL(q(z|chunk) ‖ N(0, I)); "
                                   "0: no CVAE.", low=0)
    act_latent_dim: int = setting(32, "ACT's CVAE: width of the latent z.", low=1, high=4096)


@dataclass(frozen=True)
class MonitorConfig:
    """What a run keeps along the way."""

    PANEL: ClassVar[str] = "Checkpoints and diagnostics"  # the group of its options in --help

    checkpoints: int = setting(10, "Periodic checkpoints over the run (every "
                               "steps/checkpoints).", low=1, high=10_000)
    snapshots: bool = setting(
        False, "Keep the policy of every periodic checkpoint (the weights the artifact holds: "
        "the EMA when on) in snapshots/step_<n>/, each loadable by craft eval: the points of "
        "a learning curve (success against epochs) from one run.")
    reliance_windows: int = setting(64, "Windows the modality-reliance diagnostic averages "
                                    "over.", low=2, high=100_000)


@dataclass(frozen=True)
class AuxConfig:
    """Pretraining's auxiliary loss: the camera features also learn where the object is."""

    PANEL: ClassVar[str] = "Auxiliary pose loss"  # the group of its options in --help

    aux_pose_weight: float = setting(
        1.0, "The weight of an auxiliary head on the camera features that learns the privileged "
        "object pose (privileged_object_pose, simulation state), on its normalised squared "
        "error: a stand-in for web-scale visual pretraining; it never enters fine-tuning. 0: "
        "none (a corpus that lacks the pose, e.g. imported data).", low=0)


# A dataclass lays out its bases' fields from the last base to the first: listed here in the
# reverse of the order the help and the config's JSON show them.
@dataclass(frozen=True)
class PolicyTrainingConfig(MonitorConfig, ActConfig, DiffusionConfig, SamplingConfig,
                           BlurConfig, BottleneckConfig, ArchConfig, DataConfig, OptimConfig,
                           ChoiceConfig):
    """Everything that determines the trained weights (all of it is in the cache key); checked
    field by field against its setting when built (``<STAGE>.<field> must be ...``)."""

    STAGE: ClassVar[str] = "train"  # what messages call it

    def __post_init__(self) -> None:
        check(self, self.STAGE)
        if self.proprio:
            from stages.policy.variants import proprio_keys

            try:
                proprio_keys(get_variant(self.variant, self.proprio).proprio)
            except BadInput as exc:
                raise BadInput(f"{self.STAGE}.proprio: {exc}") from None
        if self.d_model % 4:
            raise BadInput(f"{self.STAGE}.d_model: expected a multiple of 4 (the head's "
                           f"attention heads), got {self.d_model}")
        if self.cnn_width % 16:
            raise BadInput(f"{self.STAGE}.cnn_width: expected a multiple of 16 (group norms "
                           f"of 8), got {self.cnn_width}")
        if self.encoder == "frozen" and get_variant(self.variant).blur:
            raise BadInput(f"{self.STAGE}.encoder: {self.variant} blurs the images its encoder "
                           "learns from; it needs encoder = 'train'")


def aux_weight(config: object) -> float:
    """The auxiliary pose loss's weight: a pretraining setting (:class:`AuxConfig`), 0 else."""
    return float(config.aux_pose_weight) if isinstance(config, AuxConfig) else 0.0


# --- schedules --------------------------------------------------------------------------------

def learning_rate(o: OptimConfig, step: int) -> float:
    """The learning rate at optimizer step ``step`` (from 0): a linear warm-up, then constant or
    a cosine decay to ``lr_min_ratio · lr`` at the last step."""
    if o.lr_schedule == "constant":
        return warmup_lr(step, o.lr, o.warmup_steps)
    return warmup_cosine_lr(step, o.lr, o.warmup_steps, o.steps, o.lr_min_ratio)


def t_decay_steps(b: BottleneckConfig, steps: int) -> float:
    """T_decay [steps] of λ(t) = λ_init · exp(−t / T_decay), for a run of ``steps``."""
    return float(b.t_decay) if b.t_decay is not None else b.t_decay_fraction * steps


def blur_at(b: BlurConfig, step: int, steps: int, blurs: bool) -> float:
    """FACTR's blur σ [px] at ``step`` of ``steps``; 0 where the variant does not blur."""
    if not blurs:
        return 0.0
    return blur_sigma(step, steps, b.blur_sigma, b.blur_schedule, b.blur_hold)


def checkpoint_every(m: MonitorConfig, steps: int) -> int:
    """Steps between periodic checkpoints (``checkpoints`` over a run of ``steps``)."""
    return max(1, math.ceil(steps / m.checkpoints))
