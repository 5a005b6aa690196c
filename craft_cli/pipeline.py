"""``craft run``: the stages a recipe runs, and a plan of them executed through the cache.

The stages come from the registry (``stages.registry.STAGES``, through :func:`load_stage`;
tests pass their own loader), a plan's steps (:class:`Step`, :class:`Plan`, built from a recipe by
:func:`craft_cli.planning.plan_recipe`), their cache status and their execution
(:func:`execute`: in plan order, trainings side by side with ``[train] workers``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from craft_cli.cache import resume as resume_mod
from craft_cli.cache.files import build_time, cpu_time, read_manifest
from craft_cli.cache.store import Cache, Outcome
from stages.common.errors import BadInput, StageFailed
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


# --------------------------------------------------------------------------------------------
# the plan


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


@dataclass(frozen=True)
class StepStatus:
    step: Step
    hit: bool
    path: Path
    reason: str  # "" for a hit
    wall_s: float | None = None  # a hit's build time, from its manifest (None: not recorded)
    span: tuple[float, float] | None = None  # its build's start and end [POSIX s], likewise
    needed: bool = True  # False: a miss that a run skips, what it is built for being cached
    cpu_s: float | None = None  # its build's CPU time, likewise (None: built before it was kept)

    @property
    def runs(self) -> bool:
        """Whether a run of the plan builds this step."""
        return not self.hit and self.needed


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
        for upstream in _input_ids(by_id[todo.pop()]):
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


def _input_ids(step: Step) -> list[str]:
    return [i for v in step.inputs.values() for i in ([v] if isinstance(v, str) else v)]


def targets(plan: Plan) -> list[str]:
    """The steps a run of ``plan`` is for: those ``--only`` named, else every step no other
    step of the plan reads (the report, for a whole recipe)."""
    if plan.targets is not None:
        return list(plan.targets)
    read = {i for s in plan.steps for i in _input_ids(s)}
    return [s.id for s in plan.steps if s.id not in read]


class Found:
    """A run's view of the cache: each step's artifact (None: a miss), looked up the first
    time it is asked for and remembered, so a step is looked up once however often it is
    asked about."""

    def __init__(self, cache: Cache):
        self.cache = cache
        self._paths: dict[str, Path | None] = {}

    def __call__(self, step: Step) -> Path | None:
        if step.id not in self._paths:
            self._paths[step.id] = self.cache.lookup(step.stage, step.key)
        return self._paths[step.id]


def needed(plan: Plan, cache: Cache, found: Found | None = None) -> set[str]:
    """The steps a run of ``plan`` visits: its :func:`targets` and, upstream of every one the
    cache lacks, the inputs it is built from, and theirs where those are missing too. A step
    whose output is cached reads nothing, so nothing upstream is built for it (a cache that
    holds a run's evaluations, unpacked from a bundle, :mod:`craft_cli.cache.bundle`, without
    their datasets or policies, rebuilds neither). ``found``: the run's :class:`Found`."""
    found = found or Found(cache)
    by_id = {s.id: s for s in plan.steps}
    seen: set[str] = set()
    todo = targets(plan)
    while todo:
        step = by_id[todo.pop()]
        if step.id in seen:
            continue
        seen.add(step.id)
        if found(step) is None:
            todo += _input_ids(step)
    return seen


def status(plan: Plan, cache: Cache) -> list[StepStatus]:
    """Hit or miss (and why) of every step, and whether a run would build it (a miss that
    only cached steps read is skipped, :func:`needed`), without running anything."""
    out = []
    found = Found(cache)
    visit = needed(plan, cache, found)
    for step in plan.steps:
        path = found(step)
        if path is not None:
            manifest = read_manifest(path)
            out.append(StepStatus(step, True, path, "", *build_time(manifest),
                                  cpu_s=cpu_time(manifest)))
        elif step.id not in visit:
            path = cache.artifact_dir(step.stage, step.key)
            manifest = read_manifest(path)  # the logs a bundle kept say it
            out.append(StepStatus(step, False, path, "not needed: what reads it is cached",
                                  *build_time(manifest), needed=False,
                                  cpu_s=cpu_time(manifest)))
        else:
            note = functools.partial(resume_mod.work_note, plan.impls[step.stage],
                                     config=step.config)
            out.append(StepStatus(step, False, cache.artifact_dir(step.stage, step.key),
                                  cache.explain(step.stage, step.key, step.material, note)))
    return out


class Reporter:
    """What :func:`execute` tells the user; the CLI's console implements it."""

    def planned(self, builds: int) -> None:
        """Before the first step starts: how many steps the run builds (its misses)."""

    def progress(self, step: Step) -> Callable[[int, int, str], None] | None:
        return None

    def done(self, step: Step, outcome: Outcome) -> None:
        pass


