"""The policy network, its checkpoint round trip, the variants table and the language encoder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stages.common.errors import BadInput, UnknownName
from stages.data import schema
from stages.policy.checkpoint import load_policy, save_model
from stages.policy.flow import euler_sample, flow_matching_loss
from stages.policy.heads import ACTHead, DiffusionHead, FlowHead
from stages.policy.model import ModelConfig, PolicyNet
from stages.policy.train_state import load_optimizer, save_optimizer
from stages.policy.variants import POLICIES, VARIANTS, check_policy, get_variant

SIZE, H, B = 32, 4, 3


def _net(
    vib: bool = True, proprio: str = "robot0_joint_torque", seed: int = 0, head: str = "flow",
    **kw,
) -> PolicyNet:
    torch.manual_seed(seed)
    cfg = ModelConfig(
        head=head,
        cameras=schema.OBS_IMAGE_KEYS,
        proprio_key=proprio,
        proprio_dim=7,
        vib=vib,
        horizon=H,
        d_model=32,
        heads=2,
        cnn_width=16,
        image_feat_dim=32,
        fused_dim=64,
        bottleneck_dim=16,
        **kw,
    )
    net = PolicyNet(cfg)
    net.set_normalization(np.linspace(-1, 1, 8), np.full(8, 0.5), np.zeros(7), np.full(7, 3.0))
    return net


def _inputs(seed: int = 0, b: int = B) -> tuple[dict, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = {
        k: torch.randint(0, 256, (b, SIZE, SIZE, 3), generator=g, dtype=torch.uint8)
        for k in schema.OBS_IMAGE_KEYS
    }
    return images, torch.randn(b, 384, generator=g), torch.randn(b, 7, generator=g) * 3


def test_shapes_and_loss_is_finite() -> None:
    net = _net()
    images, lang, proprio = _inputs()
    context, kl = net.encode(images, lang, proprio)
    assert context.shape == (B, 2, 32) and kl.shape == (B,)
    batch = {
        "images": images,
        "language": lang,
        "proprio": proprio,
        "actions": torch.randn(B, H, 8),
        "mask": torch.ones(B, H, dtype=torch.bool),
    }
    task, kl_mean = net.loss(batch, torch.Generator().manual_seed(0))
    assert task.ndim == kl_mean.ndim == 0 and torch.isfinite(task) and kl_mean > 0
    net.eval()
    assert net.sample(images, lang, proprio).shape == (B, H, 8)


def test_padding_mask_removes_padded_steps_from_the_loss() -> None:
    class Zero(torch.nn.Module):  # v = 0: the loss is the masked mean of (A − ε)²
        def forward(self, x, t, context):
            return torch.zeros_like(x)

    actions = torch.randn(B, H, 8)
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[:, -1] = False
    losses = []
    for last in (0.0, 1e3):  # whatever sits in the padded step must not matter
        a = actions.clone()
        a[:, -1] = last
        gen = torch.Generator().manual_seed(0)
        losses.append(flow_matching_loss(Zero(), torch.zeros(B, 2, 4), a, mask, gen))
    noise = torch.randn((B, H, 8), generator=torch.Generator().manual_seed(0))
    expected = (actions - noise)[:, :-1].square().mean()
    torch.testing.assert_close(losses[0], expected)
    torch.testing.assert_close(losses[1], expected)


def test_proprio_never_passes_through_the_vib() -> None:
    net = _net(vib=True).eval()
    seen = []
    net.bottleneck.register_forward_hook(lambda mod, args, out: seen.append(args[0].clone()))
    images, lang, proprio = _inputs()
    a = net.sample(images, lang, proprio, torch.Generator().manual_seed(0))
    b = net.sample(images, lang, proprio + 5.0, torch.Generator().manual_seed(0))
    assert torch.equal(seen[0], seen[1]), "the bottleneck's input changed with proprioception"
    assert not torch.allclose(a, b), "the actions ignore proprioception"
    # and no gradient path from proprioception into μ, log σ²
    p = proprio.clone().requires_grad_()
    net.train()
    net.encode(images, lang, p)
    mu = net.bottleneck.mu(seen[-1])
    assert not mu.requires_grad or torch.autograd.grad(mu.sum(), p, allow_unused=True)[0] is None


def test_euler_sampler_integrates_a_known_flow() -> None:
    class Constant(torch.nn.Module):  # v = target − x0 transports N(0, I) noise to ``target``
        horizon = 2

        def forward(self, x, t, context):
            return torch.full_like(x, 3.0)

    x = euler_sample(
        Constant(), torch.zeros(4, 1, 1), 5, steps=10, generator=torch.Generator().manual_seed(0)
    )
    x0 = torch.randn((4, 2, 5), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(x, x0 + 3.0)


def _obs(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {k: rng.normal(size=d).astype(np.float32) for k, d in schema.OBS_LOWDIM_KEYS.items()}
    for k in schema.OBS_IMAGE_KEYS:
        obs[k] = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    return obs


def _config(variant: str = "craft") -> dict:
    meta = {
        "rate_hz": 10,
        "image_size": SIZE,
        "camera_size": 64,
        "task": "shaft_in_hole",
        "variant": variant,
        "policy": "flow",
        "chunk": H,
        "instruction": "a",
    }
    return {"train": {}, "variant": {}, "env_args": {}, "instructions": ["a", "b"], "meta": meta}


@pytest.mark.parametrize("head", POLICIES)
def test_checkpoint_round_trip_gives_identical_predictions(tmp_path: Path, head: str) -> None:
    net = _net(head=head).eval()
    emb = torch.nn.functional.normalize(torch.randn(2, 384), dim=-1)
    save_model(tmp_path, net, emb, _config())
    policy = load_policy(tmp_path)
    assert policy.meta["chunk"] == H and policy.meta["image_size"] == SIZE
    obs = _obs()
    policy.reset(seed=3)
    got = policy.predict(obs)
    assert got.shape == (H, 8) and got.dtype == np.float32
    images = {k: torch.from_numpy(obs[k])[None] for k in schema.OBS_IMAGE_KEYS}
    proprio = torch.from_numpy(obs["robot0_joint_torque"])[None]
    want = net.sample(images, emb[:1], proprio, torch.Generator().manual_seed(3))[0].numpy()
    np.testing.assert_array_equal(got, want)
    policy.reset(seed=3)
    np.testing.assert_array_equal(policy.predict(obs), got)
    assert not np.array_equal(policy.predict(obs, instruction="b"), got)
    assert policy.net.cfg.head == head and type(policy.net.expert) is type(net.expert)
    policy.reset(seed=4)
    if head == "act":  # deterministic: the seed does not matter
        np.testing.assert_array_equal(policy.predict(obs), got)
    else:
        assert not np.array_equal(policy.predict(obs), got)


def test_predict_rejects_wrong_observations(tmp_path: Path) -> None:
    save_model(tmp_path, _net(), torch.zeros(2, 384), _config())
    policy = load_policy(tmp_path)
    obs = _obs()
    obs["agentview_image"] = np.zeros((SIZE + 1, SIZE + 1, 3), np.uint8)
    with pytest.raises(BadInput, match="agentview_image"):
        policy.predict(obs)
    del obs["robot0_joint_torque"]
    with pytest.raises(BadInput, match="robot0_joint_torque"):
        policy.predict(obs)


def test_load_policy_rejects_a_directory_without_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="not a policy checkpoint"):
        load_policy(tmp_path)


def test_optimizer_state_round_trips(tmp_path: Path) -> None:
    net = _net()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    images, lang, proprio = _inputs()
    net.encode(images, lang, proprio)[0].sum().backward()
    opt.step()
    gen = torch.Generator().manual_seed(5)
    save_optimizer(tmp_path / "o.safetensors", opt, gen, {"step": 1})
    expected_draw = torch.rand(3, generator=gen)
    opt2 = torch.optim.AdamW(net.parameters(), lr=1e-3)
    gen2 = torch.Generator()
    assert load_optimizer(tmp_path / "o.safetensors", opt2, gen2) == {"step": 1}
    torch.testing.assert_close(torch.rand(3, generator=gen2), expected_draw)
    state1, state2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert sorted(state1) == sorted(state2)
    for i, s1 in state1.items():
        for key in s1:
            torch.testing.assert_close(s1[key], state2[i][key])


def test_variants_table() -> None:
    assert get_variant("craft").vib and get_variant("craft").proprio == "robot0_joint_torque"
    assert not get_variant("base").vib and get_variant("base").proprio == "robot0_joint_pos"
    assert all(schema.proprio_dim(v.proprio) > 0 for v in VARIANTS.values())  # known keys only
    privileged = get_variant("privileged")
    assert schema.proprio_keys(privileged.proprio) == ("robot0_joint_pos", "privileged_object_pose")
    assert schema.proprio_dim(privileged.proprio) == 7 + 9 and not privileged.vib
    assert schema.proprio_dim(get_variant("privileged-force").proprio) == 7 + 7 + 9
    with pytest.raises(BadInput, match="unknown obs keys"):
        schema.proprio_keys("robot0_joint_pos+object")
    with pytest.raises(UnknownName, match="craft"):
        get_variant("nope")
    with pytest.raises(UnknownName, match="flow"):
        check_policy("nope")


def test_language_encoder_embeds_offline_to_a_unit_vector() -> None:
    from stages.policy.language import EMBED_DIM, embed_instructions

    v = embed_instructions(["insert the shaft into the hole", "wipe the whiteboard"])
    assert v.shape == (2, EMBED_DIM) == (2, 384) and v.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    assert float(v[0] @ v[1]) < 0.99


@pytest.mark.parametrize("head", POLICIES)
def test_every_head_attends_to_both_context_tokens(head: str) -> None:
    """Each backbone's actions move when either the F_c token or the proprio token moves."""
    net = _net(head=head).eval()
    images, lang, proprio = _inputs()
    context, _ = net.encode(images, lang, proprio)
    base = net.expert.sample(context, torch.Generator().manual_seed(0))
    assert base.shape == (B, H, 8)
    for i in range(context.shape[1]):
        moved = context.clone()
        moved[:, i] += torch.randn(context.shape[-1])  # not a constant: LayerNorm removes it
        other = net.expert.sample(moved, torch.Generator().manual_seed(0))
        assert (other - base).abs().max() > 1e-4, f"{head} ignores context token {i}"


