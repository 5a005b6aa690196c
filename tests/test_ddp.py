"""Data-parallel training: 2 CPU processes under torchrun (gloo, loopback) match one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import make_dataset
from safetensors.torch import load_file

from stages.train import TrainConfig, run

CONFIG = TrainConfig(steps=6, batch_size=8, chunk=4, warmup_steps=2, checkpoints=2,
                     variant="craft")


def _assert_same_weights(one: Path, two: Path) -> None:
    a, b = load_file(str(one / "model.safetensors")), load_file(str(two / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        if k.endswith("in_proj_bias"):  # [q, k, v] biases of an attention layer
            # the key bias has an analytically zero gradient (softmax is shift-invariant), so
            # Adam turns float noise in it into ±lr steps: only that slice gets a looser bound
            qa, ka, va = a[k].view(3, -1)
            qb, kb, vb = b[k].view(3, -1)
            torch.testing.assert_close(torch.cat([qb, vb]), torch.cat([qa, va]), rtol=1e-4,
                                       atol=1e-5)
            torch.testing.assert_close(kb, ka, rtol=0, atol=CONFIG.lr * CONFIG.steps / 10)
        else:  # float noise of the all-reduce's summation order: ~1e-9, where Adam divides by
            # a near-zero second moment ~1e-6 (an Adam step is ~lr = 3e-4)
            torch.testing.assert_close(b[k], a[k], rtol=1e-4, atol=1e-5)


def _torchrun(tmp_path: Path, out_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1",
           "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", "-m", "stages.train", str(tmp_path / "data"), str(out_dir),
           "--config", json.dumps({"steps": 6, "batch_size": 8, "chunk": 4, "warmup_steps": 2,
                                   "checkpoints": 2, "variant": "craft"}),
           "--threads", "1", "--device", "cpu", "--embeddings", str(tmp_path / "emb.npy"), *extra]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120, check=False)
    if out.returncode != 0 and "Address family not supported" in out.stderr:
        pytest.skip("no loopback networking for gloo here")
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_two_ranks_match_one_process(tmp_path: Path) -> None:
    make_dataset(tmp_path / "data" / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    embeddings = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)
    np.save(tmp_path / "emb.npy", embeddings)  # no language model in any process: fast
    one = run(CONFIG, {"dataset": tmp_path / "data"}, tmp_path / "one", threads=1,
              device="cpu", embeddings=embeddings)

    _torchrun(tmp_path, tmp_path / "two")
    _assert_same_weights(one, tmp_path / "two")
    # the logged losses are global-batch means: the same numbers as the single process's
    la = [json.loads(x) for x in (one / "metrics.jsonl").read_text().splitlines()]
    lb = [json.loads(x) for x in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    np.testing.assert_allclose([r["loss"] for r in lb], [r["loss"] for r in la], rtol=1e-4)
    assert (tmp_path / "two" / "summary.json").exists()


class Killed(Exception):
    pass


def test_a_killed_run_resumes_data_parallel_to_the_same_weights(tmp_path: Path) -> None:
    """Killed after its step-3 checkpoint (one process), resumed by 2 ranks: the optimizer
    state and the global sampler state carry over, so the weights match an unbroken run."""
    make_dataset(tmp_path / "data" / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    embeddings = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)
    np.save(tmp_path / "emb.npy", embeddings)
    whole = run(CONFIG, {"dataset": tmp_path / "data"}, tmp_path / "whole", threads=1,
                device="cpu", embeddings=embeddings)

    def kill_at_5(done: int, total: int, text: str) -> None:
        if done == 5:
            raise Killed

    with pytest.raises(Killed):
        run(CONFIG, {"dataset": tmp_path / "data"}, tmp_path / "part", progress=kill_at_5,
            threads=1, device="cpu", embeddings=embeddings)
    assert [p.name for p in (tmp_path / "part" / "checkpoints").iterdir()] == ["step_0000003"]
    _torchrun(tmp_path, tmp_path / "part", "--resume")
    _assert_same_weights(whole, tmp_path / "part")
    steps = [json.loads(x)["step"] for x in (tmp_path / "part" / "metrics.jsonl").read_text()
             .splitlines()]
    assert steps == list(range(CONFIG.steps))
