"""A recipe's plan: the stages its steps run, the steps themselves, and the parts of it a run
picks.

:func:`craft_cli.planning.plan_recipe` builds a :class:`Plan` from a recipe (through
:func:`load_stage`, the registry ``stages.registry.STAGES``; tests pass their own loader);
:func:`select` keeps what ``--only`` names and what it needs upstream, :func:`with_workers`
gives ``--workers``' counts, :func:`targets` says what a run is for. Executing a plan through
the cache is :mod:`craft_cli.pipeline`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from stages.common.errors import BadInput
from stages.common.stage import Stage
from stages.registry import get_stage

StageLoader = Callable[[str], Stage]


def load_stage(name: str) -> Stage:
    """The stage ``name`` of the registry (``stages.registry.STAGES``); UnknownName lists them."""
    return get_stage(name)


def load_tasks() -> Mapping[str, Any]:
    """The task registry ``stages.tasks.TASKS`` (imported here: the tasks import MuJoCo)."""
    from stages.tasks import TASKS

    return TASKS


def config_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls)) if dataclasses.is_dataclass(cls) else ()


def make_config(impl: Stage, values: Mapping[str, Any], options: Mapping[str, Any] | None = None,
                where: str = "") -> Any:
    """Build ``impl.config_cls`` from ``values`` (None = the config's default) and ``options``.

    ``options`` are the recipe's free-form ``[<stage>.options]``; an unknown one or one that
    repeats a main key is BadInput naming the field and listing the config's fields. A BadInput
    from the config's own validation is prefixed with ``where`` (e.g. "recipe q.toml: [train]").
    """
    options = dict(options or {})
    prefix = f"{where}: " if where else ""
    allowed = config_fields(impl.config_cls)
    kwargs = {k: v for k, v in values.items() if v is not None}
    if allowed:
        for name in list(kwargs) + list(options):
            if name not in allowed:
                raise BadInput(f"{prefix}{impl.config_cls.__name__} has no field {name!r}; "
                               f"fields: {', '.join(allowed)}")
    for name in options:
        if name in kwargs:
            raise BadInput(f"{prefix}option {name!r} is a main key of the table; set it there")
    try:
        return impl.config_cls(**kwargs, **options)
    except BadInput as exc:
        raise BadInput(f"{prefix}{exc}") from None
    except TypeError as exc:
        raise BadInput(f"{prefix}bad value for {impl.config_cls.__name__}: {exc}") from None


def default_trials(tasks: Mapping[str, Any] | None, task: str, variant: str) -> int | None:
    """The task registry's trial count for ``variant`` of ``task`` (None when unknown)."""
    if tasks is None or task not in tasks:
        return None
    trials = getattr(tasks[task], "trials", None)
    return trials.get(variant) if isinstance(trials, Mapping) else None


@dataclass
class Step:
    """One stage run of a plan; ``inputs`` name the ids of upstream steps."""

    id: str
    stage: str
    config: Any
    inputs: dict[str, str | list[str]] = field(default_factory=dict)
    runtime: dict[str, Any] = field(default_factory=dict)
    key: str = ""
    material: dict[str, Any] = field(default_factory=dict)
    part: str = ""  # in a suite: the recipe it was planned for (the first, if shared)


class Planned(Protocol):
    """What a plan was made from: a recipe (``craft_cli.recipe.Recipe``) or a suite of them
    (``craft_cli.recipe_suite.Suite``)."""

    @property
    def source(self) -> str: ...

    @property
    def name(self) -> str: ...


@dataclass
class Plan:
    recipe: Planned
    steps: list[Step]
    impls: dict[str, Stage]
    skipped: list[str] = field(default_factory=list)  # what the recipe asks for but cannot run
    workers: dict[str, int] = field(default_factory=dict)  # stage -> its steps run at once
    targets: list[str] | None = None  # the steps asked for (select's); None: those none reads

    def step(self, step_id: str) -> Step:
        return next(s for s in self.steps if s.id == step_id)

    @property
    def final(self) -> Step:
        return self.steps[-1]


def select(plan: Plan, patterns: list[str]) -> Plan:
    """The part of ``plan`` that builds the steps ``patterns`` name (each a shell glob over
    step ids, or a part of one: ``diffusion``, ``eval *@ nominal``), with every step they
    need upstream, in plan order; the report runs only where a pattern names it.
    Raises ``BadInput`` for a pattern that names no step, listing the plan's steps."""
    import fnmatch

    def named(step: Step, pattern: str) -> bool:
        return pattern in step.id or fnmatch.fnmatchcase(step.id, pattern)

    wanted: set[str] = set()
    for pattern in patterns:
        hits = [s.id for s in plan.steps if named(s, pattern)]
        if not hits:
            listed = ", ".join(repr(s.id) for s in plan.steps[:8])
            more = f" and {len(plan.steps) - 8} more" if len(plan.steps) > 8 else ""
            raise BadInput(f"--only {pattern!r} names no step of {plan.recipe.source}; its "
                           f"steps: {listed}{more} (craft run --dry-run lists them all)")
        wanted.update(hits)
    asked = set(wanted)
    by_id = {s.id: s for s in plan.steps}
    todo = list(wanted)
    while todo:
        for upstream in input_ids(by_id[todo.pop()]):
            if upstream not in wanted:
                wanted.add(upstream)
                todo.append(upstream)
    return dataclasses.replace(plan, steps=[s for s in plan.steps if s.id in wanted],
                               targets=[s.id for s in plan.steps if s.id in asked])


PARALLEL = ("collect", "eval")  # the stages whose outcomes do not depend on their workers


def with_workers(plan: Plan, workers: Mapping[str, int]) -> Plan:
    """``plan`` with the worker counts of ``workers`` (stage -> N; ``"*"``: every stage in
    :data:`PARALLEL`) in place of its recipe's: collect's episodes and eval's trials over N
    processes. Runtime only, and the same artifacts: a trial's or an episode's outcome is the
    same however many workers run them (tests/test_backends.py). Not trainings: the recipe's
    ``[train] workers`` also gives each training one torch thread, and a training's thread
    count changes how its sums round. BadInput for another stage or a count out of 1..256."""
    counts = {stage: n for stage, n in workers.items() if stage != "*"}
    for stage in PARALLEL if "*" in workers else ():
        counts.setdefault(stage, workers["*"])
    unknown = sorted(set(counts) - set(PARALLEL))
    if unknown:
        why = (": a training's thread count changes its rounding, so it stays the recipe's "
               "([train] workers)" if unknown[0] == "train" else "")
        raise BadInput(f"--workers {unknown[0]}=...: {unknown[0]!r} takes no worker count here"
                       f"{why}; the stages that do: {', '.join(PARALLEL)}")
    bad = {stage: n for stage, n in counts.items() if not 1 <= n <= 256}
    if bad:
        stage, n = next(iter(bad.items()))
        raise BadInput(f"--workers {stage}={n}: a worker count is 1 to 256")
    steps = [dataclasses.replace(s, runtime={**s.runtime, "workers": counts[s.stage]})
             if s.stage in counts else s for s in plan.steps]
    return dataclasses.replace(plan, steps=steps)


def input_ids(step: Step) -> list[str]:
    return [i for v in step.inputs.values() for i in ([v] if isinstance(v, str) else v)]


def targets(plan: Plan) -> list[str]:
    """The steps a run of ``plan`` is for: those ``--only`` named, else every step no other
    step of the plan reads (the report, for a whole recipe)."""
    if plan.targets is not None:
        return list(plan.targets)
    read = {i for s in plan.steps for i in input_ids(s)}
    return [s.id for s in plan.steps if s.id not in read]
