"""Trials in lockstep, their predictions one batch (``[eval] batch_size``): a row's noise is its
own episode's (``stages.policy.noise``), a row's chunk does not depend on the other rows
(``predict_batch``), the lockstep runs every rollout to its end and makes each batch of every
live one (``stages.evaluate.lockstep``), and an eval trial gives the same record and trace
whichever trials share its batch."""

from __future__ import annotations

import json
import threading
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import save_shaft_policy, tiny_policy_net

from stages import evaluate
from stages.data import schema
from stages.evaluate.lockstep import lockstep
from stages.policy.checkpoint import Policy, predict_batch
from stages.policy.noise import normal

IMAGE, H = 16, 4


def test_each_rows_noise_is_what_its_generator_gives_alone() -> None:
    batch = normal((3, H, 7), [torch.Generator().manual_seed(s) for s in (5, 6, 7)])
    for row, s in zip(batch, (5, 6, 7)):
        assert torch.equal(row[None], torch.randn((1, H, 7),
                                                  generator=torch.Generator().manual_seed(s)))
    one = normal((2, H, 7), torch.Generator().manual_seed(5))  # one generator: torch.randn's
    assert torch.equal(one, torch.randn((2, H, 7), generator=torch.Generator().manual_seed(5)))
    with pytest.raises(ValueError, match="2 generators for a batch of 3 rows"):
        normal((3, H, 7), [torch.Generator(), torch.Generator()])


def _policies(head: str, n: int) -> list[Policy]:
    net = tiny_policy_net(head, H).eval()
    instruction = "insert the shaft"
    config = {"instructions": [instruction],
              "meta": {"rate_hz": 20, "image_size": IMAGE, "camera_size": IMAGE,
                       "task": "shaft_in_hole", "policy": head, "chunk": H,
                       "instruction": instruction, "action_mode": "relative"}}
    embeddings = torch.nn.functional.normalize(torch.randn(1, 384), dim=-1)
    return [Policy(net, embeddings, config) for _ in range(n)]


