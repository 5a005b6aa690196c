"""What the steps a run would build will cost, from what the cache says its like cost.

Each step has an amount of work (a training's or a pretraining's steps, an evaluation's
trials, a collection's episodes; one for the other stages) and a kind, from the finest to the
coarsest (a training: its task, backbone, whether its encoder learns and whether it blurs its
images; then the same without the task; an evaluation: its task and backbone, then its task,
an evaluation's cost being mostly its task's simulation; another stage: its task, then any).
A step to build is costed at the median CPU seconds per unit of work of the cached steps of
its finest kind that has any (their manifests' ``cpu_s``; the build time where a stage was
built before CPU time was kept), times its own amount. A step of a kind none of whose like is
cached is not costed, and counted apart.

CPU time is what the stages compute: on C cores, a run with ``--jobs`` >= C that keeps them
busy takes about CPU / C of wall time. The figure is an estimate from the rates of the cached
stages (a training beside another one on two cores runs at about its CPU time), not a
measurement.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from craft_cli.pipeline import StepStatus
from craft_cli.plans import Step, input_ids

Kind = tuple[str, ...]


def _task(step: Step, by_id: dict[str, Step]) -> str:
    """The task a step works on: its own config's, else the first upstream step's that names
    one (a training's dataset comes from a collection of a task); "" for none (a pretraining
    reads every task's corpus)."""
    todo = [step]
    while todo:
        s = todo.pop(0)
        task = getattr(s.config, "task", None)
        if task:
            return str(task)
        if s.stage != "pretrain":  # a base (a fine-tune's too) reads every task's corpus
            todo += [by_id[i] for i in input_ids(s) if i in by_id]
    return ""


WORK = ("steps", "trials", "episodes")  # a config's count of what it does, where it has one


def work(step: Step) -> float:
    """The step's amount of work: its config's training steps, trials or episodes (the first
    of :data:`WORK` it has); 1 for a stage whose config counts none."""
    for name in WORK:
        if hasattr(step.config, name):
            return float(max(int(getattr(step.config, name) or 0), 1))
    return 1.0


def _blurs(config: Any) -> bool:
    """Whether a training's variant blurs the images its encoder learns from (FACTR's)."""
    from stages.policy.variants import VARIANTS

    variant = VARIANTS.get(str(getattr(config, "variant", "")))
    return bool(variant and variant.blur)


def kinds(step: Step, by_id: dict[str, Step]) -> list[Kind]:
    """The step's kinds, finest first."""
    c, stage = step.config, step.stage
    policy = str(getattr(c, "policy", ""))
    if stage in ("train", "pretrain"):
        how = (policy, str(getattr(c, "encoder", "")), "blurred" if _blurs(c) else "")
        return [(stage, _task(step, by_id), *how), (stage, *how)]
    if stage == "eval":
        checkpoint = by_id.get(str(step.inputs.get("checkpoint", "")))
        policy = str(getattr(checkpoint.config, "policy", "")) if checkpoint else ""
        task = _task(step, by_id)
        return [(stage, task, policy), (stage, task)]
    return [(stage, _task(step, by_id)), (stage,)]


@dataclass
class Estimate:
    """The CPU seconds of the steps a run builds, per stage; ``unknown``: per stage, the ids of
    those no cached step is like."""

    cpu_s: dict[str, float] = field(default_factory=dict)
    steps: dict[str, int] = field(default_factory=dict)  # stage -> the steps costed
    unknown: dict[str, list[str]] = field(default_factory=dict)
    per_step: dict[str, float] = field(default_factory=dict)  # id -> its estimate

    @property
    def total_s(self) -> float:
        return sum(self.cpu_s.values())

    @property
    def uncosted(self) -> set[str]:
        """The ids of the steps to build that nothing cached is like."""
        return {i for ids in self.unknown.values() for i in ids}

    def as_json(self) -> dict[str, Any]:
        return {"cpu_s": round(self.total_s, 1),
                "by_stage": {k: round(v, 1) for k, v in self.cpu_s.items()},
                "costed": self.steps, "unknown": self.unknown}


def estimate(statuses: Sequence[StepStatus]) -> Estimate:
    """The cost of the steps of ``statuses`` (a plan's, :func:`craft_cli.pipeline.status`) a
    run builds, from those the cache holds or keeps the records of (a bundle's)."""
    by_id = {st.step.id: st.step for st in statuses}
    kind = {st.step.id: kinds(st.step, by_id) for st in statuses}
    rates: dict[Kind, list[float]] = {}
    for st in statuses:
        seconds = st.cpu_s if st.cpu_s is not None else st.wall_s
        if seconds is None:
            continue
        for k in kind[st.step.id]:
            rates.setdefault(k, []).append(seconds / work(st.step))
    out = Estimate()
    for st in statuses:
        if not st.runs:
            continue
        rate = next((statistics.median(rates[k]) for k in kind[st.step.id] if k in rates), None)
        if rate is None:
            out.unknown.setdefault(st.step.stage, []).append(st.step.id)
            continue
        seconds = rate * work(st.step)
        out.per_step[st.step.id] = seconds
        out.cpu_s[st.step.stage] = out.cpu_s.get(st.step.stage, 0.0) + seconds
        out.steps[st.step.stage] = out.steps.get(st.step.stage, 0) + 1
    return out
