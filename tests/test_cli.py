"""The command line and `craft run`, over fake stages (no torch, no mujoco)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from craft_cli import pipeline
from craft_cli.app import app
from craft_cli.pipeline import StageImpl
from stages.common.errors import BadInput

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ["collect", "convert", "train", "eval", "report", "run", "cache", "tasks"]


# --------------------------------------------------------------------------------------------
# fake stages with the contract's config fields


@dataclass(frozen=True)
class CollectConfig:
    task: str
    episodes: int = 50
    seed: int = 0
    variant: str = "nominal"
    operator: str = "scripted"
    camera_size: int = 128
    rate_hz: float = 20.0


@dataclass(frozen=True)
class ConvertConfig:
    rate_hz: float | None = None
    image_size: int = 96
    seed: int = 0


@dataclass(frozen=True)
class TrainConfig:
    policy: str = "flow"
    variant: str = "craft"
    steps: int = 100
    seed: int = 0
    batch_size: int = 32
    encoder: str = "train"

    def __post_init__(self) -> None:
        if self.variant not in ("craft", "base"):
            raise BadInput(f"unknown variant {self.variant!r}; known: base, craft")


@dataclass(frozen=True)
class EvalConfig:
    task: str
    variant: str = "nominal"
    trials: int = 20
    seed: int | None = None  # as the real one: the split's first seed
    split: str = "eval"

    def __post_init__(self) -> None:
        if self.seed is None:
            object.__setattr__(self, "seed", 0 if self.split == "train" else 1000)


@dataclass(frozen=True)
class PretrainConfig:
    policy: str = "flow"
    steps: int = 100
    seed: int = 0


@dataclass(frozen=True)
class ReportConfig:
    title: str | None = None


class Calls(list):
    def stages(self) -> list[str]:
        return [stage for stage, _ in self]


def fake_stages(calls: Calls, fail: str | None = None):
    def make(name: str, config_cls: type) -> StageImpl:
        def run(config, inputs, out_dir: Path, progress=None, **runtime):
            calls.append((name, runtime))
            if name == fail:
                raise RuntimeError(f"{name} broke")
            if progress is not None:
                progress(0, 2, "working")
                progress(2, 2, "working")
            summary = {"stage": name, "inputs": {k: str(v) for k, v in inputs.items()}}
            if name == "collect":
                summary["success_rate"] = 0.75
            (out_dir / "summary.json").write_text(json.dumps(summary))
            (out_dir / f"{name}.txt").write_text(repr(config))
            return out_dir

        return StageImpl(name, config_cls, run)

    impls = {"collect": make("collect", CollectConfig), "convert": make("convert", ConvertConfig),
             "train": make("train", TrainConfig), "eval": make("eval", EvalConfig),
             "pretrain": make("pretrain", PretrainConfig),
             "report": make("report", ReportConfig)}
    return impls.__getitem__


TASKS = {"peg": SimpleNamespace(name="peg", variants=("nominal", "ood-object"),
                                trials={"nominal": 4, "ood-object": 3}, instruction="insert the peg")}


@pytest.fixture
def calls(monkeypatch, tmp_path: Path) -> Calls:
    calls = Calls()
    monkeypatch.setattr(pipeline, "load_stage", fake_stages(calls))
    monkeypatch.setattr(pipeline, "load_tasks", lambda: TASKS)
    monkeypatch.setenv("CRAFT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    return calls


def craft(*args: str):
    return CliRunner().invoke(app, list(args))


def last_line(text: str) -> str:
    return text.strip().splitlines()[-1]


RECIPE = """
name = "tiny"
[collect]
task = "peg"
episodes = 2
[train]
variants = ["craft", "base"]
steps = 5
[eval]
variants = ["nominal"]
workers = 2
[report]
title = "Tiny"
"""


# --------------------------------------------------------------------------------------------
# help and import cost


def test_help_lists_every_command() -> None:
    result = craft("--help")
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.stdout
    for command in COMMANDS[:-2] + ["cache ls", "cache verify", "cache gc"]:
        sub = craft(*command.split(), "--help")
        assert sub.exit_code == 0 and "--cache-dir" in sub.stdout and "--json" in sub.stdout


def test_train_help_lists_the_backbones_variants_and_resume() -> None:
    from stages.policy.variants import POLICIES, VARIANTS

    result = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "250"})
    assert result.exit_code == 0
    text = " ".join(result.stdout.split())
    for name in (*POLICIES, *VARIANTS):
        assert f"{name} (" in text, name
    assert {"flow", "diffusion", "act"} <= set(POLICIES)
    assert {"craft", "base", "vib", "force", "factr"} <= set(VARIANTS)
    assert "--resume" in text and "--device" in text


def test_pretrain_then_train_from_its_base(calls: Calls) -> None:
    raw = Path(last_line(craft("collect", "peg", "--episodes", "2").stdout))
    dataset = Path(last_line(craft("convert", str(raw)).stdout))
    out = craft("pretrain", str(dataset), str(dataset), "--steps", "3", "--json")
    assert out.exit_code == 0, out.output
    summary = json.loads(out.stdout)
    assert summary["stage"] == "pretrain"
    assert summary["inputs"] == {"datasets": str([dataset, dataset])}
    base = Path(summary["artifact"])
    trained = craft("train", str(dataset), "--base", base.name[:8], "--json")
    assert trained.exit_code == 0, trained.output
    assert json.loads(trained.stdout)["inputs"] == {"dataset": str(dataset), "base": str(base)}
    both = craft("train", str(dataset), "--base", str(base), "--from-scratch")
    assert both.exit_code == 2 and "exclude each other" in both.stderr
    wrong = craft("train", str(dataset), "--base", str(dataset))
    assert wrong.exit_code == 2 and "expected pretrain" in wrong.stderr


def test_importing_the_app_imports_no_heavy_module() -> None:
    """The options come from the stage configs, so the app imports the stage modules: those
    (and what their configs need) import nothing heavy until a stage runs."""
    code = ("import sys, craft_cli.app\n"
            "heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'mujoco', 'pinocchio',"
            " 'numpy', 'h5py', 'matplotlib', 'sentence_transformers')"
            " or m.startswith(('stages.tasks', 'stages.data'))"
            " or m.startswith('stages.sim.') and m != 'stages.sim.clocks'"
            " or m.startswith('stages.policy.') and m != 'stages.policy.variants']\n"
            "print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------------------------
# bad input: exit 2, one line, no traceback (real subprocess, real stages never imported)


def _run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "CRAFT_CACHE_DIR": str(cwd / "cache")}
    return subprocess.run([sys.executable, "-m", "craft_cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, check=False)


def test_missing_recipe_exits_2_with_one_line(tmp_path: Path) -> None:
    out = _run_cli("run", "missing.toml", cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr == "error: recipe missing.toml: no such file\n"
    assert "Traceback" not in out.stdout + out.stderr


def test_recipe_with_unknown_key_exits_2_naming_it(tmp_path: Path) -> None:
    (tmp_path / "r.toml").write_text('[collect]\ntask = "peg"\n[train]\nstpes = 3\n')
    out = _run_cli("run", "r.toml", cwd=tmp_path)
    assert out.returncode == 2 and len(out.stderr.splitlines()) == 1
    assert "unknown key 'stpes' in [train]" in out.stderr and "Traceback" not in out.stderr


def test_missing_artifact_exits_2(tmp_path: Path) -> None:
    out = _run_cli("convert", str(tmp_path / "nothing"), cwd=tmp_path)
    assert out.returncode == 2 and len(out.stderr.splitlines()) == 1
    assert out.stderr.startswith("error: RAW ") and "no such artifact" in out.stderr


# --------------------------------------------------------------------------------------------
# stage commands over fake stages


def test_stage_commands_chain_and_print_the_path_last(calls: Calls) -> None:
    collected = craft("collect", "peg", "--episodes", "2")
    assert collected.exit_code == 0, collected.output
    raw = Path(last_line(collected.stdout))
    assert raw.is_dir() and (raw / "manifest.json").exists() and raw.parent.name == "collect"
    assert "success_rate: 0.75" in collected.stdout

    converted = craft("convert", str(raw), "--json")
    assert converted.exit_code == 0, converted.output
    summary = json.loads(converted.stdout)
    dataset = Path(summary["artifact"])
    assert summary["stage"] == "convert" and summary["inputs"] == {"raw": str(raw)}

    trained = craft("train", str(dataset), "--variant", "base", "--steps", "3", "--resume")
    ckpt = Path(last_line(trained.stdout))
    assert trained.exit_code == 0 and calls[-1] == ("train", {"resume": True})

    evaluated = craft("eval", ckpt.name[:8], "--workers", "3")  # a key prefix works too
    assert evaluated.exit_code == 0, evaluated.output
    assert calls[-1] == ("eval", {"workers": 3})
    results = Path(last_line(evaluated.stdout))
    on_dask = craft("eval", ckpt.name[:8], "--backend", "dask", "--scheduler",
                    "tcp://127.0.0.1:8786")  # a runtime choice: the same key, a cache hit
    assert on_dask.exit_code == 0 and Path(last_line(on_dask.stdout)) == results
    bad = craft("eval", ckpt.name[:8], "--scheduler", "tcp://127.0.0.1:8786")
    assert bad.exit_code == 2 and "needs --backend dask" in bad.output
    assert craft("collect", "peg", "--backend", "ray").exit_code == 2
    manifest = json.loads((results / "manifest.json").read_text())
    assert manifest["config"] == {"task": "peg", "variant": "nominal", "trials": 4, "seed": 1000,
                                  "split": "eval"}
    on_train = craft("eval", ckpt.name[:8], "--split", "train", "--json")  # the demos' scenes
    assert on_train.exit_code == 0, on_train.output
    train_manifest = json.loads((Path(json.loads(on_train.stdout)["artifact"])
                                 / "manifest.json").read_text())
    assert train_manifest["config"]["split"] == "train" and train_manifest["config"]["seed"] == 0

    reported = craft("report", str(results), "--out", "exported")
    assert reported.exit_code == 0 and Path(last_line(reported.stdout)).parent.name == "report"
    assert (Path("exported") / "report.txt").exists()

    again = craft("collect", "peg", "--episodes", "2")
    assert last_line(again.stdout) == str(raw) and calls.stages().count("collect") == 1


def test_unknown_task_exits_2_listing_the_tasks(calls: Calls) -> None:
    result = craft("collect", "usb")
    assert result.exit_code == 2 and calls == []
    assert result.stderr == "error: unknown task 'usb'; known: peg\n"


def test_wrong_artifact_kind_exits_2(calls: Calls) -> None:
    raw = last_line(craft("collect", "peg").stdout)
    result = craft("train", raw)
    assert result.exit_code == 2 and "is a collect artifact; expected convert" in result.stderr


def test_a_failing_stage_exits_1_and_leaves_no_artifact(monkeypatch, calls: Calls) -> None:
    monkeypatch.setattr(pipeline, "load_stage", fake_stages(calls, fail="collect"))
    result = craft("collect", "peg")
    assert result.exit_code == 1
    assert result.stderr.startswith("error: stage collect failed: RuntimeError: collect broke")
    assert "Traceback" not in result.stderr
    assert not (Path("cache") / "collect").exists() or not any((Path("cache") / "collect").iterdir())
    verbose = craft("collect", "peg", "-v")
    assert verbose.exit_code == 1 and "Traceback" in verbose.stderr


def test_cache_ls_verify_gc(calls: Calls) -> None:
    raw = Path(last_line(craft("collect", "peg").stdout))
    listed = craft("cache", "ls")
    assert listed.exit_code == 0 and "collect" in listed.stdout and raw.name in listed.stdout
    assert json.loads(craft("cache", "ls", "--json").stdout)[0]["config"]["task"] == "peg"
    assert craft("cache", "verify").exit_code == 0

    (raw / "collect.txt").write_text("tampered")
    verified = craft("cache", "verify")
    assert verified.exit_code == 1
    assert f"collect/{raw.name}" in verified.stdout and f"collect/{raw.name}" in verified.stderr
    assert "collect.txt" in verified.stdout
    rebuilt = craft("collect", "peg")
    assert calls.stages().count("collect") == 2 and last_line(rebuilt.stdout) == str(raw)

    gc = craft("cache", "gc", "--dry-run")
    assert gc.exit_code == 0 and "would remove" in gc.stdout and "failed verify" in gc.stdout
    assert craft("cache", "gc").exit_code == 0
    assert not any((Path("cache") / ".corrupt").iterdir())
    assert craft("cache", "verify").exit_code == 0


def test_tasks_lists_the_registry(calls: Calls) -> None:
    result = craft("tasks", "--json")
    assert result.exit_code == 0
    (task,) = json.loads(result.stdout)["tasks"]
    assert {k: task[k] for k in ("name", "variants", "trials", "instruction")} == {
        "name": "peg", "variants": ["nominal", "ood-object"],
        "trials": {"nominal": 4, "ood-object": 3}, "instruction": "insert the peg"}
    assert "insert the peg" in craft("tasks").stdout


# --------------------------------------------------------------------------------------------
# craft run


def test_run_is_cached_and_reruns_exactly_what_is_downstream(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE)
    first = craft("run", "r.toml")
    assert first.exit_code == 0, first.output
    report = Path(last_line(first.stdout))
    assert report.parent.name == "report" and (report / "manifest.json").exists()
    assert calls.stages() == ["collect", "convert", "train", "eval", "train", "eval", "report"]
    assert ("eval", {"workers": 2}) in calls
    manifest = json.loads((report / "manifest.json").read_text())
    assert manifest["config"] == {"title": "Tiny"} and len(manifest["inputs"]["results"]) == 2

    calls.clear()
    second = craft("run", "r.toml")
    assert second.exit_code == 0 and calls == [] and last_line(second.stdout) == str(report)

    dry = craft("run", "r.toml", "--dry-run", "--json")
    assert all(step["hit"] for step in json.loads(dry.stdout)["steps"]) and calls == []

    Path("r.toml").write_text(RECIPE.replace("steps = 5", "steps = 6"))
    dry = json.loads(craft("run", "r.toml", "--dry-run", "--json").stdout)
    status = {step["id"]: (step["hit"], step["reason"]) for step in dry["steps"]}
    assert status["collect peg"] == (True, "") and status["convert peg"] == (True, "")
    assert status["train peg flow/craft seed 0"] == (False, "config changed: steps")
    assert status["eval peg flow/base seed 0 @ nominal"] == (False, "input changed")
    assert status["report tiny"] == (False, "input changed")
    table = craft("run", "r.toml", "--dry-run")
    assert "config changed: steps" in table.stdout and calls == []
    assert last_line(table.stdout) == dry["artifact"]

    third = craft("run", "r.toml")
    assert third.exit_code == 0
    assert calls.stages() == ["train", "eval", "train", "eval", "report"]
    assert last_line(third.stdout) == dry["artifact"] != str(report)


def test_run_validates_every_config_before_any_work(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE.replace('["craft", "base"]', '["craft", "vib"]'))
    result = craft("run", "r.toml")
    assert result.exit_code == 2 and calls == []
    assert result.stderr == "error: recipe r.toml: [train]: unknown variant 'vib'; known: base, craft\n"

    Path("r.toml").write_text(RECIPE + "[train.options]\nbatch_sise = 8\n")
    result = craft("run", "r.toml")
    assert result.exit_code == 2 and "no field 'batch_sise'" in result.stderr
    assert "batch_size" in result.stderr

    Path("r.toml").write_text(RECIPE.replace('task = "peg"', 'task = "usb"'))
    result = craft("run", "r.toml")
    assert result.exit_code == 2 and "unknown task 'usb'" in result.stderr and calls == []


def test_run_options_reach_the_config(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE + "[train.options]\nbatch_size = 8\n")
    plan = pipeline.plan_recipe(__import__("craft_cli.recipe").recipe.load_recipe("r.toml"))
    trains = [s for s in plan.steps if s.stage == "train"]
    assert [s.config.batch_size for s in trains] == [8, 8]
    assert {s.config.variant for s in trains} == {"craft", "base"}
