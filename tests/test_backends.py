"""Where trials run does not change what they give: serial, worker processes and a Dask
cluster (a LocalCluster bound to 127.0.0.1) give identical per-trial outcomes for the same seeds.
Also ACT-style temporal ensembling of the action chunks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from policy_data import make_dataset

from stages import evaluate
from stages.common.backends import check_backend, map_jobs
from stages.common.errors import BadInput
from stages.sim import rollout

TRIALS = 3
EVAL = evaluate.EvalConfig(trials=TRIALS, seed=1000, videos=0, max_duration_s=0.6,
                           action_steps=4)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from stages import train

    root = tmp_path_factory.mktemp("backends")
    dataset = make_dataset(root / "dataset.hdf5", demos=2, steps=20)
    out = root / "train"
    out.mkdir()
    config = train.TrainConfig(steps=4, batch_size=4, chunk=4, warmup_steps=1, checkpoints=1)
    return Path(train.run(config, {"dataset": dataset}, out, threads=1))


def _outcomes(out_dir: Path) -> list[dict]:
    return json.loads((out_dir / "results.json").read_text())["trial_records"]


def _eval(checkpoint: Path, out_dir: Path, config=EVAL, **runtime) -> list[dict]:
    out_dir.mkdir()
    evaluate.run(config, {"checkpoint": checkpoint}, out_dir, **runtime)
    return _outcomes(out_dir)


def test_serial_parallel_and_dask_give_identical_trials(checkpoint, tmp_path):
    distributed = pytest.importorskip("distributed")
    serial = _eval(checkpoint, tmp_path / "serial")
    assert [r["seed"] for r in serial] == [1000, 1001, 1002]
    assert all({"success", "time_s", "peak_force_n"} <= set(r) for r in serial)
    parallel = _eval(checkpoint, tmp_path / "parallel", workers=2)
    assert parallel == serial
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                                  dashboard_address=None, processes=True) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        dask = _eval(checkpoint, tmp_path / "dask", backend="dask",
                     scheduler=cluster.scheduler_address)
    assert dask == serial
    for name in ("parallel", "dask"):  # the torque traces, too
        a = np.load(tmp_path / "serial" / "traces" / "trial_001001.npz")
        b = np.load(tmp_path / name / "traces" / "trial_001001.npz")
        assert all(np.array_equal(a[k], b[k]) for k in ("t", "tau", "tau_ext", "q"))


def test_split_train_rolls_out_on_the_demonstrations_scenes(checkpoint, tmp_path, monkeypatch):
    from stages.sim.env import Env

    resets = []
    original = Env.reset
    monkeypatch.setattr(Env, "reset", lambda self, seed, split="eval": (
        resets.append((seed, split)), original(self, seed, split))[1])
    config = evaluate.EvalConfig(trials=2, seed=0, videos=0, max_duration_s=0.2, split="train")
    out = tmp_path / "train_split"
    records = _eval(checkpoint, out, config)
    results = json.loads((out / "results.json").read_text())
    assert results["seed_stream"] == "train" and [r["seed"] for r in records] == [0, 1]
    assert resets == [(0, "train"), (1, "train")]  # the collection stream's scenes 0 and 1
    with pytest.raises(BadInput, match="split must be one of eval, valid, train"):
        evaluate.EvalConfig(split="test")


def test_split_train_without_a_seed_is_the_training_demos_and_valid_its_own_range(
        tmp_path, monkeypatch):
    from stages import train
    from stages.sim.env import Env

    # demos 0, 1 and 3 train, demo 2 validation: its scene is not a training scene
    dataset = make_dataset(tmp_path / "d.hdf5", demos=2, steps=12, valid=1)
    import h5py

    with h5py.File(dataset, "a") as f:  # a dropped failure: the train demos' seeds are 0, 4
        f["data/demo_1"].attrs["seed"] = 4
    config = train.TrainConfig(steps=2, batch_size=4, chunk=4, warmup_steps=1, checkpoints=1)
    ckpt = Path(train.run(config, {"dataset": dataset}, tmp_path / "train", threads=1))
    resets = []
    original = Env.reset
    monkeypatch.setattr(Env, "reset", lambda self, seed, split="eval": (
        resets.append((seed, split)), original(self, seed, split))[1])
    on_train = evaluate.EvalConfig(trials=2, videos=0, max_duration_s=0.1, split="train")
    assert on_train.seed is None
    assert [r["seed"] for r in _eval(ckpt, tmp_path / "t", on_train)] == [0, 4]
    with pytest.raises(BadInput, match="2 training demos"):
        evaluate.run(evaluate.EvalConfig(trials=3, videos=0, split="train"),
                     {"checkpoint": ckpt}, tmp_path / "t3")
    # more actions of a chunk than the policy predicts: refused, not cut to the chunk
    with pytest.raises(BadInput, match="action_steps = 6, but .* predicts chunks of 4"):
        evaluate.run(evaluate.EvalConfig(trials=1, videos=0, action_steps=6),
                     {"checkpoint": ckpt}, tmp_path / "a6")
    assert not (tmp_path / "a6" / "results.json").exists()
    on_valid = evaluate.EvalConfig(trials=2, videos=0, max_duration_s=0.1, split="valid")
    out = tmp_path / "v"
    assert [r["seed"] for r in _eval(ckpt, out, on_valid)] == [5000, 5001]
    results = json.loads((out / "results.json").read_text())
    assert (results["split"], results["seed_stream"]) == ("valid", "eval")
    assert resets == [(0, "train"), (4, "train"), (5000, "eval"), (5001, "eval")]


def test_temporal_ensemble_runs_closed_loop(checkpoint, tmp_path):
    config = evaluate.EvalConfig(trials=1, seed=1000, videos=0, max_duration_s=0.5,
                                 temporal_ensemble=0.1)
    records = _eval(checkpoint, tmp_path / "te", config)
    assert len(records) == 1 and records[0]["time_s"] > 0


def test_ensemble_action_is_the_exponentially_weighted_mean():
    preds = np.array([[1.0, 0.0], [2.0, 4.0], [4.0, 8.0]])  # oldest first
    m = 0.5
    w = np.exp(-m * np.arange(3))
    expected = (w[:, None] * preds).sum(0) / w.sum()
    np.testing.assert_allclose(rollout.ensemble_action(preds, m), expected)
    np.testing.assert_allclose(rollout.ensemble_action(preds, 0.0), preds.mean(0))
    np.testing.assert_allclose(rollout.ensemble_action(preds[:1], 3.0), preds[0])
    assert rollout.ensemble_action(preds, 50.0)[0] == pytest.approx(1.0)  # oldest dominates
    with pytest.raises(ValueError):
        rollout.ensemble_action(np.zeros((0, 2)), m)
    with pytest.raises(BadInput):
        evaluate.EvalConfig(temporal_ensemble=-1.0)


def test_backend_checks_and_local_order():
    assert list(map_jobs(abs, [-3, 2, -1])) == [3, 2, 1]
    with pytest.raises(BadInput, match="known: local, dask"):
        check_backend("ray", None)
    with pytest.raises(BadInput, match="needs --backend dask"):
        check_backend("local", "tcp://127.0.0.1:8786")


def test_sample_steps_at_eval_set_the_heads_sampler_and_act_refuses_them(tmp_path):
    from stages import train
    from stages.policy.heads import DiffusionHead

    head = DiffusionHead(8, 4, 16, 4, 1, train_steps=20, sample_steps=10)
    evaluate.set_sample_steps(head, 50)
    assert head.sample_steps == 20  # at most its noise levels
    evaluate.set_sample_steps(head, 5)
    assert head.sample_steps == 5
    dataset = make_dataset(tmp_path / "d.hdf5", demos=2, steps=12)
    flow = train.TrainConfig(steps=2, batch_size=4, chunk=4, warmup_steps=1, checkpoints=1)
    flow_ckpt = Path(train.run(flow, {"dataset": dataset}, tmp_path / "flow", threads=1))
    fewer = evaluate.EvalConfig(trials=1, videos=0, max_duration_s=0.1, sample_steps=3)
    assert len(_eval(flow_ckpt, tmp_path / "s3", fewer)) == 1
    from stages.policy.checkpoint import load_policy

    flow_head = load_policy(flow_ckpt).net.expert
    evaluate.set_sample_steps(flow_head, 3)
    assert flow_head.steps == 3
    act = train.TrainConfig(policy="act", steps=2, batch_size=4, chunk=4, warmup_steps=1,
                            checkpoints=1)
    ckpt = Path(train.run(act, {"dataset": dataset}, tmp_path / "act", threads=1))
    with pytest.raises(BadInput, match="an act policy, which predicts in one pass"):
        evaluate.run(evaluate.EvalConfig(trials=1, videos=0, sample_steps=5),
                     {"checkpoint": ckpt}, tmp_path / "e")
