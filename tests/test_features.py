"""Frozen-encoder fine-tuning: the base's image features cached once, training on them."""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest
import torch
from policy_data import make_dataset

from stages import features as features_stage
from stages.common.errors import BadInput
from stages.policy.checkpoint import load_policy
from stages.policy.dataset import to_absolute
from stages.policy.encoders import encoder_digest
from stages.pretrain import PretrainConfig
from stages.pretrain import run as pretrain
from stages.train import TrainConfig
from stages.train import run as train

EMB = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)
# joint targets relative to the measured joints: the image and cached-feature paths' chunks are
# compared as joints (the synthetic joints sit near their limits, where the default ee mode's
# IK turns a 1e-6 difference of features into radians)
TINY = {"steps": 12, "batch_size": 8, "chunk": 4, "warmup_steps": 2, "checkpoints": 2,
        "action_mode": "measured"}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("features")
    dataset = make_dataset(root / "d" / "dataset.hdf5", demos=2, steps=30, size=32, valid=1).parent
    base = pretrain(PretrainConfig(**TINY), {"datasets": [dataset]}, root / "base", threads=1,
                    embeddings=EMB)
    cached = features_stage.run(features_stage.FeaturesConfig(copies=2), {"dataset": dataset,
                                "base": base}, root / "features", threads=1)
    return dataset, base, cached


def test_cached_features_are_the_encoders_own_and_the_copies_are_shifted(setup):
    dataset, base, cached = setup
    net = load_policy(base).net
    with h5py.File(cached / "features.h5") as f, h5py.File(dataset / "dataset.hdf5") as d:
        assert f.attrs["encoder_digest"] == encoder_digest(net)
        for camera in net.cfg.cameras:
            got = f[f"demo_0/{camera}"][()]
            frames = torch.from_numpy(d[f"data/demo_0/obs/{camera}"][()])
            assert got.shape == (len(frames), 3, net.cfg.image_feat_dim)
            want = net.image_features({camera: frames} | {k: frames for k in net.cfg.cameras})
            np.testing.assert_allclose(got[:, 0], want[camera].numpy(), atol=1e-5)
            assert not np.allclose(got[:, 1], got[:, 0], atol=1e-4)  # a shifted view differs
    wrist = features_stage.FeaturesConfig().shift("robot0_eye_in_hand_image")
    assert wrist < features_stage.FeaturesConfig().shift("agentview_image")


def test_frozen_fine_tuning_keeps_the_encoder_and_its_policy_sees_images(setup, tmp_path):
    dataset, base, cached = setup
    config = TrainConfig(variant="craft", encoder="frozen", **TINY)
    out = train(config, {"dataset": dataset, "base": base, "features": cached}, tmp_path / "ft",
                threads=1, embeddings=EMB)
    tuned, pre = load_policy(out).net.state_dict(), load_policy(base).net.state_dict()
    encoders = [k for k in tuned if k.startswith("image_encoders.")]
    assert encoders and all(torch.equal(tuned[k], pre[k]) for k in encoders)
    assert not torch.equal(tuned["fuse.0.weight"], pre["fuse.0.weight"])  # the rest learned
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == config.steps and all(np.isfinite(r["loss"]) for r in records)
    # the evaluation path: images through the (frozen) encoders give the cached features' answer
    policy = load_policy(out)
    with h5py.File(dataset / "dataset.hdf5") as f:
        obs = {k: v[3] for k, v in f["data/demo_0/obs"].items()}
    with h5py.File(cached / "features.h5") as f:
        feats = {k: torch.from_numpy(f[f"demo_0/{k}"][3:4, 0]) for k in policy.net.cfg.cameras}
    policy.reset(0)
    from_images = policy.predict(obs, last_command=obs["robot0_joint_pos"])
    proprio = torch.from_numpy(obs["robot0_joint_torque"])[None]
    lang = policy._language(None)[None]
    chunk = policy.net.sample(feats, lang, proprio, torch.Generator().manual_seed(0))[0].numpy()
    q = obs["robot0_joint_pos"]
    np.testing.assert_allclose(from_images, to_absolute(chunk, config.action_mode, q, q),
                               atol=1e-4)


def test_frozen_needs_its_inputs_and_matching_features(setup, tmp_path):
    dataset, base, cached = setup
    config = TrainConfig(variant="base", encoder="frozen", **TINY)
    with pytest.raises(BadInput, match="needs inputs 'base'"):
        train(config, {"dataset": dataset, "base": base}, tmp_path / "a", threads=1,
              embeddings=EMB)
    with pytest.raises(BadInput, match="encoder = 'train'"):
        TrainConfig(variant="factr", encoder="frozen")
    other = pretrain(PretrainConfig(**{**TINY, "steps": 3, "seed": 1}), {"datasets": [dataset]},
                     tmp_path / "other", threads=1, embeddings=EMB)
    with pytest.raises(BadInput, match="another encoder"):
        train(dataclasses.replace(config, steps=2), {"dataset": dataset, "base": other,
              "features": cached}, tmp_path / "b", threads=1, embeddings=EMB)
