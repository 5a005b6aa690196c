"""The stage commands and `craft run`, over fake stages (no torch, no mujoco); help, import cost
and bad input in a real subprocess: test_cli_help.py."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
from cli_support import COMMANDS, RECIPE, ROOT, Calls, craft, fake_stages, last_line  # noqa: F401

from craft_cli import planning, plans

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

    trained = craft("train", str(dataset), "--variant", "base", "--steps", "3", "--restart")
    ckpt = Path(last_line(trained.stdout))
    assert trained.exit_code == 0 and calls[-1] == ("train", {})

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
                                  "split": "eval", "action_steps": 8, "sample_steps": 0,
                                  "temporal_ensemble": 0.0,
                                  "videos": 2, "max_duration_s": 0.0, "snapshot": 0}
    on_train = craft("eval", ckpt.name[:8], "--split", "train", "--json")  # the demos' scenes
    assert on_train.exit_code == 0, on_train.output
    train_manifest = json.loads((Path(json.loads(on_train.stdout)["artifact"])
                                 / "manifest.json").read_text())
    assert train_manifest["config"]["split"] == "train" and train_manifest["config"]["seed"] is None
    chunked = craft("eval", ckpt.name[:8], "--action-steps", "4", "--temporal-ensemble", "0.01",
                    "--json")  # how chunks are executed: in the key, a result of its own
    chunked_config = json.loads((Path(json.loads(chunked.stdout)["artifact"])
                                 / "manifest.json").read_text())["config"]
    assert (chunked_config["action_steps"], chunked_config["temporal_ensemble"]) == (4, 0.01)
    swarm = craft("eval", ckpt.name[:8], "--workers", "100000")
    assert swarm.exit_code == 2 and "workers" in swarm.stderr

    reported = craft("report", str(results), "--out", "exported", "--title", "Mine")
    assert reported.exit_code == 0 and Path(last_line(reported.stdout)).parent.name == "report"
    assert "title='Mine'" in (Path("exported") / "report.txt").read_text()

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
    monkeypatch.setattr(plans, "load_stage", fake_stages(calls, fail="collect"))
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
    # what the cached stages cost, from their manifests: per step, and summed per stage
    built = {s["id"]: s["wall_s"] for s in json.loads(dry.stdout)["steps"]}
    manifest = json.loads((report / "manifest.json").read_text())
    assert built["report tiny"] == manifest["timings"]["wall_s"] >= 0
    assert json.loads(dry.stdout)["built_wall_s"]["train"] == pytest.approx(
        built["train peg flow/craft seed 0"] + built["train peg flow/base seed 0"])
    assert "the cached ones took " in craft("run", "r.toml", "--dry-run").stdout
    assert "of CPU time" in craft("run", "r.toml", "--dry-run").stdout  # each build's, kept
    assert all(s["cpu_s"] is not None for s in json.loads(dry.stdout)["steps"])
    assert json.loads(dry.stdout)["built_busy_s"] > 0
    assert json.loads(dry.stdout)["estimate"]["cpu_s"] == 0  # nothing left to cost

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
    # every step that would run has a new key and no cached like (craft_cli.estimate)
    assert "the 5 that would run: no cached stage is like any of them" in table.stdout
    assert sum(map(len, dry["estimate"]["unknown"].values())) == 5

    third = craft("run", "r.toml")
    assert third.exit_code == 0
    assert calls.stages() == ["train", "eval", "train", "eval", "report"]
    assert last_line(third.stdout) == dry["artifact"] != str(report)

    # a second seed: its trainings and evaluations are costed at the first seed's rates
    Path("r.toml").write_text(RECIPE.replace("steps = 5", "steps = 6\nseeds = [0, 1]"))
    dry = json.loads(craft("run", "r.toml", "--dry-run", "--json").stdout)
    cpu = {s["id"]: s["cpu_s"] for s in dry["steps"]}
    left = {s["id"]: s["estimate_s"] for s in dry["steps"] if s["runs"]}
    assert left["train peg flow/craft seed 1"] == pytest.approx(
        statistics.median([cpu["train peg flow/craft seed 0"], cpu["train peg flow/base seed 0"]]))
    assert dry["estimate"]["costed"] == {"train": 2, "eval": 2}
    assert dry["estimate"]["unknown"] == {"report": ["report tiny"]}
    assert "the 5 that would run: about " in craft("run", "r.toml", "--dry-run").stdout


def test_run_workers_override_the_recipes_and_build_the_same_artifacts(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE)
    first = craft("run", "r.toml", "--workers", "eval=1")
    assert first.exit_code == 0, first.output
    assert ("eval", {"workers": 1}) in calls and ("eval", {"workers": 2}) not in calls
    calls.clear()
    again = craft("run", "r.toml")  # the recipe's own workers: the same keys, all cached
    assert again.exit_code == 0 and calls == [] and last_line(again.stdout) == last_line(
        first.stdout)
    bad = craft("run", "r.toml", "--workers", "report=2")
    assert bad.exit_code != 0 and "'report' takes no worker count" in bad.output
    calls.clear()
    jobs = craft("run", "r.toml", "--jobs", "2")  # all cached: the report, no worker started
    assert jobs.exit_code == 0 and calls == [] and last_line(jobs.stdout) == last_line(
        first.stdout)
    assert craft("run", "r.toml", "--jobs", "0").exit_code != 0  # at least one


def test_run_only_builds_the_steps_it_names_and_what_they_need(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE)
    dry = json.loads(craft("run", "r.toml", "--only", "flow/base", "--dry-run", "--json").stdout)
    assert [s["id"] for s in dry["steps"]] == ["collect peg", "convert peg",
                                               "train peg flow/base seed 0",
                                               "eval peg flow/base seed 0 @ nominal"]
    assert dry["planned"] == 7 and calls == []
    table = craft("run", "r.toml", "--only", "flow/base", "--dry-run").stdout
    assert "--only: 4 of the recipe's 7 stages" in table
    result = craft("run", "r.toml", "--only", "eval *base*")  # a glob; craft's train left out
    assert result.exit_code == 0, result.output
    assert calls.stages() == ["collect", "convert", "train", "eval"]
    calls.clear()
    whole = craft("run", "r.toml")  # the rest: base's stages cached
    assert whole.exit_code == 0 and calls.stages() == ["train", "eval", "report"]

    missing = craft("run", "r.toml", "--only", "diffusion")
    assert missing.exit_code == 2
    assert "--only 'diffusion' names no step of r.toml; its steps" in missing.stderr
    assert "train peg flow/craft seed 0" in missing.stderr
    no_report = craft("run", "r.toml", "--only", "train", "--out", "x")
    assert no_report.exit_code == 2 and "--only leaves the report out" in no_report.stderr


def test_run_validates_every_config_before_any_work(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE.replace('["craft", "base"]', '["craft", "vibe"]'))
    result = craft("run", "r.toml")
    assert result.exit_code == 2 and calls == []
    assert result.stderr.startswith("error: recipe r.toml: 'variants' in [train]: unknown "
                                    "variant 'vibe' (did you mean 'vib'?); known: base, craft")

    Path("r.toml").write_text(RECIPE + "[train.options]\nbatch_sise = 8\n")
    result = craft("run", "r.toml")
    assert result.exit_code == 2 and "no field 'batch_sise'" in result.stderr
    assert "batch_size" in result.stderr

    Path("r.toml").write_text(RECIPE.replace('task = "peg"', 'task = "usb"'))
    result = craft("run", "r.toml")
    assert result.exit_code == 2 and "unknown task 'usb'" in result.stderr and calls == []


def test_run_options_reach_the_config(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE + "[train.options]\nbatch_size = 8\n")
    plan = planning.plan_recipe(__import__("craft_cli.recipe").recipe.load_recipe("r.toml"))
    trains = [s for s in plan.steps if s.stage == "train"]
    assert [s.config.batch_size for s in trains] == [8, 8]
    assert {s.config.variant for s in trains} == {"craft", "base"}


def test_every_training_setting_is_an_option_and_keys_as_the_recipe_does(calls: Calls) -> None:
    raw = last_line(craft("collect", "peg", "--episodes", "2").stdout)
    dataset = last_line(craft("convert", raw).stdout)
    trained = craft("train", dataset, "--variant", "base", "--batch-size", "64", "--lr", "3e-4",
                    "--steps", "20", "--ema", "0", "--snapshots", "--json")
    assert trained.exit_code == 0, trained.output
    manifest = json.loads((Path(json.loads(trained.stdout)["artifact"]) / "manifest.json")
                          .read_text())
    config = manifest["config"]
    assert (config["batch_size"], config["lr"], config["steps"]) == (64, 3e-4, 20)
    assert config["ema"] == 0 and config["snapshots"] is True
    Path("r.toml").write_text(RECIPE.replace('variants = ["craft", "base"]\nsteps = 5',
                                             'variants = ["base"]\nsteps = 20')
                              + "[train.options]\nbatch_size = 64\nlr = 3e-4\nema = 0.0\n"
                              "snapshots = true\n")
    plan = planning.plan_recipe(__import__("craft_cli.recipe").recipe.load_recipe("r.toml"))
    train_step = next(s for s in plan.steps if s.stage == "train")
    assert train_step.key == manifest["key"]  # one setting, one key, however it was given
    help_text = craft("train", "--help").output
    for panel in ("Optimisation", "Architecture", "Bottleneck (VIB variants)", "Diffusion head"):
        assert panel in help_text


def test_run_names_every_artifact_by_its_step_and_ls_reads_as_settings(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE)
    result = craft("run", "r.toml")
    assert result.exit_code == 0, result.output
    links = sorted(Path("runs/tiny").iterdir())
    names = [p.name for p in links]
    assert "train-peg-flow-base-s0" in names and "report-tiny" in names
    assert all(p.is_symlink() and (p / "manifest.json").is_file() for p in links)
    assert "eval-peg-flow-craft-s0--nominal" in names
    again = craft("run", "r.toml", "--no-links")  # all hits; the links stay as they were
    assert again.exit_code == 0 and sorted(p.name for p in Path("runs/tiny").iterdir()) == names
    listed = craft("cache", "ls").stdout
    assert "settings (not the default)" in listed and "steps=5" in listed
    assert "convert/" in listed  # a training names the dataset it was built from


def test_busy_seconds_is_the_length_of_the_union_of_the_intervals() -> None:
    from craft_cli.cache.files import busy_seconds

    assert busy_seconds([]) == 0
    assert busy_seconds([(0, 10), (5, 12), (20, 21), (20.5, 20.7)]) == 13
    assert busy_seconds([(3, 4), (0, 10)]) == 10


def test_eval_takes_the_task_from_the_checkpoints_own_record(tmp_path: Path) -> None:
    """A policy trained on an imported dataset names its task in its config.json (the
    dataset's env_args), with no collect upstream: eval needs no --task."""
    from craft_cli.cache.store import Cache
    from craft_cli.commands.stages import _trained_task

    artifact = tmp_path / "train" / "abc"
    artifact.mkdir(parents=True)
    (artifact / "manifest.json").write_text(json.dumps({"stage": "train", "config": {},
                                                         "inputs": {}}))
    (artifact / "config.json").write_text(json.dumps({"meta": {"task": "peg"}}))
    assert _trained_task(Cache(tmp_path), artifact) == "peg"


def test_an_artifact_named_by_a_runs_link_resolves_to_its_place_in_the_cache(calls: Calls) -> None:
    Path("r.toml").write_text(RECIPE)
    assert craft("run", "r.toml").exit_code == 0
    link = Path("runs/tiny/train-peg-flow-base-s0")
    evaluated = craft("eval", str(link), "--trials", "2", "--json")
    assert evaluated.exit_code == 0, evaluated.output
    manifest = json.loads((Path(json.loads(evaluated.stdout)["artifact"]) / "manifest.json")
                          .read_text())
    assert manifest["inputs"]["checkpoint"]["path"] == f"train/{link.resolve().name}"
