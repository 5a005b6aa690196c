"""``craft run``: a plan (:mod:`craft_cli.plans`) executed through the cache.

Each step's cache status (:func:`status`: hit, or miss and why, and whether a run builds it),
the steps a run visits (:func:`needed`), and their execution (:func:`execute`: in plan order,
trainings side by side with ``[train] workers``; :func:`execute_jobs`: up to N steps at once).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from craft_cli.cache import resume as resume_mod
from craft_cli.cache.files import build_time, cpu_time, read_manifest
from craft_cli.cache.store import Cache, Outcome
from craft_cli.plans import Plan, Step, input_ids, targets
from stages.common.errors import StageFailed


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
            todo += input_ids(step)
    return seen


def status(plan: Plan, cache: Cache, why: bool = True) -> list[StepStatus]:
    """Hit or miss (and why: ``why``, else no reason) of every step, and whether a run would
    build it (a miss that only cached steps read is skipped, :func:`needed`), without running
    anything."""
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
        elif not why:
            out.append(StepStatus(step, False, cache.artifact_dir(step.stage, step.key), ""))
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
