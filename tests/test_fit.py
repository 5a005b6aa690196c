"""What a fit is judged by: end-effector and per-offset actions trained and executed, policies
kept along a run (snapshots) and rolled out on the validation scenes, and the report's
learning curves and settings ablation over them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from policy_data import make_dataset

from stages import evaluate, report, train
from stages.common.errors import BadInput


@pytest.fixture(scope="module")
def ee_run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fit")
    dataset = make_dataset(root / "dataset.hdf5", demos=2, steps=20, valid=1)
    config = train.TrainConfig(variant="base", steps=6, batch_size=4, chunk=4, warmup_steps=1,
                               checkpoints=3, snapshots=True, action_mode="ee",
                               action_norm="per_offset")
    return Path(train.run(config, {"dataset": dataset}, root / "train", threads=1))


def test_an_ee_policy_keeps_its_snapshots_and_acts_in_joint_space(ee_run):
    from stages.policy.checkpoint import load_policy
    from stages.sim.robot import HOME_Q

    kept = sorted(p.name for p in (ee_run / "snapshots").iterdir())
    assert kept == ["step_0000002", "step_0000004", "step_0000006"]
    final = load_policy(ee_run)
    last = load_policy(ee_run / "snapshots" / "step_0000006")
    # the last snapshot is the artifact's policy (the EMA weights both)
    assert all(np.array_equal(a, b) for a, b in zip(final.net.state_dict().values(),
                                                     last.net.state_dict().values()))
    assert final.net.cfg.action_dim == 7 and final.net.action_mean.shape == (4, 7)
    assert final.meta["train_samples"] == 40 and final.meta["train_seeds"] == [0, 1]
    size = final.meta["image_size"]
    obs = {k: np.zeros((size, size, 3), np.uint8) for k in final.net.cfg.cameras}
    obs["robot0_joint_pos"] = HOME_Q.astype(np.float32)
    chunk = final.predict(obs, last_command=np.r_[HOME_Q, 0.04])
    assert chunk.shape == (4, 8) and np.isfinite(chunk).all()
    # joint targets near the arm: the IK turned small tool moves into small joint moves
    assert np.abs(chunk[:, :7] - HOME_Q).max() < 1.0
    with pytest.raises(BadInput, match="robot0_joint_pos"):
        final.predict({k: v for k, v in obs.items() if k != "robot0_joint_pos"},
                      last_command=np.r_[HOME_Q, 0.04])
    # only the executed steps: the IK solves no more, and gives the whole chunk's first rows
    final.reset(7)
    whole = final.predict(obs, last_command=np.r_[HOME_Q, 0.04])
    final.reset(7)
    first = final.predict(obs, last_command=np.r_[HOME_Q, 0.04], steps=2)
    assert first.shape == (2, 8) and np.array_equal(first, whole[:2])


def test_eval_rolls_out_a_snapshot_and_says_its_epochs(ee_run, tmp_path):
    config = evaluate.EvalConfig(trials=1, videos=0, max_duration_s=0.2, split="valid",
                                 snapshot=4)
    out = tmp_path / "e"
    out.mkdir()
    evaluate.run(config, {"checkpoint": ee_run}, out)
    results = json.loads((out / "results.json").read_text())
    assert results["checkpoint"]["step"] == 4 and results["seeds"] == [5000]
    assert results["checkpoint"]["epochs"] == 4 * 4 / 40  # steps x batch / training samples
    assert results["checkpoint"]["train"]["action_mode"] == "ee"
    with pytest.raises(BadInput, match=r"no policy at that step \(kept: 2, 4, 6\)"):
        evaluate.run(evaluate.EvalConfig(trials=1, snapshot=5), {"checkpoint": ee_run},
                     tmp_path / "x")


def _curve_result(root: Path, name: str, mode: str, step: int, successes: int,
                  split: str = "valid", base: dict | None = None) -> Path:
    art = root / name
    art.mkdir()
    (art / "results.json").write_text(json.dumps({
        "task": "shaft_in_hole", "variant": "nominal", "policy": "flow", "train_variant": "base",
        "trials": 10, "successes": successes, "seeds": list(range(5000, 5010)), "split": split,
        "seed_stream": "eval", "trial_records": [],
        "checkpoint": {"steps": 300, "seed": 0, "step": step, "epochs": step / 10,
                       "train": {"action_mode": mode, "seed": 0, "steps": 300, "lr": 3e-4},
                       "base_train": base}}))
    return art


def test_runs_that_differ_in_their_base_are_told_apart_by_its_settings(tmp_path):
    """Two fine-tunes alike but for their bases' pretraining: labelled base.<setting>."""
    arts = [_curve_result(tmp_path, f"w{weight}", "ee", 300, s,
                          base={"aux_pose_weight": weight, "seed": weight, "steps": 8000,
                                "action_mode": "ee"})
            for weight, s in ((1.0, 7), (10.0, 4))]
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    runs = sorted(c["run"] for c in json.loads((out / "cells.json").read_text()))
    # the seeds differ too, but never tell runs apart; the shared action mode is the run's own
    assert runs == ["base.aux_pose_weight=1.0", "base.aux_pose_weight=10.0"]


