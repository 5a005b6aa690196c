"""``craft run --jobs N`` (``pipeline.execute_jobs``): up to N steps build at once, each in a
worker process, a step once what it reads is built, each with the runtime the plan gives it
(the artifacts of a run one step at a time); a failure lets the steps already building finish
and starts nothing after it."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from faults_support import fake_stage

from craft_cli import pipeline, planning, plans
from craft_cli.cache.store import Cache
from craft_cli.recipe import parse_recipe
from stages.common.errors import BadInput
from stages.common.stage import Stage

RECIPE = """
[collect]
task = "shaft_in_hole"
episodes = 2
[train]
variants = ["base", "craft", "force"]
steps = {steps}
[eval]
trials = 1
"""


def fake(config, inputs, out_dir: Path, progress=None, **runtime) -> Path:
    """Records when, where and with which runtime it ran; the craft training takes 1.2 s, the
    others 0.6 s, anything else 0.3 s; the craft training fails when steps = 13."""
    start = time.time()
    if progress:
        progress(0, 1, "working")
    variant = getattr(config, "variant", None)
    time.sleep(0.3 if variant is None else 1.2 if variant == "craft" else 0.6)
    if getattr(config, "steps", 0) == 13 and getattr(config, "variant", "") == "craft":
        raise BadInput("bad data for craft")
    (out_dir / "ran.json").write_text(json.dumps(
        {"pid": os.getpid(), "start": start, "end": time.time(), "runtime": runtime,
         "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}))
    return out_dir


def loader(name: str) -> Stage:
    return fake_stage(name, fake)


def plan(steps: int = 5) -> plans.Plan:
    return planning.plan_recipe(parse_recipe(RECIPE.format(steps=steps), "j.toml"), loader, None)


def ran(path: Path) -> dict:
    return json.loads((path / "ran.json").read_text())


def test_steps_build_side_by_side_once_what_they_read_is_built(tmp_path: Path) -> None:
    p = plan()
    outcomes = pipeline.execute(p, Cache(tmp_path / "cache"), jobs=2)
    assert [o.key for o in outcomes] == [s.key for s in p.steps]  # every step, plan order
    runs = {s.id: ran(o.path) for s, o in zip(p.steps, outcomes)}
    assert os.getpid() not in {r["pid"] for r in runs.values()}  # each in a worker
    by_id = {s.id: s for s in p.steps}
    for sid, r in runs.items():  # a step starts after what it reads has been built
        for ref in plans.input_ids(by_id[sid]):
            assert r["start"] >= runs[ref]["end"]
    edges = sorted([(r["start"], 1) for r in runs.values()] + [(r["end"], -1)
                                                                 for r in runs.values()])
    at_once, most = 0, 0
    for _, change in edges:
        at_once += change
        most = max(most, at_once)
    assert most == 2  # side by side, never more than --jobs
    for step in p.steps:  # the runtime the plan gives: the artifacts a run in order makes
        assert runs[step.id]["runtime"] == step.runtime
    base_eval = runs["eval shaft_in_hole flow/base seed 0 @ nominal"]
    craft = runs["train shaft_in_hole flow/craft seed 0"]  # base's evaluation beside it
    assert base_eval["start"] < craft["end"] and craft["start"] < base_eval["end"]
    again = pipeline.execute(p, Cache(tmp_path / "cache"), jobs=2)  # cached: nothing runs
    assert [(o.hit, o.path) for o in again] == [(True, outcomes[-1].path)]


def test_a_failing_step_lets_the_others_finish_and_starts_nothing_after_it(
        tmp_path: Path) -> None:
    p = plan(steps=13)
    cache = Cache(tmp_path / "cache")
    with pytest.raises(BadInput, match="bad data for craft"):
        pipeline.execute(p, cache, jobs=2)
    built = {s.id for s in p.steps if cache.lookup(s.stage, s.key) is not None}
    assert "train shaft_in_hole flow/base seed 0" in built  # beside the failure: finished
    assert not any(sid.startswith("train") and "craft" in sid for sid in built)
    assert "report j" not in built and not any("force" in sid and sid.startswith("eval")
                                               for sid in built)



class CountingCache(Cache):
    """A cache that counts its lookups per key."""

    def __init__(self, root: Path):
        super().__init__(root)
        self.lookups: dict[str, int] = {}

    def lookup(self, stage: str, key: str):
        self.lookups[key] = self.lookups.get(key, 0) + 1
        return super().lookup(stage, key)


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_status_and_a_cached_run_look_each_step_up_once(tmp_path: Path, jobs: int) -> None:
    p = plan()
    pipeline.execute(p, Cache(tmp_path / "cache"), jobs=jobs)
    cache = CountingCache(tmp_path / "cache")
    assert all(s.hit for s in pipeline.status(p, cache))
    assert sorted(cache.lookups) == sorted(s.key for s in p.steps)
    assert set(cache.lookups.values()) == {1}
    cache.lookups.clear()
    outcomes = pipeline.execute(p, cache, jobs=jobs)
    assert [o.key for o in outcomes] == [p.final.key] and outcomes[0].hit
    assert cache.lookups == {p.final.key: 1}  # the report is cached: nothing else is asked


@pytest.mark.parametrize("user", [None, "ACTIVE"])
def test_job_processes_wait_passively_unless_the_user_says(tmp_path: Path, monkeypatch,
                                                           user: str | None) -> None:
    """Steps side by side share the cores: their OpenMP threads sleep while they wait
    (benchmarks/train_workers.py), unless the environment already names a policy; the
    parent's environment is left as it was."""
    if user is None:
        monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    else:
        monkeypatch.setenv("OMP_WAIT_POLICY", user)
    p = plan()
    outcomes = pipeline.execute(p, Cache(tmp_path / "cache"), jobs=2)
    assert {ran(o.path)["omp_wait_policy"] for o in outcomes} == {user or "PASSIVE"}
    assert os.environ.get("OMP_WAIT_POLICY") == user