def execute(plan: Plan, cache: Cache, reporter: Reporter | None = None,
            verify_inputs: bool = False, jobs: int = 1) -> list[Outcome]:
    """Run the steps of the plan a run needs (:func:`needed`: every step, unless some are
    cached with what they would be built for) through the cache, in order; their outcomes,
    in plan order, the last the report's (or the last step's).

    A train or pretrain step whose work dir exists (a killed run) resumes from its last
    checkpoint (:mod:`craft_cli.cache.resume`); ``verify_inputs`` re-hashes every input first.
    With ``plan.workers[stage]`` = N > 1, a step of that stage runs together with the next
    N − 1 steps of the same stage whose inputs are ready (cache misses only), each in a process
    of its own (:mod:`craft_cli.cache.workers`); every other step runs alone, in plan order.
    ``jobs`` > 1: :func:`execute_jobs` instead."""
    from craft_cli.cache.workers import StepPool

    if jobs > 1:
        return execute_jobs(plan, cache, jobs, reporter, verify_inputs)
    reporter = reporter or Reporter()
    found = Found(cache)
    visit = needed(plan, cache, found)
    reporter.planned(sum(found(s) is None for s in plan.steps if s.id in visit))
    done: dict[str, Outcome] = {}
    with StepPool(max(plan.workers.values(), default=1)) as pool:
        for i, step in enumerate(plan.steps):
            if step.id in done or step.id not in visit:
                continue
            if not _ready(step, done):  # cached, its upstream not visited: it reads nothing
                path = found(step)
                if path is None:
                    raise StageFailed(f"{step.id}: its inputs were never built")
                done[step.id] = Outcome(path, step.key, True, step.stage)
                reporter.done(step, done[step.id])
                continue
            n = plan.workers.get(step.stage, 1)
            batch = [step]
            if n > 1 and found(step) is None:
                batch += [s for s in plan.steps[i + 1:] if s.stage == step.stage
                          and s.id in visit and s.id not in done and _ready(s, done)
                          and found(s) is None][:n - 1]
            calls = [_call(plan, cache, s, done, verify_inputs) for s in batch]
            if len(batch) == 1:
                outcomes = [cache.run(*calls[0][0], progress=reporter.progress(step),
                                      **calls[0][1])]
            else:
                outcomes = pool.run(cache, batch, calls, reporter)
            for s, outcome in zip(batch, outcomes):
                if (mismatch := _key_mismatch(s, outcome)) is not None:
                    raise mismatch
                done[s.id] = outcome
                if len(batch) == 1:
                    reporter.done(s, outcome)
    return [done[s.id] for s in plan.steps if s.id in done]


def execute_jobs(plan: Plan, cache: Cache, jobs: int, reporter: Reporter | None = None,
                 verify_inputs: bool = False) -> list[Outcome]:
    """:func:`execute` with up to ``jobs`` steps building at once, each in a worker process of
    its own (:mod:`craft_cli.cache.workers`), like ``make -j``: a step starts once the steps it
    reads are built, the first in plan order among those ready, so a finished training's
    evaluations run beside the next training. The cached steps a run visits are taken first.
    Each step runs with the runtime the plan gives it, so the artifacts are :func:`execute`'s:
    a training keeps its thread count (the recipe's ``[train] workers`` > 1 gives it one; its
    rounding depends on it), and a step's own worker processes (``[eval] workers``) come on
    top of the jobs. When a step fails, the others already building finish (and are cached),
    none starts after it, and its error is raised."""
    from craft_cli.cache.workers import StepPool

    reporter = reporter or Reporter()
    found = Found(cache)
    visit = needed(plan, cache, found)
    done: dict[str, Outcome] = {}
    waiting: list[Step] = []
    for step in plan.steps:
        if step.id not in visit:
            continue
        path = found(step)
        if path is not None:
            done[step.id] = Outcome(path, step.key, True, step.stage)
            reporter.done(step, done[step.id])
        else:
            waiting.append(step)
    reporter.planned(len(waiting))
    failure: Exception | None = None
    with StepPool(jobs) as pool:
        while waiting or pool.running:
            for step in [s for s in waiting if _ready(s, done)] if failure is None else []:
                if len(pool.running) >= jobs:
                    break
                pool.submit(cache, step, _call(plan, cache, step, done, verify_inputs),
                            reporter)
                waiting.remove(step)
            if not pool.running:
                if waiting and failure is None:  # nothing builds and nothing can start
                    raise StageFailed(f"{waiting[0].id}: its inputs were never built")
                break
            for step, outcome, error in pool.finished(cache, reporter):
                error = error or _key_mismatch(step, outcome)
                if error is not None:
                    failure = failure or error
                else:
                    done[step.id] = outcome
    if failure is not None:
        raise failure
    return [done[s.id] for s in plan.steps if s.id in done]


def _key_mismatch(step: Step, outcome: Outcome) -> StageFailed | None:
    """The error when the cache built ``step`` under another key than the plan's (the two
    must be one function of the recipe); None when they agree."""
    if outcome.key == step.key:
        return None
    return StageFailed(f"{step.id}: planned key {step.key[:16]} != cache key {outcome.key[:16]}")


def _ready(step: Step, done: Mapping[str, Outcome]) -> bool:
    return all((ref in done) if isinstance(ref, str) else all(r in done for r in ref)
               for ref in step.inputs.values())


def _call(plan: Plan, cache: Cache, step: Step, done: Mapping[str, Outcome],
          verify_inputs: bool) -> tuple[tuple, dict[str, Any]]:
    """The arguments of ``cache.run`` for ``step`` (its inputs must be done)."""
    inputs = {name: (done[ref].path if isinstance(ref, str) else [done[r].path for r in ref])
              for name, ref in step.inputs.items()}
    impl = plan.impls[step.stage]
    return ((step.stage, impl.run, step.config, inputs),
            {"schema_version": impl.schema_version, "verify_inputs": verify_inputs,
             "live_logs": impl.logs(step.runtime), "resumes": impl.resumes, "reuse": impl.reuse,
             "work_note": functools.partial(resume_mod.work_note, impl, config=step.config),
             **step.runtime})
