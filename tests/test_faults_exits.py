"""Fault injection (issue 11), continued: the exit codes and messages the README promises for
bad input, usage errors and a read-only cache, and a copied cache that reads its own training
curves (the cache, workers and bad data under faults: test_faults.py)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import faults_support as fs
import pytest

from craft_cli.cache.store import Cache

# 9. exit codes and messages ---------------------------------------------------------------------

BIG = str(10**9)


@pytest.mark.parametrize("args, says", [
    (["collect", "shaft_in_hole", "--seed", str(2**64)], "seed must be in [0, 4294967295]"),
    (["collect", "shaft_in_hole", "--episodes", BIG], "episodes must be in [1, 10000]"),
    (["collect", "shaft_in_hole", "--backend", "dask", "--scheduler", "tcp//host"],
     "scheduler address 'tcp//host'"),
    (["collect", "shaft_in_hole", "--episodes", "abc"], "Invalid value for '--episodes'"),
    (["cache", "verify"], "no cache at"),
    (["run", "trials.toml"], "'trials' in [eval] must be in [0, 10000]"),
    (["run", "steps.toml"], "'steps' in [train] must be in [1, 10000000]"),
    (["run", "port.toml"], "with a port in 1-65535"),
])
def test_bad_input_exits_2_with_one_line_before_any_work(capsys, tmp_path, monkeypatch,
                                                          args, says) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "trials.toml").write_text(fs.RECIPE.replace("trials = 1", f"trials = {BIG}"))
    (tmp_path / "steps.toml").write_text(fs.RECIPE.replace("steps = 5", f"steps = {BIG}"))
    (tmp_path / "port.toml").write_text(fs.RECIPE.replace(
        "trials = 1", 'trials = 1\nbackend = "dask"\nscheduler = "tcp://host:99999"'))
    code, _, err = fs.cli(capsys, "--cache-dir", str(tmp_path / "cache"), *args)
    assert code == 2 and says in fs.one_error_line(err)
    assert not (tmp_path / "cache").exists()  # nothing was done


def test_usage_errors_are_one_line_and_verbose_adds_the_help(capsys, tmp_path) -> None:
    code, out, err = fs.cli(capsys, "collect", "shaft_in_hole", "--epsiodes", "2")
    assert code == 2 and "No such option: --epsiodes" in fs.one_error_line(err) and out == ""
    code, out, err = fs.cli(capsys, "collect", "shaft_in_hole", "--epsiodes", "2", "-v")
    assert code == 2 and "--episodes" in out and "No such option" in fs.one_error_line(err)
    cache_file = tmp_path / "file"
    cache_file.write_text("mine")
    code, _, err = fs.cli(capsys, "--cache-dir", str(cache_file), "collect", "shaft_in_hole")
    assert code == 2 and "is a file" in fs.one_error_line(err) and cache_file.read_text() == "mine"


def test_a_read_only_cache_is_refused_up_front_and_gc_says_what_it_kept(tmp_path: Path) -> None:
    prefix = fs.unprivileged()
    root = tmp_path / "cache"
    Cache(root).ensure_root()
    (root / ".work" / "collect-abc" / "episodes").mkdir(parents=True)
    (root / ".work" / "collect-abc" / "episodes" / "episode_000000.h5").write_text("done")
    for path in (root / ".work", root):
        path.chmod(0o555)
    try:
        def craft(*args: str) -> subprocess.CompletedProcess:
            argv = ", ".join(repr(a) for a in ("--cache-dir", str(root), *args))
            return fs.python(f"from craft_cli.app import main; main([{argv}])", *prefix)

        run = craft("collect", "shaft_in_hole", "--episodes", "1")
        assert run.returncode == 2 and "not writable" in fs.one_error_line(run.stderr)
        gc = craft("cache", "gc")
        line = fs.one_error_line(gc.stderr)
        assert gc.returncode == 1 and "could not remove 1 of 1" in line and "collect-abc" in line
        assert (root / ".work" / "collect-abc" / "episodes" / "episode_000000.h5").is_file()
    finally:
        for path in (root, root / ".work"):
            path.chmod(0o755)


# 10. a copied cache reports the same ------------------------------------------------------------


def test_a_copied_cache_reads_its_own_training_curves(tmp_path: Path) -> None:
    from stages import evaluate, report
    from stages.report.loading import load_curves, load_result, read_runs

    cache = Cache(tmp_path / "a")

    def train_stage(config, inputs, out_dir: Path, progress=None) -> None:
        (out_dir / "metrics.jsonl").write_text("".join(
            json.dumps({"step": s, "loss": 1 / (s + 1), "task_loss": 0.5 / (s + 1), "kl": 0.1,
                        "lambda": 0.01}) + "\n" for s in range(5)))

    def eval_stage(config, inputs, out_dir: Path, progress=None) -> None:
        ckpt = {"meta": {"variant": "craft"}, "train": {"policy": "flow", "steps": 5, "seed": 0}}
        results = evaluate._results(evaluate.EvalConfig(task="shaft_in_hole", trials=1),
                                    "shaft_in_hole", ckpt, inputs["checkpoint"],
                                    [{"seed": 1000, "success": True}], 1.0)
        (out_dir / "results.json").write_text(json.dumps(results))

    trained = cache.run("train", train_stage, fs.Cfg(), {})
    evaluated = cache.run("eval", eval_stage, fs.Cfg(), {"checkpoint": trained.path})
    ref = json.loads((evaluated.path / "results.json").read_text())["checkpoint"]
    assert ref["key"] == trained.key and ref["artifact"] == f"train/{trained.path.name}"
    assert str(tmp_path) not in json.dumps(ref)  # no absolute path
    before = report.run(report.ReportConfig(), {"results": [evaluated.path]}, tmp_path / "r1")

    shutil.copytree(cache.root, tmp_path / "b")
    shutil.rmtree(cache.root)  # moved, not just copied
    copied = tmp_path / "b" / "eval" / evaluated.path.name
    result = load_result(copied)
    assert result.metrics_path == tmp_path / "b" / "train" / trained.path.name / "metrics.jsonl"
    runs, notes = read_runs([result])
    curves = load_curves(runs)
    assert notes == [] and curves["flow/craft seed 0"]["loss"][0] == [0, 1, 2, 3, 4]
    after = report.run(report.ReportConfig(), {"results": [copied]}, tmp_path / "r2")
    assert after.read_text() == before.read_text()

    legacy = json.loads((copied / "results.json").read_text())  # an older results.json
    legacy["checkpoint"] = {"metrics_path": str(tmp_path / "a" / ref["artifact"] / "metrics.jsonl")}
    (tmp_path / "b" / "eval" / "legacy").mkdir()
    (tmp_path / "b" / "eval" / "legacy" / "results.json").write_text(json.dumps(legacy))
    assert load_result(tmp_path / "b" / "eval" / "legacy").metrics_path == result.metrics_path