class Tally(pipeline.Reporter):
    def __init__(self):
        self.builds: list[int] = []
        self.hits: list[bool] = []

    def planned(self, builds: int) -> None:
        self.builds.append(builds)

    def done(self, step, outcome) -> None:
        self.hits.append(outcome.hit)


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_run_says_how_many_steps_it_builds_before_the_first(tmp_path: Path, jobs: int) -> None:
    p = plan()
    first = plans.select(p, ["train shaft_in_hole flow/base seed 0"])
    pipeline.execute(first, Cache(tmp_path / "cache"))
    assert len(first.steps) == 3  # collect, convert, base's training: cached
    heard = Tally()
    pipeline.execute(p, Cache(tmp_path / "cache"), heard, jobs=jobs)
    assert heard.builds == [len(p.steps) - 3]
    assert heard.hits.count(False) == heard.builds[0]
    again = Tally()
    pipeline.execute(p, Cache(tmp_path / "cache"), again, jobs=jobs)
    assert again.builds == [0] and again.hits == [True]


def test_a_built_steps_line_says_how_far_the_run_is(capsys) -> None:
    from craft_cli.cache.store import Outcome
    from craft_cli.console import StageConsole

    with StageConsole() as ui:
        ui.progress("train x")
        ui.finished("train x", Outcome(Path("/c/train/ab"), "ab" * 32, False, "train"), "3 of 12")
        ui.finished("eval y", Outcome(Path("/c/eval/cd"), "cd" * 32, True, "eval"))
    err = capsys.readouterr().err
    assert "  built   train x  [train/abababababababab] in " in err and err.count("(3 of 12)") == 1
    assert "  cached  eval y  [eval/cdcdcdcdcdcdcdcd]" in err


def test_a_built_steps_line_says_what_is_left_at_the_cached_stages_rates() -> None:
    """`craft run`'s reporter: after each build, the estimated CPU time of the steps still to
    build (craft_cli.estimate), and how many it could not cost; none left, no estimate."""
    from craft_cli.cache.store import Outcome
    from craft_cli.commands.run import _ConsoleReporter
    from craft_cli.estimate import Estimate

    lines: list[tuple[str, str]] = []
    ui = SimpleNamespace(finished=lambda sid, outcome, tally="": lines.append((sid, tally)))
    left = Estimate(per_step={"train a": 3600.0, "train b": 1800.0},
                    unknown={"eval c": ["eval c"]})
    reporter = _ConsoleReporter(ui, lambda: left)
    reporter.planned(3)

    def built(sid: str) -> None:
        reporter.done(SimpleNamespace(id=sid), Outcome(Path("/c"), "k", False, "train"))

    built("train a")
    built("eval c")
    built("train b")
    assert lines == [("train a", "1 of 3, ~30 min 00 s of CPU left + 1 uncosted"),
                     ("eval c", "2 of 3, ~30 min 00 s of CPU left"),
                     ("train b", "3 of 3")]


def test_status_without_reasons_has_the_same_hits_and_costs(tmp_path: Path) -> None:
    """`craft run` asks the cache for its hits' costs only (the estimate's rates), not why
    each miss misses: the same statuses, no reasons."""
    p = plan()
    pipeline.execute(plans.select(p, ["train shaft_in_hole flow/base seed 0"]),
                     Cache(tmp_path / "cache"))
    full = pipeline.status(p, Cache(tmp_path / "cache"))
    quick = pipeline.status(p, Cache(tmp_path / "cache"), why=False)
    assert [(s.hit, s.runs, s.wall_s, s.cpu_s) for s in quick] == [
        (s.hit, s.runs, s.wall_s, s.cpu_s) for s in full]
    assert any(s.reason for s in full) and not any(s.reason for s in quick)


def test_a_run_with_nothing_to_build_asks_for_no_estimate() -> None:
    """A cached re-run looks up its report alone: the reporter's estimate (which reads every
    cached step's manifest) is asked for only when the run builds."""
    from craft_cli.commands.run import _ConsoleReporter
    from craft_cli.estimate import Estimate

    asked: list[int] = []

    def left() -> Estimate:
        asked.append(1)
        return Estimate()

    reporter = _ConsoleReporter(SimpleNamespace(), left)
    reporter.planned(0)
    assert asked == []
    reporter.planned(2)
    assert asked == [1]
