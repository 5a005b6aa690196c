"""Logs a person can watch while a stage runs: the cache names a stage's live logs in its work
dir when the stage starts; training's metrics are on disk record by record; on a stderr that is
not a terminal, progress is plain periodic lines."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from craft_cli.cache.store import Cache
from craft_cli.console import StageConsole
from stages import train
from stages.policy.monitor import MetricsLog


@dataclass(frozen=True)
class Cfg:
    n: int = 1


def test_the_cache_names_a_stages_live_log_and_each_record_is_on_disk_at_once(tmp_path):
    lines: list[str] = []
    seen: list[dict] = []

    def stage(config, inputs, out_dir: Path, progress=None, **runtime):
        log = MetricsLog(out_dir / "metrics.jsonl")
        log.append({"step": 0, "loss": 1.5})  # no flush asked for: read it while the log is open
        announced = Path(lines[-1].split(": ", 1)[1])
        seen.extend(json.loads(line) for line in announced.read_text().splitlines())
        log.close()
        (out_dir / "summary.json").write_text("{}")
        return out_dir

    outcome = Cache(tmp_path / "cache", log=lines.append).run("train", stage, Cfg(),
                                                              live_logs=("metrics.jsonl",))
    assert lines and lines[-1].startswith("  logging train/") and "metrics.jsonl" in lines[-1]
    assert seen == [{"step": 0, "loss": 1.5}]
    assert (outcome.path / "metrics.jsonl").is_file()


def test_training_and_pretraining_declare_their_live_logs():
    from stages import pretrain

    for stage in (train.STAGE, pretrain.STAGE):
        assert set(stage.logs({})) == {"metrics.jsonl", "reliance.jsonl"}
        assert "tensorboard" in stage.logs({"logger": "tensorboard"})


def test_tensorboard_logger_writes_the_jsonl_scalars_as_events(tmp_path):
    """--logger tensorboard: every numeric metric of metrics.jsonl (and the reliance log, under
    reliance/) is a TensorBoard scalar at the same step with the same value."""
    pytest.importorskip("tensorboard")
    import numpy as np
    from policy_data import make_dataset
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    data = make_dataset(tmp_path / "dataset.hdf5", demos=1, steps=12, size=16)
    config = train.TrainConfig(steps=4, batch_size=2, chunk=2, warmup_steps=0, checkpoints=2,
                               ema=0.0, reliance_windows=2)
    out = train.run(config, {"dataset": data}, tmp_path / "ckpt", threads=1, logger="tensorboard",
                    embeddings=np.zeros((1, 384), np.float32))
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 4
    for key in ("loss", "task_loss", "kl", "lr"):
        got = [(e.step, e.value) for e in events.Scalars(key)]
        assert got == [(r["step"], pytest.approx(r[key], rel=1e-6)) for r in records], key
    reliance = [json.loads(line) for line in (out / "reliance.jsonl").read_text().splitlines()]
    numeric = [k for k, v in reliance[-1].items() if k != "step" and isinstance(v, float)]
    assert numeric and all(f"reliance/{k}" in tags for k in numeric)
    # a checkpoint after `step` steps is drawn where the loss of its last step is (step - 1)
    got = [e.step for e in events.Scalars(f"reliance/{numeric[0]}")]
    assert got == [r["step"] - 1 for r in reliance] and set(got) <= {r["step"] for r in records}


def test_an_unknown_or_missing_logger_is_refused_before_training(tmp_path, monkeypatch):
    import importlib.util

    from stages.common.errors import BadInput

    with pytest.raises(BadInput, match="unknown logger 'wandb'; known: jsonl, tensorboard"):
        train.check_logger("wandb")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(BadInput, match=r"pip install 'craft\[tensorboard\]'"):
        train.check_logger("tensorboard")


def test_progress_on_a_non_terminal_stderr_is_plain_lines(capsys):
    with StageConsole(plain_every_s=3600.0) as ui:
        update = ui.progress("train shaft")
        for done in range(11):
            update(done, 10, "step")
    err = capsys.readouterr().err.splitlines()
    assert err == ["  working  train shaft: step  0/10", "  working  train shaft: step  10/10"]
    with StageConsole(plain_every_s=0.0) as ui:
        update = ui.progress("eval")
        for done in range(3):
            update(done, 0, "trial")
    assert len(capsys.readouterr().err.splitlines()) == 3
    with StageConsole(quiet=True) as ui:
        ui.progress("eval")(1, 2, "trial")
    assert capsys.readouterr().err == ""