def test_heads_are_the_named_modules_with_their_losses() -> None:
    assert isinstance(_net(head="flow").expert, FlowHead)
    assert isinstance(_net(head="diffusion").expert, DiffusionHead)
    assert isinstance(_net(head="act").expert, ACTHead)
    with pytest.raises(UnknownName, match="act, diffusion, flow"):
        _net(head="nope")


def test_act_head_is_an_l1_regression() -> None:
    net = _net(head="act", act_kl_weight=0.0)  # without the CVAE (tests/test_act.py: with)
    context = torch.randn(B, 2, 32)
    actions = torch.randn(B, H, 8)
    err = net.expert.error(context, actions, net.expert.draw(B, None))
    torch.testing.assert_close(err, (net.expert(context) - actions).abs().mean(dim=-1))


def test_ddim_sampler_returns_the_denoisers_x0_in_one_step() -> None:
    """With a perfect x̂0 predictor, DDIM (η = 0) lands exactly on it whatever the noise."""
    head = DiffusionHead(8, H, 32, 2, 1, train_steps=50, sample_steps=10)
    target = torch.randn(B, H, 8)

    class Oracle(torch.nn.Module):
        def forward(self, x, t, context):
            return target

    head.denoiser = Oracle()
    got = head.sample(torch.zeros(B, 2, 32), torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, target)


