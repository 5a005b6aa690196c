"""What an eval worker keeps between trials: the policy's hot modules traced
(``stages.evaluate.tracing``) — for every head the traced prediction equals the eager one bit
for bit, inputs of another shape fall back to the eager code, and ``craft eval``'s trial gives
the same trace either way — and the env, which the next checkpoint of the same scene reuses
with the same outcome as a fresh one."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import save_shaft_policy, tiny_policy_net

from stages.data import schema
from stages.evaluate import tracing
from stages.policy.model import PolicyNet

IMAGE, H = 16, 4


def tiny(head: str) -> PolicyNet:
    return tiny_policy_net(head, H).eval()


def inputs(b: int = 1, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    images = {k: torch.randint(0, 256, (b, IMAGE, IMAGE, 3), generator=g, dtype=torch.uint8)
              for k in schema.OBS_IMAGE_KEYS}
    return images, torch.randn(b, 384, generator=g), torch.randn(b, 7, generator=g)


@pytest.mark.parametrize("head, traced_names", [
    ("flow", ["FlowHead"]), ("diffusion", ["DiffusionTransformer"]), ("act", ["ACTHead"])])
def test_traced_sampling_equals_eager_bit_for_bit(head, traced_names) -> None:
    net, eager = tiny(head), tiny(head)

    def sample(model, seed):
        return model.sample(*inputs(seed=seed), torch.Generator().manual_seed(seed))

    first, names = tracing.traced_call(net, lambda: sample(net, 7))
    assert torch.equal(first, sample(eager, 7))
    assert sorted(names) == sorted(["ConvEncoder"] * 2 + traced_names)  # two cameras
    assert all(tracing.is_traced(e) for e in net.image_encoders.values())
    for seed in (8, 9, 10):  # new observations and noise through the traces
        assert torch.equal(sample(net, seed), sample(eager, seed))


def test_inputs_of_another_shape_run_the_eager_code() -> None:
    net, eager = tiny("flow"), tiny("flow")
    tracing.traced_call(net, lambda: net.sample(*inputs(), torch.Generator().manual_seed(0)))
    assert tracing.is_traced(net.expert)
    calls = []
    eager_forward = net.expert.forward.eager
    net.expert.forward.eager = lambda *a, **k: calls.append(1) or eager_forward(*a, **k)
    g = torch.Generator().manual_seed(3)
    batch3 = net.sample(*inputs(b=3), g)  # batch 3: not the traced shape
    assert calls and torch.equal(batch3, eager.sample(*inputs(b=3),
                                                      torch.Generator().manual_seed(3)))


def test_a_module_whose_trace_differs_stays_eager(monkeypatch) -> None:
    net = tiny("flow")
    real = torch.jit.trace

    def off_by_one(module, args, **kw):
        traced = real(module, args, **kw)
        return lambda *a: traced(*a) + 1.0

    monkeypatch.setattr(torch.jit, "trace", off_by_one)
    _, names = tracing.traced_call(
        net, lambda: net.sample(*inputs(), torch.Generator().manual_seed(0)))
    assert names == [] and not any(tracing.is_traced(m) for m in tracing.candidates(net))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained tiny flow policy for shaft_in_hole, relative actions."""
    return save_shaft_policy(tmp_path_factory.mktemp("tracing") / "ckpt", IMAGE, 32, H)


def test_an_eval_trial_is_the_same_traced_or_eager(checkpoint, tmp_path, monkeypatch) -> None:
    from stages import evaluate

    config = evaluate.EvalConfig(task="shaft_in_hole", trials=2, seed=1000, videos=0,
                                 max_duration_s=0.6, action_steps=2)
    traces = {}
    for trace in (True, False):
        monkeypatch.setattr(evaluate, "TRACE", trace)
        evaluate._CACHE.clear()
        out = tmp_path / str(trace)
        (out / "traces").mkdir(parents=True)
        for seed in (1000, 1001):  # the second trial runs on the worker's traced policy
            evaluate._trial((asdict(config), str(checkpoint), "shaft_in_hole", seed, False,
                             str(out)))
        traces[trace] = [dict(np.load(out / "traces" / f"trial_{s:06d}.npz"))
                         for s in (1000, 1001)]
        state = next(iter(evaluate._CACHE.values()))[1]
        assert bool(state.get("modules")) == trace
    evaluate._CACHE.clear()
    for traced, eager in zip(traces[True], traces[False]):
        assert traced.keys() == eager.keys()
        for key in traced:
            np.testing.assert_array_equal(traced[key], eager[key], err_msg=key)


def test_the_next_checkpoint_reuses_the_env_with_the_same_outcome(checkpoint, tmp_path) -> None:
    import shutil

    from stages import evaluate

    other = tmp_path / "other"  # the same policy under another name: another checkpoint
    shutil.copytree(checkpoint, other)
    config = evaluate.EvalConfig(task="shaft_in_hole", trials=1, seed=1000, videos=0,
                                 max_duration_s=0.4, action_steps=2)

    def trial(ckpt: Path, out: Path, seed: int = 1001) -> dict:
        (out / "traces").mkdir(parents=True)
        record = evaluate._trial((asdict(config), str(ckpt), "shaft_in_hole", seed, False,
                                  str(out)))
        return {"record": record, **np.load(out / "traces" / f"trial_{seed:06d}.npz")}

    evaluate._CACHE.clear()
    evaluate._ENVS.clear()
    trial(checkpoint, tmp_path / "a", seed=1000)  # another scene before
    env = next(iter(evaluate._ENVS.values()))
    reused = trial(other, tmp_path / "b")
    assert list(evaluate._ENVS.values()) == [env] and str(other) in next(iter(evaluate._CACHE))
    evaluate._CACHE.clear()
    evaluate._ENVS.clear()
    fresh = trial(other, tmp_path / "c")
    assert reused["record"] == fresh["record"]
    for key in fresh:
        if key != "record":
            np.testing.assert_array_equal(reused[key], fresh[key], err_msg=key)
    evaluate._CACHE.clear()
    evaluate._ENVS.clear()