def test_the_report_draws_learning_curves_and_the_settings_ablation(tmp_path):
    arts = [_curve_result(tmp_path, f"{mode}{step}", mode, step, s)
            for mode, points in (("relative", ((100, 1), (300, 2))),
                                 ("ee", ((100, 4), (200, 9), (300, 7))))
            for step, s in points]
    arts.append(_curve_result(tmp_path, "held_out", "ee", 300, 6, split="eval"))
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    summary = json.loads((out / "summary.json").read_text())
    assert "learning_curves.png" in summary["figures"]
    curves = {c["run"]: c["points"] for c in summary["learning_curves"]}
    assert curves == {"action_mode=ee": [[10.0, 4, 10], [20.0, 9, 10], [30.0, 7, 10]],
                      "action_mode=relative": [[10.0, 1, 10], [30.0, 2, 10]]}
    md = (out / "report.md").read_text()
    assert "## Learning curves (validation scenes)" in md
    assert "| shaft_in_hole | flow/base (action_mode=ee) | 0 | 30 | 7/10 (70%) |" in md
    assert "9/10 at 20 epochs" in md  # the run peaked before its end
    # the success table tells the runs, training seeds and snapshots apart
    assert ("| shaft_in_hole | nominal (valid scenes) | flow | base | action_mode=ee | 0 | "
            "step 200 (20.0 epochs) | 9/10 |") in md
    cells = json.loads((out / "cells.json").read_text())
    held = [c for c in cells if c["eval_variant"] == "nominal"]
    assert len(held) == 1 and held[0]["run"] == "action_mode=ee" and held[0]["epochs"] == 30
    assert sum(c["eval_variant"] == "nominal (valid scenes)" for c in cells) == 5


def test_runs_of_other_settings_are_kept_apart_in_the_bars_and_the_table(tmp_path):
    """Two runs of one task, backbone and variant: never pooled (only training seeds are), and
    each run's rows of the success table side by side, its snapshots in order."""
    from stages.report.curves import with_runs
    from stages.report.loading import load_result
    from stages.report.tables import pooled_counts

    arts = [_curve_result(tmp_path, f"{mode}{step}", mode, step, s)
            for mode, points in (("relative", ((100, 1), (300, 2))),
                                 ("ee", ((100, 4), (200, 9), (300, 7))))
            for step, s in points]
    finals = [r for r in with_runs(load_result(a) for a in arts) if r.final]
    assert sorted(r.label for r in finals) == ["flow/base (action_mode=ee)",
                                               "flow/base (action_mode=relative)"]
    assert pooled_counts(finals) == {
        ("shaft_in_hole", "nominal (valid scenes)", "flow/base (action_mode=ee)"): (7, 10),
        ("shaft_in_hole", "nominal (valid scenes)", "flow/base (action_mode=relative)"): (2, 10)}
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    md = (out / "report.md").read_text()
    table = md[md.index("## Success rates"):].split("\n\n")[1].splitlines()[2:]
    order = [(row.split(" | ")[4], row.split(" | ")[6]) for row in table]
    assert order == [("action_mode=ee", "step 100 (10.0 epochs)"),
                     ("action_mode=ee", "step 200 (20.0 epochs)"),
                     ("action_mode=ee", "final (30.0 epochs)"),
                     ("action_mode=relative", "step 100 (10.0 epochs)"),
                     ("action_mode=relative", "final (30.0 epochs)")]


def test_max_demos_trains_on_a_nested_subset_and_says_which(tmp_path):
    """A curve against the number of demos from one dataset: the first n training demos."""
    from stages.policy.checkpoint import load_policy

    dataset = make_dataset(tmp_path / "d.hdf5", demos=3, steps=12, valid=1)
    config = train.TrainConfig(variant="base", steps=2, batch_size=4, chunk=4, warmup_steps=1,
                               checkpoints=1, max_demos=2)
    policy = load_policy(train.run(config, {"dataset": dataset}, tmp_path / "t", threads=1))
    assert policy.meta["train_seeds"] == [0, 1] and policy.meta["train_samples"] == 24
    with pytest.raises(BadInput, match=r"train.max_demos = 4, but .* has 3 training demos"):
        train.run(train.TrainConfig(max_demos=4), {"dataset": dataset}, tmp_path / "x")