@pytest.mark.parametrize("prediction", ["sample", "epsilon", "v"])
def test_each_diffusion_prediction_samples_the_chunk_its_oracle_knows(prediction) -> None:
    """A denoiser giving the exact target of its parameterisation (x0, ε or v at the x it is
    shown) scores zero loss in training, and DDIM (η = 0) lands on the chunk from any noise."""
    head = DiffusionHead(8, H, 32, 2, 1, train_steps=50, sample_steps=10, prediction=prediction)
    target = torch.randn(B, H, 8)

    class Oracle(torch.nn.Module):
        def forward(self, x, t, context):
            abar = head.alpha_bar[(t * head.train_steps).round().long()][:, None, None]
            eps = (x - abar.sqrt() * target) / (1 - abar).sqrt()
            return {"sample": target, "epsilon": eps,
                    "v": abar.sqrt() * eps - (1 - abar).sqrt() * target}[prediction]

    head.denoiser = Oracle()
    draws = head.draw(B, torch.Generator().manual_seed(1))
    err = head.error(torch.zeros(B, 2, 32), target, draws)
    assert err.abs().max() < 1e-4
    got = head.sample(torch.zeros(B, 2, 32), torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, target, atol=1e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="prediction must be one of sample, epsilon, v"):
        DiffusionHead(8, H, 32, 2, 1, prediction="x0")