def _obs(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {**{k: rng.integers(0, 256, (IMAGE, IMAGE, 3), dtype=np.uint8)
               for k in schema.OBS_IMAGE_KEYS},
            "robot0_joint_torque": rng.normal(size=7).astype(np.float32)}


@pytest.mark.parametrize("head", ["flow", "diffusion", "act"])
@pytest.mark.parametrize("rows", [3, 4])
def test_a_rows_chunk_does_not_depend_on_the_other_rows(head, rows) -> None:
    a, b, c = _policies(head, 3)
    last = [np.full(8, 0.1 * i) for i in range(3)]

    def chunk_of_a(policies, seeds, at, obs_seeds):
        for p, s in zip(policies, seeds):
            p.reset(s)
        chunks = predict_batch(policies, [_obs(s) for s in obs_seeds],
                               [last[(a, b, c).index(p)] for p in policies], rows=rows, at=at)
        return chunks[policies.index(a)]

    alone = chunk_of_a([a], [11], [1], [0])  # row 1, the others padding
    assert np.array_equal(chunk_of_a([a, b, c], [11, 12, 13], [1, 0, 2], [0, 1, 2]), alone)
    assert np.array_equal(chunk_of_a([c, a], [23, 11], [0, 1], [7, 0]), alone)  # other mates
    a.reset(11)  # a batch of one is Policy.predict
    single = a.predict(_obs(0), last_command=last[0])
    a.reset(11)
    assert np.array_equal(predict_batch([a], [_obs(0)], [last[0]])[0], single)
    assert single.shape == (H, 8) and np.isfinite(single).all()


def test_a_batch_needs_one_network_and_one_input_and_row_each() -> None:
    a, = _policies("flow", 1)
    other, = _policies("flow", 1)
    with pytest.raises(ValueError, match="share one network"):
        predict_batch([a, other], [_obs(0), _obs(1)], [np.zeros(8)] * 2)
    with pytest.raises(ValueError, match="2 policies, 1 observations"):
        predict_batch([a, a], [_obs(0)], [np.zeros(8)] * 2)
    with pytest.raises(ValueError, match="one distinct row each"):
        predict_batch([a, a], [_obs(0)] * 2, [np.zeros(8)] * 2, at=[1, 1])
    assert predict_batch([], [], []) == []


def test_lockstep_batches_every_live_rollout_and_keeps_the_order() -> None:
    batches: list[list[int]] = []
    running = []
    lengths = [3, 1, 4, 2]

    def body(i):
        def run(ask):
            got = []
            for k in range(lengths[i]):
                running.append(threading.get_ident())
                got.append(ask((i, k)))
            return got
        return run

    def predict(rows, requests):
        batches.append(rows)
        assert [r[0] for r in requests] == rows and len({r[1] for r in requests}) == 1
        return [f"{i}:{k}" for i, k in requests]

    results = lockstep([body(i) for i in range(4)], predict)
    assert results == [[f"{i}:{k}" for k in range(n)] for i, n in enumerate(lengths)]
    # every batch holds every rollout still running: 4, then 3 (1 ended), 2, then 1
    assert batches == [[0, 1, 2, 3], [0, 2, 3], [0, 2], [2]]


def test_a_failing_rollout_stops_its_batch_and_its_error_is_raised() -> None:
    def body(i):
        def run(ask):
            ask(i)
            if i == 1:
                raise RuntimeError("trial 1 broke")
            for _ in range(100):
                ask(i)
            return i
        return run

    with pytest.raises(RuntimeError, match="trial 1 broke"):
        lockstep([body(i) for i in range(3)], lambda rows, reqs: list(reqs))

    def bad_predict(rows, reqs):
        raise ValueError("no prediction")

    with pytest.raises(ValueError, match="no prediction"):
        lockstep([body(i) for i in range(3)], bad_predict)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return save_shaft_policy(tmp_path_factory.mktemp("batch") / "ckpt", IMAGE, 32, H)


def test_an_eval_trial_is_the_same_in_any_batch_of_its_size(checkpoint, tmp_path) -> None:
    config = evaluate.EvalConfig(task="shaft_in_hole", trials=3, seed=1000, videos=0,
                                 max_duration_s=0.6, action_steps=2, batch_size=3)

    def trials(seeds: list[int], name: str) -> dict[int, dict]:
        out = tmp_path / name
        (out / "traces").mkdir(parents=True)
        records = evaluate._trials((asdict(config), str(checkpoint), "shaft_in_hole", seeds,
                                    [False] * len(seeds), str(out)))
        assert [r["seed"] for r in records] == seeds
        return {r["seed"]: {"record": r, **np.load(out / "traces" / f"trial_{r['seed']:06d}.npz")}
                for r in records}

    together = trials([1000, 1001, 1002], "together")
    fewer = trials([1000, 1001], "fewer")  # 1002 not there: padding in its row
    mates = trials([1010, 1001, 1012], "mates")  # 1001 in the same row, other scenes beside it
    for other in (fewer[1001], mates[1001]):
        assert other["record"] == together[1001]["record"]
        for key in ("t", "tau", "tau_ext", "q"):
            np.testing.assert_array_equal(other[key], together[1001][key], err_msg=key)
    evaluate._CACHE.clear()
    evaluate._ENVS.clear()


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    from policy_data import make_dataset

    from stages import train

    root = tmp_path_factory.mktemp("batch_train")
    dataset = make_dataset(root / "dataset.hdf5", demos=2, steps=20)
    (root / "train").mkdir()
    config = train.TrainConfig(steps=4, batch_size=4, chunk=4, warmup_steps=1, checkpoints=1)
    return Path(train.run(config, {"dataset": dataset}, root / "train", threads=1))


def test_eval_runs_its_trials_in_batches_and_records_each(trained, tmp_path) -> None:
    config = evaluate.EvalConfig(trials=3, seed=1000, videos=1, max_duration_s=0.4,
                                 action_steps=4, batch_size=2)
    evaluate.run(config, {"checkpoint": trained}, tmp_path)
    results = json.loads((tmp_path / evaluate.RESULTS_FILE).read_text())
    assert [r["seed"] for r in results["trial_records"]] == [1000, 1001, 1002]
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["trial_001000.mp4"]
    assert len(list((tmp_path / "traces").iterdir())) == 3
    evaluate._CACHE.clear()
    evaluate._ENVS.clear()
