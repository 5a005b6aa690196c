"""``[train] workers = N``: trainings run N at once, each in a process of its own on one thread,
through the same cache; everything else runs alone and in plan order."""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path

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
variants = ["base", "craft"]
seeds = [0, 1]
steps = {steps}
workers = {workers}
[eval]
trials = 1
"""


def fake_train(config, inputs, out_dir: Path, progress=None, **runtime) -> Path:
    """Records when and where it ran; with workers, first waits (up to 60 s) until a second
    training has started too, so a batch that ran one after the other shows as waited_out.
    Fails for craft seed 1 when steps = 13."""
    start = time.time()
    if progress:
        progress(0, 1, "training")
    waited_out = False
    if runtime.get("threads") == 1:
        markers = out_dir.parents[1] / "started"
        markers.mkdir(exist_ok=True)
        (markers / f"{config.variant}{config.seed}").touch()
        while len(list(markers.iterdir())) < 2 and not waited_out:
            time.sleep(0.05)
            waited_out = time.time() - start > 60
    time.sleep(0.2)
    if config.steps == 13 and config.variant == "craft" and config.seed == 1:
        raise BadInput(f"bad data for {config.variant} seed {config.seed}")
    (out_dir / "ran.json").write_text(json.dumps(
        {"pid": os.getpid(), "start": start, "end": time.time(), "runtime": runtime,
         "waited_out": waited_out}))
    return out_dir


def lingering_train(config, inputs, out_dir: Path, progress=None, **runtime) -> Path:
    """Writes its pid, then keeps appending to a heartbeat file for 60 s."""
    (out_dir / f"worker-{os.getpid()}").write_text("")
    with open(out_dir / "beat", "a") as beat:
        for _ in range(3000):
            beat.write("x")
            beat.flush()
            time.sleep(0.02)
    return out_dir


def lingering_loader(name: str) -> Stage:
    return fake_stage(name, lingering_train if name == "train" else fake_other)


def fake_other(config, inputs, out_dir: Path, progress=None, **runtime) -> Path:
    (out_dir / "ran.json").write_text(json.dumps({"pid": os.getpid(), "start": time.time(),
                                                  "end": time.time(), "runtime": runtime}))
    return out_dir


def loader(name: str) -> Stage:
    return fake_stage(name, fake_train if name == "train" else fake_other)


def plan(workers: int, steps: int = 5) -> plans.Plan:
    recipe = parse_recipe(RECIPE.format(workers=workers, steps=steps), "w.toml")
    return planning.plan_recipe(recipe, loader, None)


def ran(outcome) -> dict:
    return json.loads((outcome.path / "ran.json").read_text())


class Heard(pipeline.Reporter):
    def __init__(self):
        self.events: list[tuple[str, str]] = []

    def progress(self, step):
        return lambda done, total, description="": self.events.append(("progress", step.id))

    def done(self, step, outcome):
        self.events.append(("done", step.id))


def test_trainings_run_two_at_once_on_one_thread_each(tmp_path: Path) -> None:
    p = plan(workers=2)
    heard = Heard()
    outcomes = pipeline.execute(p, Cache(tmp_path / "cache"), heard)
    assert [o.stage for o in outcomes] == [s.stage for s in p.steps]  # plan order
    trains = [ran(o) for o in outcomes if o.stage == "train"]
    assert len(trains) == 4 and all(t["runtime"] == {"threads": 1} for t in trains)
    assert os.getpid() not in {t["pid"] for t in trains}  # in worker processes
    assert not any(t["waited_out"] for t in trains)
    first, second = trains[0], trains[1]  # the first batch: overlapping in time
    assert first["start"] < second["end"] and second["start"] < first["end"]
    for step, outcome in zip(p.steps, outcomes):  # an eval starts after its training ended
        if step.stage == "eval":
            train = next(o for s, o in zip(p.steps, outcomes) if s.id == step.inputs["checkpoint"])
            assert ran(outcome)["start"] >= ran(train)["end"]
            assert ran(outcome)["pid"] == os.getpid()
    assert sorted(e for e in heard.events if e[0] == "done") == sorted(
        ("done", s.id) for s in p.steps)  # every step reported done once
    assert {sid for kind, sid in heard.events if kind == "progress"} >= {
        s.id for s in p.steps if s.stage == "train"}  # the workers' progress reaches the parent
    again = pipeline.execute(p, Cache(tmp_path / "cache"))  # the report cached: nothing else
    assert [(o.hit, o.path) for o in again] == [(True, outcomes[-1].path)]


def test_one_worker_runs_every_step_in_this_process_with_its_default_threads(
        tmp_path: Path) -> None:
    outcomes = pipeline.execute(plan(workers=1), Cache(tmp_path / "cache"))
    trains = [ran(o) for o in outcomes if o.stage == "train"]
    assert {t["pid"] for t in trains} == {os.getpid()}
    assert all(t["runtime"] == {} for t in trains)
    ends = [(t["start"], t["end"]) for t in trains]
    assert all(a[1] <= b[0] for a, b in itertools.pairwise(ends))  # one after another


def test_workers_leave_the_keys_unchanged() -> None:
    assert [s.key for s in plan(workers=1).steps] == [s.key for s in plan(workers=3).steps]


def test_a_failing_training_is_raised_after_its_batch_mate_is_cached(tmp_path: Path) -> None:
    p = plan(workers=2, steps=13)
    cache = Cache(tmp_path / "cache")
    with pytest.raises(BadInput, match="bad data for craft seed 1"):
        pipeline.execute(p, cache)
    trains = [s for s in p.steps if s.stage == "train"]
    built = [s.config.variant + str(s.config.seed) for s in trains
             if cache.lookup("train", s.key) is not None]
    assert built == ["base0", "base1", "craft0"]  # the batch mate of the failure finished


def test_workers_must_be_positive() -> None:
    with pytest.raises(BadInput, match="workers"):
        parse_recipe(RECIPE.format(workers=0, steps=5), "w.toml")


def test_training_workers_die_when_craft_run_is_killed(tmp_path: Path) -> None:
    import subprocess
    import sys

    import faults_support as fs

    script = ("import sys\n"
              "from pathlib import Path\n"
              "import test_train_workers as t\n"
              "from craft_cli import pipeline, planning\n"
              "from craft_cli.cache.store import Cache\n"
              "from craft_cli.recipe import parse_recipe\n"
              "recipe = parse_recipe(t.RECIPE.format(workers=2, steps=5), 'w.toml')\n"
              "plan = planning.plan_recipe(recipe, t.lingering_loader, None)\n"
              f"pipeline.execute(plan, Cache({str(tmp_path / 'cache')!r}))\n")
    parent = subprocess.Popen([sys.executable, "-c", script], env=fs.env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    work = tmp_path / "cache" / ".work"
    workers: list[int] = []

    def two_workers() -> bool:
        workers[:] = [int(p.name.split("-")[1]) for p in work.glob("train-*/worker-*")]
        return len(workers) == 2

    try:
        fs.wait_for(two_workers, 120, "two trainings at once")
    finally:
        if len(workers) < 2:
            parent.kill()
    fs.kill_and_check_workers(parent, workers, work)