def test_diffusion_loss_noises_with_the_schedule() -> None:
    """x_k = √ᾱ A + √(1 − ᾱ) ε: at k with ᾱ ≈ 1 the denoiser sees (almost) the clean chunk."""
    head = DiffusionHead(8, H, 32, 2, 1, train_steps=100, schedule="linear")
    seen = []

    class Spy(torch.nn.Module):
        def forward(self, x, t, context):
            seen.append((x, t))
            return torch.zeros_like(x)

    head.denoiser = Spy()
    actions = torch.randn(B, H, 8)
    draws = {"noise": torch.randn(B, H, 8), "k": torch.tensor([0, 50, 99])}
    err = head.error(torch.zeros(B, 2, 32), actions, draws)
    torch.testing.assert_close(err, actions.square().mean(dim=-1))
    x, t = seen[0]
    abar = head.alpha_bar[draws["k"]][:, None, None]
    torch.testing.assert_close(x, abar.sqrt() * actions + (1 - abar).sqrt() * draws["noise"])
    torch.testing.assert_close(t, torch.tensor([0.0, 0.5, 0.99]))
    assert (x[0] - actions[0]).abs().max() < 0.15  # √(1 − ᾱ_0) = √β_0 ≈ 0.03


def test_forward_with_predrawn_noise_equals_drawing_from_the_generator() -> None:
    for head in POLICIES:
        net = _net(head=head)
        images, lang, proprio = _inputs()
        batch = {"images": images, "language": lang, "proprio": proprio,
                 "actions": torch.randn(B, H, 8), "mask": torch.ones(B, H, dtype=torch.bool)}
        a = net.loss(batch, torch.Generator().manual_seed(1))
        noise = net.draw_noise(B, torch.Generator().manual_seed(1))
        b = net.loss({**batch, "noise": noise})
        torch.testing.assert_close(a, b)


def test_keypoint_stride_sets_the_encoders_keypoint_map() -> None:
    """Stride 8 keeps a 12x12 map at 96 px (16: 6x6): the keypoints' grid, not just their count,
    and the weights have the same shapes (the stride is not a weight)."""
    from stages.policy.encoders import ConvEncoder

    images = torch.rand(2, 3, 96, 96)
    maps = {s: ConvEncoder(32, width=16, stride=s).net(images - 0.5).shape for s in (8, 16)}
    assert maps[16][-2:] == (6, 6) and maps[8][-2:] == (12, 12)
    shapes = [{k: v.shape for k, v in ConvEncoder(32, 16, s).state_dict().items()} for s in (8, 16)]
    assert shapes[0] == shapes[1]
    with pytest.raises(ValueError, match="8 or 16"):
        ConvEncoder(32, 16, stride=4)


def test_train_config_names_the_allowed_keypoint_strides() -> None:
    from stages.train import TrainConfig

    with pytest.raises(BadInput, match="keypoint_stride.*8, 16"):
        TrainConfig(keypoint_stride=12)
