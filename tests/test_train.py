"""The train stage end to end on a tiny synthetic dataset (2 demos x 30 steps, 32x32 images)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_data import make_dataset
from safetensors.torch import load_file

from stages.common.errors import BadInput, UnknownName
from stages.policy.checkpoint import load_policy
from stages.policy.dataset import load_demos, random_shift, window_batch
from stages.policy.variants import POLICIES, VARIANTS
from stages.train import TrainConfig, run

TINY = TrainConfig(steps=60, batch_size=8, chunk=4, warmup_steps=5, checkpoints=3)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("dataset")
    make_dataset(d / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    return d


def _weights(out: Path) -> dict[str, torch.Tensor]:
    return load_file(str(out / "model.safetensors"))


def _metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("backbone", POLICIES)
def test_training_lowers_the_task_loss(
    dataset: Path, tmp_path: Path, backbone: str, variant: str
) -> None:
    calls = []
    config = dataclasses.replace(TINY, policy=backbone, variant=variant)
    out = run(
        config,
        {"dataset": dataset},
        tmp_path / "out",
        progress=lambda done, total, text: calls.append((done, total, text)),
        threads=1,  # tiny ops: one thread is fastest and immune to a busy CPU
    )
    records = _metrics(out)
    assert [r["step"] for r in records] == list(range(config.steps))
    assert set(records[0]) >= {"step", "loss", "task_loss", "kl", "lambda", "lr", "wall_s"}
    first = np.mean([r["task_loss"] for r in records[:5]])
    last = np.mean([r["task_loss"] for r in records[-10:]])
    assert last < 0.7 * first, (first, last)
    assert calls[-1][:2] == (config.steps, config.steps) and "kl" in calls[-1][2]
    if VARIANTS[variant].vib:
        assert records[0]["lambda"] == config.lambda_init and records[0]["kl"] > 0
        assert records[-1]["lambda"] < records[0]["lambda"]
    else:
        assert all(r["kl"] == 0 and r["lambda"] == 0 for r in records)
    if VARIANTS[variant].blur:  # FACTR: σ decays from blur_sigma to 0 over the run
        assert records[0]["blur_sigma"] == config.blur_sigma and records[-1]["blur_sigma"] == 0
    else:
        assert all(r["blur_sigma"] == 0 for r in records)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == config.steps and summary["params"] > 0
    assert summary["valid_task_loss"] is not None and summary["wall_s"] > 0
    assert summary["policy"] == backbone and 0 < summary["data_share"] < 1
    assert not (out / "checkpoints").exists()
    reliance = [json.loads(line) for line in (out / "reliance.jsonl").read_text().splitlines()]
    assert [r["step"] for r in reliance] == [20, 40, 60]  # at the checkpoint cadence
    assert all(r["proprio"] >= 0 and r["images"] >= 0 and r["split"] == "valid" for r in reliance)
    assert summary["reliance_proprio"] == reliance[-1]["proprio"]

    policy = load_policy(out)
    assert policy.net.cfg.head == backbone and policy.meta["policy"] == backbone
    assert policy.meta["variant"] == variant and policy.meta["chunk"] == config.chunk
    assert policy.meta["image_size"] == 32 and policy.meta["rate_hz"] == 10
    policy.reset(0)
    obs = _first_obs(dataset)
    chunk = policy.predict(obs, last_command=obs["robot0_joint_pos"])
    assert chunk.shape == (config.chunk, 8) and np.isfinite(chunk).all()
    policy.reset(0)
    np.testing.assert_array_equal(policy.predict(obs, last_command=obs["robot0_joint_pos"]), chunk)


def _first_obs(dataset: Path) -> dict[str, np.ndarray]:
    import h5py

    with h5py.File(dataset / "dataset.hdf5") as f:
        g = f["data/demo_0/obs"]
        return {k: g[k][0] for k in g}


def test_same_seed_gives_identical_weights(dataset: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, steps=15)
    threads = torch.get_num_threads()
    a = _weights(run(config, {"dataset": dataset}, tmp_path / "a", threads=1))
    b = _weights(run(config, {"dataset": dataset}, tmp_path / "b", threads=1))
    c_config = dataclasses.replace(config, seed=1)
    c = _weights(run(c_config, {"dataset": dataset}, tmp_path / "c", threads=1))
    assert torch.get_num_threads() == threads  # the stage restores torch's settings
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


class Killed(Exception):
    pass


@pytest.mark.parametrize("backbone", POLICIES)
def test_resume_after_a_kill_reaches_the_same_weights(
    dataset: Path, tmp_path: Path, backbone: str
) -> None:
    # checkpoints at 4, 8, 12; factr: the blur σ(t) must continue where it stopped too
    config = dataclasses.replace(TINY, steps=12, checkpoints=3, policy=backbone, variant="factr"
                                 if backbone == "act" else "craft",
                                 lambda_calibrate=1.0 if backbone == "flow" else 0.0)
    whole = run(config, {"dataset": dataset}, tmp_path / "whole", threads=1)

    def kill_at_10(done: int, total: int, text: str) -> None:
        if done == 10:
            raise Killed

    with pytest.raises(Killed):
        run(config, {"dataset": dataset}, tmp_path / "part", progress=kill_at_10, threads=1)
    assert [p.name for p in (tmp_path / "part" / "checkpoints").iterdir()] == ["step_0000008"]
    part = run(config, {"dataset": dataset}, tmp_path / "part", resume=True, threads=1)
    assert [r["step"] for r in _metrics(part)] == list(range(12))
    a, b = _weights(whole), _weights(part)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_the_bottleneck_starts_open_and_lambda_calibrates_to_the_task_loss(
    dataset: Path, tmp_path: Path
) -> None:
    from stages.data.schema import read_stats
    from stages.policy.build import build_net

    joints = dataclasses.replace(TINY, action_mode="absolute", action_norm="pooled")
    net = build_net(joints, VARIANTS["craft"], read_stats(dataset / "dataset.hdf5"))  # the file's
    f = torch.randn(5, net.cfg.fused_dim)
    logvar = net.bottleneck.logvar(f)
    torch.testing.assert_close(logvar, torch.full_like(logvar, 2 * np.log(0.1)))  # σ = 0.1
    config = dataclasses.replace(TINY, steps=6, lambda_calibrate=0.5)
    out = run(config, {"dataset": dataset}, tmp_path / "cal", threads=1)
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["lambda_init"] == pytest.approx(0.5 * cal["task_loss"] / cal["kl"], rel=1e-9)
    assert cal["kl"] > 10  # open: F_c ≈ μ is far from the prior, so λ(0) is small
    records = _metrics(out)
    assert records[0]["lambda"] == cal["lambda_init"]
    assert json.loads((out / "summary.json").read_text())["lambda_init"] == cal["lambda_init"]
    base = run(dataclasses.replace(config, variant="base"), {"dataset": dataset},
               tmp_path / "base", threads=1)
    assert not (base / "calibration.json").exists() and _metrics(base)[0]["lambda"] == 0


def test_force_path_survives_a_closed_bottleneck(dataset: Path, tmp_path: Path) -> None:
    """λ huge for the whole run: F_c is squeezed to the prior, yet torque still drives actions."""
    config = dataclasses.replace(TINY, steps=80, lambda_init=1e4, t_decay=1e9, vib_init_sigma=0.0)
    out = run(config, {"dataset": dataset}, tmp_path / "out", threads=1)
    records = _metrics(out)
    assert np.mean([r["kl"] for r in records[-10:]]) < 0.05
    policy = load_policy(out)
    obs = _first_obs(dataset)
    policy.reset(0)
    a = policy.predict(obs, last_command=obs["robot0_joint_pos"])
    obs["robot0_joint_torque"] = obs["robot0_joint_torque"] + 5.0
    policy.reset(0)
    b = policy.predict(obs, last_command=obs["robot0_joint_pos"])
    assert np.abs(a - b).max() > 1e-3


def test_windows_pad_the_end_of_a_demo_with_its_last_action(dataset: Path) -> None:
    from stages.data.validate import validate_dataset

    info = validate_dataset(dataset / "dataset.hdf5")
    demos = load_demos(info.path, info.train_demos, "robot0_joint_torque")
    assert len(demos) == 60 and demos.instructions == ("insert the shaft into the hole",)
    batch = window_batch(demos, torch.tensor([27, 30]), 5, torch.zeros(1, 384))
    assert batch["mask"].tolist() == [[True] * 3 + [False] * 2, [True] * 5]
    np.testing.assert_array_equal(batch["actions"][0, 3:], demos.actions[[29, 29]])
    np.testing.assert_array_equal(batch["actions"][1], demos.actions[30:35])
    shifted = random_shift(batch["images"]["agentview_image"], 4, torch.Generator())
    assert shifted.shape == batch["images"]["agentview_image"].shape
    assert shifted.dtype == torch.uint8


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("steps", 0),
        ("batch_size", 1.5),
        ("lr", 0.0),
        ("lambda_init", -1.0),
        ("t_decay", 0),
        ("chunk", True),
        ("image_shift", -1),
        ("grad_clip", float("nan")),
        ("ema", 1.0),
        ("blur_schedule", "quadratic"),
        ("blur_hold", 1.5),
        ("lr_schedule", "step"),
        ("beta_schedule", "sigmoid"),
        ("blur_sigma", -1.0),
        ("act_kl_weight", -1.0),
        ("act_kl_weight", float("inf")),
        ("act_latent_dim", 0),
        # bounded: a value that would hang a step or take the machine's memory is refused
        ("sample_steps", 10**9),
        ("batch_size", 10**9),
        ("chunk", 10**6),
        ("cnn_width", 2**20),
        ("image_feat_dim", 10**6),
        ("bottleneck_dim", 10**6),
        ("diffusion_steps", 10**9),
    ],
)
def test_config_errors_name_the_field(field: str, value) -> None:
    with pytest.raises(BadInput, match=f"train.{field}"):
        TrainConfig(**{field: value})


def test_unknown_names_and_missing_dataset(tmp_path: Path) -> None:
    with pytest.raises(UnknownName, match="variant 'nope'.*base, craft"):
        TrainConfig(variant="nope")
    with pytest.raises(UnknownName, match="policy"):
        TrainConfig(policy="nope")
    with pytest.raises(BadInput, match="no such dataset"):
        run(TINY, {"dataset": tmp_path}, tmp_path / "out")


def test_ema_checkpoint_holds_the_average_and_resume_keeps_it(
    dataset: Path, tmp_path: Path
) -> None:
    config = dataclasses.replace(TINY, steps=12, checkpoints=3, ema=0.9)
    plain = _weights(run(dataclasses.replace(config, ema=0.0), {"dataset": dataset},
                         tmp_path / "plain", threads=1))
    whole = _weights(run(config, {"dataset": dataset}, tmp_path / "whole", threads=1))
    assert not all(torch.equal(plain[k], whole[k]) for k in plain)  # the EMA, not the raw weights

    def kill_at_10(done: int, total: int, text: str) -> None:
        if done == 10:
            raise Killed

    with pytest.raises(Killed):
        run(config, {"dataset": dataset}, tmp_path / "part", progress=kill_at_10, threads=1)
    part = _weights(run(config, {"dataset": dataset}, tmp_path / "part", resume=True, threads=1))
    assert all(torch.equal(whole[k], part[k]) for k in whole)


def test_gaussian_blur_keeps_the_mean_and_smooths() -> None:
    from stages.policy.dataset import gaussian_blur

    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (2, 32, 32, 3), generator=g, dtype=torch.uint8)
    assert gaussian_blur(img, 0.0) is img
    blurred = gaussian_blur(img, 2.0)
    assert blurred.shape == img.shape and blurred.dtype == torch.float32
    flat = torch.full((1, 16, 16, 3), 77, dtype=torch.uint8)
    torch.testing.assert_close(gaussian_blur(flat, 5.0), flat.float())  # constant stays constant
    # interior mean preserved, high-frequency energy removed
    torch.testing.assert_close(blurred[:, 8:-8, 8:-8].mean(), img[:, 8:-8, 8:-8].float().mean(),
                               atol=3.0, rtol=0)
    assert blurred.diff(dim=1).abs().mean() < 0.3 * img.float().diff(dim=1).abs().mean()


def test_reliance_is_zero_for_an_input_the_network_ignores(dataset: Path) -> None:
    from stages.data.validate import validate_dataset
    from stages.policy.model import ModelConfig, PolicyNet
    from stages.policy.reliance import modality_reliance

    info = validate_dataset(dataset / "dataset.hdf5")
    demos = load_demos(info.path, info.train_demos, "robot0_joint_torque")
    torch.manual_seed(0)
    net = PolicyNet(ModelConfig(cameras=("agentview_image", "robot0_eye_in_hand_image"),
                                proprio_key="robot0_joint_torque", proprio_dim=7, vib=True,
                                horizon=4, d_model=32, heads=2, cnn_width=16, image_feat_dim=32,
                                fused_dim=64, bottleneck_dim=16, head="flow"))
    with torch.no_grad():
        for p in net.proprio_token.parameters():
            p.zero_()  # the proprio token is a constant: torque cannot matter
    r = modality_reliance(net, demos, torch.zeros(1, 384), 4, windows=16)
    assert r["proprio"] == 0.0 and r["images"] > 0 and r["proprio_share"] == 0.0
    assert net.training  # its mode is restored


def test_device_auto_resolves_to_what_exists() -> None:
    from stages.policy.trainer import resolve_device

    want = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == want and resolve_device(None).type == want
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        with pytest.raises(BadInput, match="CUDA is not available"):
            resolve_device("cuda")
    with pytest.raises(BadInput, match="device 'tpu9'"):
        resolve_device("tpu9")


def test_summary_scores_the_policy_open_loop_against_holding_still(
    dataset: Path, tmp_path: Path
) -> None:
    scores = {}
    for mode in ("relative", "absolute"):
        config = dataclasses.replace(TINY, steps=30, action_mode=mode)
        out = run(config, {"dataset": dataset}, tmp_path / mode, threads=1)
        scores[mode] = json.loads((out / "summary.json").read_text())
    for s in scores.values():
        assert s["open_loop_split"] == "valid" and 0 < s["open_loop_windows"] <= 64
        assert np.isfinite(s["open_loop_error_rad"]) and s["open_loop_error_rad"] > 0
    # holding still is scored on the same windows whatever the model predicts
    assert scores["relative"]["hold_error_rad"] == scores["absolute"]["hold_error_rad"] > 0
    assert scores["relative"]["open_loop_error_rad"] != scores["absolute"]["open_loop_error_rad"]
    # a saved checkpoint rescored from its files gives the numbers training wrote
    from stages.policy.monitor import rescore

    again = rescore(tmp_path / "relative", dataset)
    assert again["open_loop_split"] == "valid" and again["open_loop_windows"] == scores[
        "relative"]["open_loop_windows"]
    for key in ("open_loop_error_rad", "hold_error_rad"):
        assert again[key] == pytest.approx(scores["relative"][key], rel=1e-6), key


def test_ema_update_is_the_lerp_of_every_trained_tensor_and_leaves_frozen_ones() -> None:
    import torch

    from stages.policy.ema import update_ema

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 2))
    net[2].requires_grad_(False)
    net(torch.randn(5, 3))  # BatchNorm's running stats (buffers) move
    ema = {k: torch.randn_like(v) if v.dtype.is_floating_point else v.clone() - 1
           for k, v in net.state_dict().items()}
    before = {k: v.clone() for k, v in ema.items()}
    update_ema(ema, net, 0.9)
    state = net.state_dict()
    for k, v in state.items():
        if k.startswith("2."):  # frozen: never changes, its initial copy stays
            assert torch.equal(ema[k], before[k]), k
        elif v.dtype.is_floating_point:
            assert torch.allclose(ema[k], 0.9 * before[k] + 0.1 * v, atol=1e-6), k
        else:
            assert torch.equal(ema[k], v), k  # num_batches_tracked: copied


def test_a_step_that_cannot_fit_in_memory_is_refused_naming_the_estimate(
        dataset: Path, tmp_path: Path) -> None:
    from stages.policy import trainer

    fits = dataclasses.replace(TINY, batch_size=32, cnn_width=64)
    assert 1e6 < trainer.step_bytes(fits, 96, 2) < 1e9  # the benchmark's step: ~150 MB
    huge = dataclasses.replace(TINY, batch_size=65_536, cnn_width=1024)
    with pytest.raises(BadInput, match=r"train: one step at batch_size 65536 .* needs about "
                       r"[\d.]+ GiB of activations, more than this machine's"):
        run(huge, {"dataset": dataset}, tmp_path / "out", threads=1)
    assert not (tmp_path / "out" / "model.safetensors").exists()
