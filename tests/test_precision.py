"""The training forward in bfloat16 (``precision = "bf16"``): what stays float32, how far the
loss moves from float32's, and that a bf16 run trains, deterministically, to float32 weights."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import make_dataset
from safetensors.torch import load_file

from stages.common.errors import BadInput
from stages.data.validate import validate_dataset
from stages.policy import trainer
from stages.policy.dataset import window_batch
from stages.policy.variants import POLICIES, get_variant
from stages.policy.vib import gaussian_kl
from stages.train import TrainConfig, run

TINY = TrainConfig(steps=40, batch_size=8, chunk=4, warmup_steps=5, checkpoints=1,
                   reliance_windows=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("dataset")
    make_dataset(d / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    return d


@pytest.mark.parametrize("backbone", POLICIES)
def test_bf16_keeps_weights_gradients_and_losses_float32_and_near_fp32(
    dataset: Path, backbone: str
) -> None:
    config = dataclasses.replace(TINY, policy=backbone, variant="craft")
    info = validate_dataset(dataset / "dataset.hdf5")
    embeddings = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)
    s = trainer.setup(config, get_variant("craft"), info, embeddings=embeddings)
    index = torch.arange(config.batch_size)
    batch = window_batch(s.train, index, config.chunk, s.language, 0, None, config.action_mode)
    batch["noise"] = s.net.draw_noise(config.batch_size, torch.Generator().manual_seed(0))
    cpu = torch.device("cpu")
    losses = {}
    for precision in ("fp32", "bf16"):
        s.net.zero_grad(set_to_none=True)
        with trainer.forward_precision(precision, cpu):
            err_sum, count, kl = s.net(batch)
        assert err_sum.dtype == kl.dtype == torch.float32, precision
        (err_sum.sum() / count.sum() + kl.mean()).backward()
        grads = [p.grad for p in s.net.parameters() if p.grad is not None]
        assert grads and all(g.dtype == torch.float32 and g.isfinite().all() for g in grads)
        losses[precision] = (float(err_sum.detach().sum() / count.sum()), float(kl.detach().mean()))
    assert all(p.dtype == torch.float32 for p in s.net.parameters())
    # bfloat16 keeps 8 bits of mantissa: the losses move by well under a percent or two,
    # not by what a wrong cast (a sum in bfloat16, a dropped term) would move them
    (task32, kl32), (task16, kl16) = losses["fp32"], losses["bf16"]
    assert task16 == pytest.approx(task32, rel=0.03) and task16 != task32
    assert kl16 == pytest.approx(kl32, rel=0.03)


def test_the_kl_is_summed_in_float32_under_bf16() -> None:
    mu = torch.full((2, 4096), 0.01, dtype=torch.bfloat16)
    logvar = torch.zeros((2, 4096), dtype=torch.bfloat16)
    kl = gaussian_kl(mu, logvar)
    assert kl.dtype == torch.float32
    # 0.5 · 4096 · μ² with μ = bf16(0.01); a bfloat16 sum of 4096 terms would stall far below
    expected = 0.5 * 4096 * float(torch.tensor(0.01, dtype=torch.bfloat16)) ** 2
    assert float(kl[0]) == pytest.approx(expected, rel=2e-3)  # (1 + μ²) − 1 in float32


def test_a_bf16_run_trains_deterministically_to_float32_weights(
    dataset: Path, tmp_path: Path
) -> None:
    config = dataclasses.replace(TINY, precision="bf16", variant="craft")
    a = run(config, {"dataset": dataset}, tmp_path / "a", threads=1)
    b = run(config, {"dataset": dataset}, tmp_path / "b", threads=1)
    fp32 = run(dataclasses.replace(config, precision="fp32"), {"dataset": dataset},
               tmp_path / "fp32", threads=1)
    wa, wb, w32 = (load_file(str(p / "model.safetensors")) for p in (a, b, fp32))
    assert all(v.dtype == torch.float32 for v in wa.values())
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # the same seed, the same weights
    assert not all(torch.equal(wa[k], w32[k]) for k in wa)  # the setting is in effect
    import json

    records = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    first = np.mean([r["task_loss"] for r in records[:5]])
    last = np.mean([r["task_loss"] for r in records[-10:]])
    assert last < 0.7 * first, (first, last)


def test_an_unknown_precision_names_the_choices() -> None:
    with pytest.raises(BadInput, match="precision.*fp32.*bf16"):
        TrainConfig(precision="fp16")