def test_the_proprioception_is_a_setting_of_its_own(tmp_path):
    from stages.policy.checkpoint import load_policy

    dataset = make_dataset(tmp_path / "d.hdf5", demos=2, steps=12)
    config = train.TrainConfig(variant="base", steps=2, batch_size=4, chunk=4, warmup_steps=1,
                               checkpoints=1, proprio="robot0_joint_pos+robot0_joint_vel")
    policy = load_policy(train.run(config, {"dataset": dataset}, tmp_path / "t", threads=1))
    assert policy.net.cfg.proprio_key == "robot0_joint_pos+robot0_joint_vel"
    assert policy.net.cfg.proprio_dim == 14
    with pytest.raises(BadInput, match=r"train.proprio: .*unknown obs keys \['robot0_speed'\]"):
        train.TrainConfig(proprio="robot0_joint_pos+robot0_speed")
    with pytest.raises(BadInput, match=r"train.proprio: .*unknown obs keys \['robot0_speed'\]"):
        train.TrainConfig(proprio="+robot0_speed")


def test_a_leading_join_adds_keys_to_every_variants_proprioception() -> None:
    """proprio = "+robot0_joint_vel": each variant keeps its own keys and gains these (a key
    it has is not repeated), so one recipe setting reaches base, force and craft alike."""
    from stages.policy.variants import get_variant

    add = "+robot0_joint_vel"
    assert get_variant("base", add).proprio == "robot0_joint_pos+robot0_joint_vel"
    assert get_variant("force", add).proprio == "robot0_joint_torque+robot0_joint_vel"
    assert get_variant("craft", add).vib and get_variant("craft", add).proprio == \
        get_variant("craft").proprio + add
    assert get_variant("base", "+robot0_joint_pos").proprio == "robot0_joint_pos"
    assert get_variant("base", "robot0_joint_vel").proprio == "robot0_joint_vel"  # replaced
    config = train.TrainConfig(variant="force", proprio=add)
    assert config.proprio == add  # the setting as written: its key is the recipe's


def test_the_command_offset_is_derived_in_training_and_at_every_step(tmp_path):
    """robot0_command_offset is no stream of the file: a_{k-1} − q_k from the demo's commands
    in training, from the last command sent at eval; a policy that reads it needs that."""
    from stages.data.validate import validate_dataset
    from stages.policy.checkpoint import load_policy
    from stages.policy.dataset import load_demos
    from stages.policy.variants import COMMAND_OFFSET_KEY

    dataset = make_dataset(tmp_path / "d.hdf5", demos=2, steps=12)
    spec = f"robot0_joint_torque+{COMMAND_OFFSET_KEY}"
    info = validate_dataset(dataset)
    demos = load_demos(info.path, info.train_demos, spec)
    offset = demos.proprio[:, 7:]
    assert np.array_equal(offset, demos.anchor - demos.joint_pos)
    # after the first sample of a demo: the previous recorded command minus the joints now
    assert np.allclose(offset[1:12], demos.actions[:11, :7] - demos.joint_pos[1:12])
    assert np.abs(offset).max() > 0
    config = train.TrainConfig(variant="base", steps=2, batch_size=4, chunk=4, warmup_steps=1,
                               checkpoints=1, proprio=spec, action_mode="measured")
    policy = load_policy(train.run(config, {"dataset": dataset}, tmp_path / "t", threads=1))
    assert policy.net.cfg.proprio_dim == 14
    # its statistics are the training demos' (the file has none of a derived key)
    assert np.allclose(policy.net.proprio_mean[7:].numpy(), offset.mean(0), atol=1e-6)
    size = policy.meta["image_size"]
    obs = {k: np.zeros((size, size, 3), np.uint8) for k in policy.net.cfg.cameras}
    obs["robot0_joint_torque"] = np.zeros(7, np.float32)
    obs["robot0_joint_pos"] = demos.joint_pos[0]
    with pytest.raises(BadInput, match=COMMAND_OFFSET_KEY):
        policy.predict(obs)
    seen = []
    sample = policy.net.sample
    policy.net.sample = lambda images, lang, proprio, gen: seen.append(proprio) or sample(
        images, lang, proprio, gen)
    chunk = policy.predict(obs, last_command=np.r_[demos.joint_pos[0] + 0.5, 0.04])
    assert chunk.shape == (4, 8) and np.isfinite(chunk).all()
    assert np.allclose(seen[0][0, 7:].numpy(), 0.5)  # the offset the network was given


