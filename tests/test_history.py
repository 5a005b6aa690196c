"""An observation history (obs_steps, Diffusion Policy's n_obs_steps): the training windows'
frames, a fine-tune from a history-less base that starts as the base, and a policy that keeps
the frames a rollout shows it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import make_dataset

from stages import evaluate, train
from stages.data.validate import validate_dataset
from stages.policy.dataset import load_demos, window_batch


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("history") / "d.hdf5", demos=2, steps=12)


def test_the_history_of_a_sample_stays_in_its_demo(dataset):
    info = validate_dataset(dataset)
    demos = load_demos(info.path, info.train_demos, "robot0_joint_pos")
    assert demos.demo_start.tolist() == [0] * 12 + [12] * 12
    hist = demos.history(np.array([0, 1, 5, 12, 13, 23]), 3)
    assert hist.tolist() == [[0, 0, 0], [0, 0, 1], [3, 4, 5], [12, 12, 12], [12, 12, 13],
                             [21, 22, 23]]
    language = torch.zeros(len(demos.instructions), 384)
    batch = window_batch(demos, torch.tensor([1, 13]), 4, language, obs_steps=3)
    assert batch["proprio"].shape == (2, 3, 7)
    assert torch.equal(batch["proprio"][1], torch.from_numpy(demos.proprio[[12, 12, 13]]))
    for k, img in batch["images"].items():
        assert img.shape == (2, 3, 32, 32, 3)
        assert torch.equal(img[0], torch.from_numpy(demos.images[k][[0, 0, 1]]))
    shifted = window_batch(demos, torch.tensor([1, 13]), 4, language, 2,
                           torch.Generator().manual_seed(0), obs_steps=3)
    assert shifted["images"]["agentview_image"].shape == (2, 3, 32, 32, 3)
    single = window_batch(demos, torch.tensor([1, 13]), 4, language)  # n = 1: as before
    assert single["proprio"].shape == (2, 7)


def test_a_history_fine_tune_starts_as_its_base(dataset, tmp_path):
    from stages.policy.build import init_from_base
    from stages.policy.checkpoint import load_policy
    from stages.pretrain import PretrainConfig
    from stages.pretrain import run as pretrain

    small = {"steps": 2, "batch_size": 4, "chunk": 4, "warmup_steps": 1, "checkpoints": 1}
    base = pretrain(PretrainConfig(**small), {"datasets": [dataset]}, tmp_path / "b", threads=1)
    config = train.TrainConfig(variant="base", obs_steps=3, **small)
    tuned = load_policy(train.run(config, {"dataset": dataset, "base": base}, tmp_path / "t",
                                  threads=1))
    assert tuned.obs_steps == 3 and tuned.net.cfg.obs_steps == 3
    net, ref = tuned.net, load_policy(base).net
    init_from_base(net, base)
    net.proprio_mean.copy_(ref.proprio_mean)
    net.proprio_std.copy_(ref.proprio_std)
    g = torch.Generator().manual_seed(0)
    feats = {k: torch.randn(2, 3, net.cfg.image_feat_dim, generator=g) for k in net.cfg.cameras}
    lang, proprio = torch.randn(2, 384, generator=g), torch.randn(2, 3, 7, generator=g)
    with torch.no_grad():
        ctx, _ = net.eval().encode(feats, lang, proprio)
        want, _ = ref.eval().encode({k: v[:, -1] for k, v in feats.items()}, lang,
                                    proprio[:, -1])
        other = {k: v.clone() for k, v in feats.items()}
        for v in other.values():
            v[:, :2] += 5.0  # earlier frames: zero weights at the start
        moved, _ = net.encode(other, lang, proprio * torch.tensor([9.0, 9.0, 1.0])[:, None])
    assert torch.allclose(ctx, want, atol=1e-5) and torch.allclose(moved, want, atol=1e-5)


def test_a_history_policy_keeps_what_the_rollout_shows_it(dataset, tmp_path):
    from stages.policy.checkpoint import load_policy

    config = train.TrainConfig(variant="base", steps=2, batch_size=4, chunk=4, warmup_steps=1,
                               checkpoints=1, obs_steps=2)
    out = Path(train.run(config, {"dataset": dataset}, tmp_path / "t", threads=1))
    policy = load_policy(out)
    seen = []
    sample = policy.net.sample
    policy.net.sample = lambda images, lang, proprio, gen: seen.append(proprio) or sample(
        images, lang, proprio, gen)
    size = policy.meta["image_size"]

    def obs(q: float) -> dict:
        frame = {k: np.zeros((size, size, 3), np.uint8) for k in policy.net.cfg.cameras}
        frame["robot0_joint_pos"] = np.full(7, q, np.float32)
        return frame

    command = np.zeros(8)
    policy.reset(0)
    policy.predict(obs(0.1), last_command=command)  # nothing observed yet: the frame twice
    policy.observe(obs(0.1), command)
    policy.observe(obs(0.2), command)
    chunk = policy.predict(obs(0.3), last_command=command)
    assert chunk.shape == (4, 8)
    assert seen[0].shape == (1, 2, 7)
    assert np.allclose(seen[0][0, :, 0].numpy(), [0.1, 0.1])
    assert np.allclose(seen[1][0, :, 0].numpy(), [0.2, 0.3])  # the last kept, then now
    policy.reset(1)
    policy.predict(obs(0.4), last_command=command)
    assert np.allclose(seen[2][0, :, 0].numpy(), [0.4, 0.4])  # reset forgets the episode
    # craft eval feeds it every tick
    ev = tmp_path / "e"
    ev.mkdir()
    evaluate.run(evaluate.EvalConfig(trials=1, videos=0, max_duration_s=0.3), {"checkpoint": out},
                 ev)
    assert json.loads((ev / "results.json").read_text())["trials"] == 1
