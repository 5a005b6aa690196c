"""Fake stages with the contract's config fields, a fake task registry and the ``calls``
fixture that installs them, for the command-line tests (no torch, no mujoco)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from faults_support import fake_stage
from typer.testing import CliRunner

from craft_cli import plans
from craft_cli.app import app
from stages.common.stage import Stage
from stages.pretrain import PretrainConfig  # the real ones: every setting is an option
from stages.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ["collect", "convert", "train", "pretrain", "eval", "report", "run", "export", "cache",
            "tasks"]
# the commands that take the root options (--cache-dir, --json): every one but `tasks`
CACHE_COMMANDS = ["collect", "convert", "train", "pretrain", "eval", "report", "run",
                  "export lerobot", "cache ls", "cache verify", "cache gc"]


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
    search: str = ""
    perturb_rad: float = 0.0
    perturb_tau_s: float = 0.0


@dataclass(frozen=True)
class ConvertConfig:
    rate_hz: float | None = None
    image_size: int = 96
    seed: int = 0
    successful_only: bool = True
    valid_fraction: float = 0.1


@dataclass(frozen=True)
class EvalConfig:
    task: str
    variant: str = "nominal"
    trials: int = 20
    seed: int | None = None  # as the real one: the split's first seed
    split: str = "eval"
    action_steps: int = 8
    sample_steps: int = 0
    temporal_ensemble: float = 0.0
    videos: int = 2
    max_duration_s: float = 0.0
    snapshot: int = 0

    def __post_init__(self) -> None:  # train: None (the training demos' own seeds)
        if self.seed is None and self.split != "train":
            object.__setattr__(self, "seed", 5000 if self.split == "valid" else 1000)


@dataclass(frozen=True)
class ReportConfig:
    title: str | None = None


class Calls(list):
    def stages(self) -> list[str]:
        return [stage for stage, _ in self]


def fake_stages(calls: Calls, fail: str | None = None):
    def make(name: str, config_cls: type) -> Stage:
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

        return fake_stage(name, run, config_cls)

    impls = {"collect": make("collect", CollectConfig), "convert": make("convert", ConvertConfig),
             "train": make("train", TrainConfig), "eval": make("eval", EvalConfig),
             "pretrain": make("pretrain", PretrainConfig),
             "report": make("report", ReportConfig)}
    return impls.__getitem__


TASKS = {"peg": SimpleNamespace(name="peg", variants=("nominal", "ood-object"),
                                trials={"nominal": 4, "ood-object": 3}, instruction="insert the peg")}


def install_fake_stages(monkeypatch, tmp_path: Path) -> Calls:
    """The fake stages and tasks in place of the real ones, a cache in tmp_path (the ``calls``
    fixture of conftest.py)."""
    calls = Calls()
    monkeypatch.setattr(plans, "load_stage", fake_stages(calls))
    monkeypatch.setattr(plans, "load_tasks", lambda: TASKS)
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


