"""The pretrain stage: every task's dataset -> a base VLA checkpoint without force.

The paper fine-tunes VLAs pretrained on vision and language only. Here the base model is the
same network trained on all tasks' demonstrations together with vision, language and joint
positions (the ``base`` variant: no torque, no VIB), by the same loop as ``stages.train``.
Fine-tuning starts from it when the train stage gets it as input ``base``
(``stages.policy.build.init_from_base``): the trunk and the action head carry over; the
torque token, the VIB's log σ² and the normalisation statistics are the fine-tuning's own.
With ``aux_pose_weight`` > 0 the encoders also learn, through an auxiliary head that
fine-tuning drops, where the task object is (the privileged pose in the tool frame).

    run(config, {"datasets": [convert artifact, ...]}, out_dir) -> out_dir
The artifact has the train stage's layout (model.safetensors, config.json, metrics.jsonl,
reliance.jsonl, summary.json) and loads with ``stages.policy.checkpoint.load_policy``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from stages import train
from stages.common.errors import BadInput
from stages.common.progress import ProgressFn
from stages.common.settings import override
from stages.common.stage import Stage
from stages.policy.config import AuxConfig

PRETRAIN_VARIANT = "base"  # vision + language + joint positions


@dataclass(frozen=True)
class PretrainConfig(AuxConfig, train.TrainConfig):
    """TrainConfig with the variant fixed to ``base``, longer by default (all tasks' data), and
    the auxiliary pose loss (:class:`stages.policy.config.AuxConfig`)."""

    STAGE: ClassVar[str] = "pretrain"
    variant: str = override(train.TrainConfig, "variant", PRETRAIN_VARIANT)
    steps: int = override(train.TrainConfig, "steps", 4000)

    def __post_init__(self) -> None:
        if self.variant != PRETRAIN_VARIANT:
            raise BadInput(f"pretrain.variant: the base model sees no force; expected "
                           f"{PRETRAIN_VARIANT!r}, got {self.variant!r}")
        super().__post_init__()


def run(
    config: PretrainConfig,
    inputs: dict,
    out_dir: Path,
    progress: ProgressFn | None = None,
    **runtime,
) -> Path:
    """Pretrain on ``inputs["datasets"]`` (convert artifacts, one per task) into ``out_dir``.

    Runtime switches as ``stages.train.run`` (resume, threads, device, embeddings).
    """
    if "datasets" not in inputs:
        raise BadInput(f"pretrain needs input 'datasets'; got {sorted(inputs)}")
    datasets = inputs["datasets"]
    datasets = [datasets] if isinstance(datasets, (str, Path)) else list(datasets)
    return train.run(config, {"datasets": datasets}, out_dir, progress, **runtime)


STAGE = Stage("pretrain", PretrainConfig, run, inputs=("datasets",), resumes=True,
              checkpoints=train.CKPT_DIR, live_logs=train.live_logs,  # as training
              makes_policy=True)
