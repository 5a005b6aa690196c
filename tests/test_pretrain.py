"""The pretrain stage over several datasets, and fine-tuning that starts from it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import make_dataset

from stages.common.errors import BadInput
from stages.policy.checkpoint import load_policy
from stages.pretrain import PretrainConfig
from stages.pretrain import run as pretrain
from stages.train import TrainConfig
from stages.train import run as train

EMB = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)  # one instruction
TINY = {"steps": 20, "batch_size": 8, "chunk": 4, "warmup_steps": 2, "checkpoints": 2}


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("datasets")
    return [make_dataset(root / f"t{i}" / "dataset.hdf5", demos=2, steps=30, size=32, valid=1,
                         seed=i).parent for i in range(2)]


def test_pretrain_then_fine_tune_from_it(datasets: list[Path], tmp_path: Path) -> None:
    base = pretrain(PretrainConfig(**TINY), {"datasets": datasets}, tmp_path / "base",
                    threads=1, embeddings=EMB)
    summary = json.loads((base / "summary.json").read_text())
    assert summary["variant"] == "base" and summary["train_samples"] == 2 * 60
    base_policy = load_policy(base)
    assert base_policy.net.cfg.proprio_key == "robot0_joint_pos" and not base_policy.net.cfg.vib
    assert len(base_policy.config["meta"]["tasks"]) == 2

    config = TrainConfig(variant="craft", **TINY)
    tuned = train(config, {"dataset": datasets[0], "base": base}, tmp_path / "tuned", threads=1,
                  embeddings=EMB)
    tuned_config = json.loads((tuned / "config.json").read_text())
    assert tuned_config["base"] is not None
    scratch = train(config, {"dataset": datasets[0]}, tmp_path / "scratch", threads=1,
                    embeddings=EMB)
    assert json.loads((scratch / "config.json").read_text())["base"] is None
    def early_loss(out: Path) -> float:
        lines = (out / "metrics.jsonl").read_text().splitlines()[:5]
        return float(np.mean([json.loads(x)["task_loss"] for x in lines]))

    assert early_loss(tuned) < early_loss(scratch)  # the base already knows these actions


def test_init_from_base_copies_the_trunk_not_the_force_token(
    datasets: list[Path], tmp_path: Path
) -> None:
    from stages.data.schema import read_stats
    from stages.policy.build import build_net, init_from_base
    from stages.policy.variants import get_variant

    modes = {"action_mode": "absolute", "action_norm": "pooled"}  # read_stats' (the file's)
    base = pretrain(PretrainConfig(**{**TINY, "steps": 2}, **modes), {"datasets": datasets},
                    tmp_path / "base", threads=1, embeddings=EMB)
    base_sd = load_policy(base).net.state_dict()
    config = TrainConfig(variant="craft", **TINY, **modes)
    stats = read_stats(datasets[0] / "dataset.hdf5")
    torch.manual_seed(1)
    net = build_net(config, get_variant("craft"), stats)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    init_from_base(net, base)
    after = net.state_dict()
    for k in after:
        if k.startswith(("image_encoders.", "fuse.", "lang_proj.", "expert.", "vl_token.")):
            assert torch.equal(after[k], base_sd[k]), k
        if k.startswith(("proprio_token.", "bottleneck.logvar")) or k.endswith(("_mean", "_std")):
            assert torch.equal(after[k], before[k]), k
    assert torch.equal(after["bottleneck.mu.weight"], base_sd["bottleneck.proj.weight"])
    other = build_net(dataclasses.replace(config, policy="act"), get_variant("craft"), stats)
    with pytest.raises(BadInput, match="pretrained with other head"):
        init_from_base(other, base)


def test_pretrain_config_refuses_force() -> None:
    with pytest.raises(BadInput, match="pretrain.variant"):
        PretrainConfig(variant="craft")


def test_the_auxiliary_pose_head_learns_in_pretraining_and_stays_out_of_fine_tuning(
    datasets: list[Path], tmp_path: Path
) -> None:
    config = PretrainConfig(**{**TINY, "steps": 60}, aux_pose_weight=1.0)
    base = pretrain(config, {"datasets": datasets}, tmp_path / "base", threads=1, embeddings=EMB)
    records = [json.loads(x) for x in (base / "metrics.jsonl").read_text().splitlines()]
    assert all(r["aux_pose"] > 0 for r in records)
    assert np.mean([r["aux_pose"] for r in records[-5:]]) < np.mean(
        [r["aux_pose"] for r in records[:5]])  # it learns
    net = load_policy(base).net
    assert net.cfg.aux_dim == 9 and net.aux_head is not None
    tuned = train(TrainConfig(variant="craft", **TINY), {"dataset": datasets[0], "base": base},
                  tmp_path / "tuned", threads=1, embeddings=EMB)
    tuned_net = load_policy(tuned).net
    assert tuned_net.aux_head is None and tuned_net.cfg.aux_dim == 0
    # the fine-tune records its base's settings (the report tells runs of other bases apart)
    based = json.loads((tuned / "config.json").read_text())["base_train"]
    assert based["aux_pose_weight"] == 1.0 and based["steps"] == 60
    key = "image_encoders.agentview_image.out.weight"
    assert not torch.equal(tuned_net.state_dict()[key], net.state_dict()[key])  # end to end
    with pytest.raises(BadInput, match="aux_pose_weight"):
        PretrainConfig(aux_pose_weight=-1.0)
