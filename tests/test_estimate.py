"""craft_cli.estimate: the steps a run would build costed at the rates of the cached steps
like them (per training step, trial, episode), the finest kind first; a kind none of whose
like is cached left uncosted and counted apart."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from craft_cli.estimate import estimate, kinds, work
from craft_cli.pipeline import StepStatus
from craft_cli.plans import Step


def step(sid: str, stage: str, inputs: dict | None = None, **config) -> Step:
    return Step(sid, stage, SimpleNamespace(**config), inputs or {})


def built(s: Step, wall_s: float, cpu_s: float | None = None) -> StepStatus:
    return StepStatus(s, True, Path("/c"), "", wall_s, (0.0, wall_s), cpu_s=cpu_s)


def missing(s: Step) -> StepStatus:
    return StepStatus(s, False, Path("/c"), "not built")


def plan() -> dict[str, Step]:
    collect = {t: step(f"collect {t}", "collect", task=t, episodes=50)
               for t in ("shaft", "usb")}
    convert = {t: step(f"convert {t}", "convert", {"raw": f"collect {t}"}, task=None)
               for t in collect}

    def train(task: str, policy: str, variant: str, seed: int, steps: int,
              encoder: str = "frozen") -> Step:
        return step(f"train {task} {policy}/{variant} seed {seed}", "train",
                    {"dataset": f"convert {task}", "base": f"pretrain {policy}"},
                    policy=policy, variant=variant, encoder=encoder, steps=steps)

    # a base pretrained on every task's corpus (its inputs first: it names no one task)
    pretrain = [step(f"pretrain {p}", "pretrain", {"datasets": ["convert usb", "convert shaft"]},
                     policy=p, variant="base", encoder="train", steps=100) for p in ("flow", "act")]
    steps = [*collect.values(), *convert.values(), *pretrain,
             train("shaft", "flow", "base", 0, 1000), train("shaft", "flow", "base", 1, 1000),
             train("shaft", "flow", "base", 2, 1000), train("shaft", "flow", "craft", 0, 2000),
             train("usb", "flow", "base", 0, 3000), train("shaft", "act", "factr", 0, 1000,
                                                           "train")]
    steps += [step(f"eval {t}", "eval", {"checkpoint": f"train {t} flow/base seed 0"}, task=t,
                   trials=n) for t, n in (("shaft", 20), ("usb", 10))]
    return {s.id: s for s in steps}


def test_work_and_kinds_come_from_the_configs() -> None:
    by_id = plan()
    assert work(by_id["train shaft flow/craft seed 0"]) == 2000
    assert work(by_id["eval usb"]) == 10 and work(by_id["collect usb"]) == 50
    assert work(by_id["convert usb"]) == 1
    assert kinds(by_id["pretrain flow"], by_id)[0] == ("pretrain", "", "flow", "train", "")
    assert kinds(by_id["convert usb"], by_id) == [("convert", "usb"), ("convert",)]
    assert kinds(by_id["train usb flow/base seed 0"], by_id) == [
        ("train", "usb", "flow", "frozen", ""), ("train", "flow", "frozen", "")]
    assert kinds(by_id["train shaft act/factr seed 0"], by_id)[-1] == ("train", "act", "train",
                                                                      "blurred")
    assert kinds(by_id["eval usb"], by_id) == [("eval", "usb", "flow"), ("eval", "usb")]


def test_a_step_is_costed_at_the_median_rate_of_its_finest_kind_cached() -> None:
    by_id = plan()
    s = by_id
    statuses = [
        built(s["train shaft flow/base seed 0"], 500.0, cpu_s=100.0),  # 0.1 s a step (CPU)
        built(s["train shaft flow/base seed 1"], 300.0),  # no CPU time kept: 0.3 (its wall)
        built(s["train shaft flow/base seed 2"], 900.0, cpu_s=200.0),  # 0.2
        missing(s["train shaft flow/craft seed 0"]),  # the task's rate: 0.2 x 2000
        missing(s["train usb flow/base seed 0"]),  # no usb training: any task's, 0.2 x 3000
        missing(s["train shaft act/factr seed 0"]),  # its encoder learns: nothing alike
        built(s["eval shaft"], 30.0, cpu_s=20.0),  # 1 s a trial
        missing(s["eval usb"]),  # no usb evaluation: nothing alike
        built(s["collect shaft"], 100.0),  # not a miss: not costed
    ]
    left = estimate(statuses)
    assert left.per_step == {"train shaft flow/craft seed 0": pytest.approx(400.0),
                             "train usb flow/base seed 0": pytest.approx(600.0)}
    assert left.cpu_s == {"train": pytest.approx(1000.0)} and left.steps == {"train": 2}
    assert left.unknown == {"train": ["train shaft act/factr seed 0"], "eval": ["eval usb"]}
    assert left.as_json()["cpu_s"] == 1000.0


def test_estimate_check_holds_out_the_last_builds_and_costs_them_from_the_others() -> None:
    """tools/estimate_check.py: the latest builds taken as not built, their estimate against
    the CPU time they took."""
    from tools_support import load_tool

    s = plan()
    statuses = [StepStatus(s[f"train shaft flow/base seed {i}"], True, Path("/c"), "",
                           100.0, (float(i), 100.0 + i), cpu_s=cpu)
                for i, cpu in enumerate((100.0, 200.0, 300.0))]
    statuses.append(StepStatus(s["eval shaft"], True, Path("/c"), "", 9.0, (5.0, 14.0),
                               cpu_s=8.0))
    since, per_stage, missing = load_tool("estimate_check").check(statuses, last=2)
    # held out: seed 2's training (costed at the median of seeds 0 and 1: 150 s) and the eval,
    # which nothing else is like
    assert since == 2.0 and missing == 1
    assert per_stage == {"train": (1, pytest.approx(150.0), 300.0)}
