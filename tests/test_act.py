"""The act backbone's conditional VAE (Zhao et al. 2023): posterior, KL, z = 0 at inference."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from policy_data import make_dataset

from stages.data import schema
from stages.policy.checkpoint import CONFIG_FILE, load_model, load_policy
from stages.policy.heads import ACTHead
from stages.policy.model import ModelConfig, PolicyNet
from stages.train import TrainConfig, run

SIZE, H, B, D = 32, 4, 3, 32


def _net(kl_weight: float = 10.0, seed: int = 0) -> PolicyNet:
    torch.manual_seed(seed)
    cfg = ModelConfig(
        cameras=schema.OBS_IMAGE_KEYS, proprio_key="robot0_joint_torque", proprio_dim=7,
        vib=False, head="act", horizon=H, d_model=D, heads=2, cnn_width=16, image_feat_dim=32,
        fused_dim=64, bottleneck_dim=16, act_kl_weight=kl_weight, act_latent_dim=8,
    )
    net = PolicyNet(cfg)
    net.set_normalization(np.zeros(8), np.ones(8), np.zeros(7), np.full(7, 3.0))
    return net


def _batch(seed: int = 0, b: int = B) -> dict:
    g = torch.Generator().manual_seed(seed)
    images = {
        k: torch.randint(0, 256, (b, SIZE, SIZE, 3), generator=g, dtype=torch.uint8)
        for k in schema.OBS_IMAGE_KEYS
    }
    return {"images": images, "language": torch.randn(b, 384, generator=g),
            "proprio": torch.randn(b, 7, generator=g) * 3,
            "actions": torch.randn(b, H, 8, generator=g), "mask": torch.ones(b, H, dtype=bool)}


def _draws(head: ACTHead, mask: torch.Tensor, seed: int = 0) -> dict:
    return {**head.draw(mask.shape[0], torch.Generator().manual_seed(seed)), "mask": mask}


def test_kl_is_finite_positive_and_trains_the_posterior() -> None:
    net = _net().train()
    task, _ = net.loss(_batch(), torch.Generator().manual_seed(0))
    kl = net.expert.last_kl
    assert kl.shape == (B,) and torch.isfinite(kl).all() and (kl > 0).all()
    task.backward()
    for name in ("cvae_stats.weight", "cvae_action.weight", "cvae_cls", "latent_token.weight"):
        grad = net.expert.get_parameter(name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


def test_error_is_l1_with_the_posterior_z_plus_weighted_kl() -> None:
    head = _net().expert.train()
    context, actions = torch.randn(B, 2, D), torch.randn(B, H, 8)
    draws = _draws(head, torch.ones(B, H, dtype=torch.bool))
    err = head.error(context, actions, draws)
    mu, logvar = head.posterior(context, actions, draws["mask"])
    z = mu + (0.5 * logvar).exp() * draws["latent"]
    kl = -0.5 * (1 + logvar - mu.square() - logvar.exp()).sum(dim=-1)
    l1 = (head(context, z) - actions).abs().mean(dim=-1)
    torch.testing.assert_close(err, l1 + 10.0 * kl[:, None])
    torch.testing.assert_close(head.last_kl, kl)


def test_kl_weight_zero_is_the_plain_l1_path() -> None:
    net = _net(kl_weight=0.0).train()
    assert not any(k.startswith(("cvae", "latent")) for k, _ in net.expert.named_parameters())
    assert net.expert.draw(B, None) == {}
    batch = _batch()
    batch["mask"][0, -1] = False
    task, _ = net.loss(batch, torch.Generator().manual_seed(0))
    context, _ = net.encode(batch["images"], batch["language"], batch["proprio"])
    err = (net.expert(context) - batch["actions"]).abs().mean(dim=-1)
    m = batch["mask"].float()
    torch.testing.assert_close(task, (err * m).sum() / m.sum())
    assert net.expert.last_kl is None


def test_padded_steps_are_hidden_from_the_posterior_and_the_loss() -> None:
    net = _net().train()
    batch = _batch()
    batch["mask"][:, -1] = False
    noise = net.draw_noise(B, torch.Generator().manual_seed(0))
    losses, kls = [], []
    for last in (0.0, 1e3):
        actions = batch["actions"].clone()
        actions[:, -1] = last
        task, _ = net.loss({**batch, "actions": actions, "noise": noise})
        losses.append(task)
        kls.append(net.expert.last_kl)
    torch.testing.assert_close(losses[0], losses[1])
    torch.testing.assert_close(kls[0], kls[1])


def test_sample_is_deterministic_with_z_zero() -> None:
    net = _net().eval()
    b = _batch()
    a = net.sample(b["images"], b["language"], b["proprio"], torch.Generator().manual_seed(0))
    c = net.sample(b["images"], b["language"], b["proprio"], torch.Generator().manual_seed(7))
    torch.testing.assert_close(a, c)
    context, _ = net.encode(b["images"], b["language"], b["proprio"])
    zero = net.expert(context, torch.zeros(B, 8))
    torch.testing.assert_close(net.expert.sample(context, None), zero)
    assert (net.expert(context, torch.randn(B, 8)) - zero).abs().max() > 1e-4  # z is read
    # outside training the loss is the L1 of that z = 0 prediction, whatever the actions
    err = net.expert.error(context, b["actions"], _draws(net.expert, b["mask"]))
    torch.testing.assert_close(err, (zero - b["actions"]).abs().mean(dim=-1))
    assert net.expert.last_kl is None


def test_loss_is_deterministic_given_the_generator() -> None:
    net = _net().train()
    batch = _batch()
    a = net.loss(batch, torch.Generator().manual_seed(3))
    b = net.loss(batch, torch.Generator().manual_seed(3))
    c = net.loss(batch, torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b)
    assert not torch.equal(a[0], c[0])


def test_a_few_steps_lower_the_loss() -> None:
    net = _net().train()
    batch = _batch(b=4)

    def l1_at_z0() -> float:  # the inference-time error (eval: z = 0, no KL)
        with torch.no_grad():
            return net.eval().loss(batch)[0].item()

    before = l1_at_z0()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    losses, kls = [], []
    for _ in range(40):
        task, _ = net.train().loss(batch, g)
        opt.zero_grad()
        task.backward()
        opt.step()
        losses.append(task.item())
        kls.append(net.expert.last_kl.mean().item())
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5]), losses
    assert kls[-1] < kls[0] and l1_at_z0() < 0.9 * before, (kls, before, l1_at_z0())


def test_trained_act_checkpoint_round_trips(tmp_path: Path) -> None:
    data = make_dataset(tmp_path / "data" / "dataset.hdf5", demos=2, steps=20, size=SIZE)
    emb = np.random.default_rng(0).normal(size=(1, 384)).astype(np.float32)
    config = TrainConfig(policy="act", variant="force", steps=6, batch_size=4, chunk=H,
                         warmup_steps=1, checkpoints=1, act_latent_dim=8, reliance_windows=4)
    out = run(config, {"dataset": data}, tmp_path / "out", threads=1, embeddings=emb)
    policy = load_policy(out)
    cfg = policy.net.cfg
    assert cfg.head == "act" and cfg.act_kl_weight == 10.0 and cfg.act_latent_dim == 8
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(r["act_kl"] > 0 for r in records)  # the CVAE's KL, logged beside task_loss
    assert policy.net.expert.cvae_stats.out_features == 16
    import h5py

    with h5py.File(data) as f:
        obs = {k: v[0] for k, v in f["data/demo_0/obs"].items()}
    policy.reset(0)
    chunk = policy.predict(obs, last_command=obs["robot0_joint_pos"])
    policy.reset(1)  # z = 0: the seed does not matter
    assert chunk.shape == (H, 8) and np.isfinite(chunk).all()
    np.testing.assert_array_equal(policy.predict(obs, last_command=obs["robot0_joint_pos"]), chunk)

    # a checkpoint from before the CVAE (no act_* fields, no CVAE weights) still loads
    plain = dataclasses.replace(config, act_kl_weight=0.0)
    old = run(plain, {"dataset": data}, tmp_path / "old", threads=1, embeddings=emb)
    meta = json.loads((old / CONFIG_FILE).read_text())
    for key in ("act_kl_weight", "act_latent_dim"):
        del meta["model"][key]
    (old / CONFIG_FILE).write_text(json.dumps(meta))
    net, _, _ = load_model(old)
    assert net.cfg.act_kl_weight == 0.0 and not hasattr(net.expert, "cvae_stats")