def test_the_heads_width_is_a_setting_a_fine_tune_takes_from_its_base(tmp_path):
    from stages.policy.checkpoint import load_policy
    from stages.pretrain import PretrainConfig
    from stages.pretrain import run as pretrain

    with pytest.raises(BadInput, match=r"train.d_model: expected a multiple of 4"):
        train.TrainConfig(d_model=30)
    dataset = make_dataset(tmp_path / "d.hdf5", demos=2, steps=12)
    small = {"steps": 1, "batch_size": 4, "chunk": 4, "warmup_steps": 1, "checkpoints": 1,
             "d_model": 32}
    base = pretrain(PretrainConfig(**small), {"datasets": [dataset]}, tmp_path / "b", threads=1)
    net = load_policy(base).net
    assert net.cfg.d_model == 32 and net.expert.action_in.out_features == 32
    fine = train.TrainConfig(variant="base", **small)
    assert load_policy(train.run(fine, {"dataset": dataset, "base": base}, tmp_path / "t",
                                 threads=1)).net.cfg.d_model == 32
    other = train.TrainConfig(variant="base", **{**small, "d_model": 64})
    with pytest.raises(BadInput, match=r"pretrained with other d_model \(d_model=32\)"):
        train.run(other, {"dataset": dataset, "base": base}, tmp_path / "u", threads=1)
    # what a diffusion head predicts is the base's too (its head learned that target)
    assert train.base_settings(base)["diffusion_prediction"] == "v"
    other = train.TrainConfig(variant="base", **small, diffusion_prediction="sample")
    with pytest.raises(BadInput, match=r"other diffusion_prediction \(diffusion_prediction="):
        train.run(other, {"dataset": dataset, "base": base}, tmp_path / "v", threads=1)


MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED_BASES = sorted(p.name for p in MODELS.iterdir() if (p / "config.json").is_file()
                       and "_base_" in p.name)


def test_the_shipped_bases_are_one_per_backbone_and_named_in_models_readme():
    backbones = {json.loads((MODELS / b / "config.json").read_text())["train"]["policy"]
                 for b in SHIPPED_BASES}
    assert backbones >= {"flow", "diffusion"}
    readme = (MODELS / "README.md").read_text()
    for b in SHIPPED_BASES:
        key = json.loads((MODELS / b / "manifest.json").read_text())["key"]
        assert f"`{b}/`" in readme and f"`{key[:16]}`" in readme, b


@pytest.mark.parametrize("name", SHIPPED_BASES)
def test_a_fine_tune_from_a_shipped_base_takes_its_action_space(tmp_path, monkeypatch, name):
    """The README's command on a fresh clone: craft train DATASET --base models/<base>."""
    from typer.testing import CliRunner

    from craft_cli.app import app
    from stages.policy.checkpoint import load_policy

    base = MODELS / name
    assert train.base_settings(base)["action_mode"] == "ee"
    size = json.loads((base / "config.json").read_text())["meta"]["image_size"]
    dataset = make_dataset(tmp_path / "d.hdf5", demos=2, steps=12, size=size)
    monkeypatch.setenv("CRAFT_CACHE_DIR", str(tmp_path / "cache"))
    result = CliRunner().invoke(app, ["train", str(dataset), "--base", str(base), "--variant",
                                      "base", "--steps", "3"])
    assert result.exit_code == 0, result.output
    assert "action_mode=ee, action_norm=per_offset" in result.stderr.split("from the base: ")[1]
    policy = load_policy(Path(result.stdout.strip().splitlines()[-1]))
    assert policy.action_mode == "ee" and policy.net.action_mean.shape == (16, 7)
    assert policy.config["base"]  # the base it came from, by digest
    head = json.loads((base / "config.json").read_text())["train"]["policy"]
    assert policy.net.cfg.head == head


SHIPPED_RUNS = sorted(p.name for p in MODELS.iterdir() if (p / "execution.json").is_file())


def test_every_shipped_fine_tune_names_its_evaluation_in_models_readme():
    """models/<task>-<policy>-<variant>/ (tools/ship_models.py): the held-out evaluation it was
    exported from, in execution.json and in the README's row, with its successes."""
    readme = (MODELS / "README.md").read_text()
    for name in SHIPPED_RUNS:
        evaluated = json.loads((MODELS / name / "execution.json").read_text())["evaluated"]
        key = json.loads((MODELS / name / "manifest.json").read_text())["key"]
        row = next((line for line in readme.splitlines() if line.startswith(f"| `{name}/`")),
                   None)
        assert row is not None, name
        assert f"`{evaluated['eval_key'][:16]}`" in row and f"`{key[:16]}`" in row, name
        assert f"| {evaluated['successes']}/{evaluated['trials']} |" in row, name
        assert evaluated["split"] == "eval" and evaluated["seed"] == 3000, name
