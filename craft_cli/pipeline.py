"""``craft run``: a recipe expanded into stage runs, each through the cache.

The chain is collect (per task) -> convert (per task) -> [pretrain (per policy, over every
task's dataset), when the recipe has a [pretrain] table] -> [features (per task x policy: the
base's cached image features, when [train.options] encoder = "frozen")] -> train (per task x
policy x variant x seed, from the pretrained base unless [train] from_scratch) -> eval (per
checkpoint x eval variant, on the checkpoint's own task) -> report (all eval results). Keys are computed for the whole plan before anything runs: an input's digest is its
upstream key, so a dry run knows exactly what a real run would hit.

Stage modules are imported lazily through :func:`load_stage`; tests pass their own loader.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from craft_cli import resume as resume_mod
from craft_cli.cache import Cache, Outcome
from craft_cli.cache_files import build_time, read_manifest
from craft_cli.keys import compute_key, key_material
from craft_cli.recipe import Recipe, check_names
from stages.common.errors import BadInput, StageFailed
from stages.common.settings import default
from stages.train_io import FROM_BASE

# stage name -> (module, config class, input names); "results" is a list input.
STAGES: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "collect": ("stages.collect", "CollectConfig", ()),
    "convert": ("stages.convert", "ConvertConfig", ("raw",)),
    "pretrain": ("stages.pretrain", "PretrainConfig", ("datasets",)),
    "features": ("stages.features", "FeaturesConfig", ("dataset", "base")),
    "train": ("stages.train", "TrainConfig", ("dataset",)),
    "eval": ("stages.evaluate", "EvalConfig", ("checkpoint",)),
    "report": ("stages.report", "ReportConfig", ("results",)),
}


@dataclass(frozen=True)
class StageImpl:
    """A stage's config class and run function (``run(config, inputs, out_dir, progress, **rt)``)."""

    name: str
    config_cls: type
    run: Callable[..., Any]
    schema_version: int | str = 1


StageLoader = Callable[[str], StageImpl]


def load_stage(name: str) -> StageImpl:
    """Import ``stages.<module>`` of a stage (lazily: it may import torch or mujoco)."""
    if name not in STAGES:
        raise BadInput(f"unknown stage {name!r}; known: {', '.join(STAGES)}")
    module_name, config_name, _ = STAGES[name]
    module = importlib.import_module(module_name)
    return StageImpl(name, getattr(module, config_name), module.run,
                     getattr(module, "SCHEMA_VERSION", 1))


def load_tasks() -> Mapping[str, Any]:
    """The task registry ``stages.tasks.TASKS`` (imported here: the tasks import MuJoCo)."""
    from stages.tasks import TASKS

    return TASKS


def config_fields(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls)) if dataclasses.is_dataclass(cls) else ()


def make_config(impl: StageImpl, values: Mapping[str, Any], options: Mapping[str, Any] | None = None,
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


@dataclass
class Plan:
    recipe: Recipe
    steps: list[Step]
    impls: dict[str, StageImpl]
    skipped: list[str] = field(default_factory=list)  # what the recipe asks for but cannot run
    workers: dict[str, int] = field(default_factory=dict)  # stage -> its steps run at once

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


_UNSET: Any = object()


def plan_recipe(recipe: Recipe, loader: StageLoader | None = None,
                tasks: Mapping[str, Any] | None = _UNSET) -> Plan:
    """Expand a recipe into stage runs with their configs and keys; nothing runs.

    ``loader`` maps a stage name to its :class:`StageImpl` (default: :func:`load_stage`);
    ``tasks`` is the task registry (default: :func:`load_tasks`; None skips name checks).
    Every config is built here, so a bad name or value fails before any work.
    """
    if tasks is _UNSET:
        tasks = load_tasks()
    check_names(recipe, tasks)
    loader = loader or load_stage
    c, v, t, e, p = recipe.collect, recipe.convert, recipe.train, recipe.eval, recipe.pretrain
    frozen = t.options.get("encoder") == "frozen"  # fine-tuning reads cached features
    if frozen and (not p.enabled or t.from_scratch):
        raise BadInput(f"recipe {recipe.source}: [train.options] encoder = 'frozen' fine-tunes "
                       "a pretrained encoder: it needs a [pretrain] table (and no from_scratch)")
    needed = {"pretrain": p.enabled, "features": frozen}
    impls = {name: loader(name) for name in STAGES if needed.get(name, True)}
    src = recipe.source
    steps: list[Step] = []
    skipped: list[str] = []
    results: list[str] = []
    for task in c.tasks:
        for ev in e.variants:
            if not task_has_variant(tasks, task, ev):
                skipped.append(f"eval {task} @ {ev}: task {task} has no {ev!r} variant "
                               "(its checkpoints are evaluated on its other variants)")
    converts: dict[str, Step] = {}

    def collect_values_for(task: str) -> dict[str, Any]:
        values = {"task": task, **c.values}
        if "rate_hz" in v.values and "rate_hz" in config_fields(impls["collect"].config_cls):
            values["rate_hz"] = v.values["rate_hz"]  # the policy rate is the demos' command rate
        return values

    convert_values = dict(v.values)
    if "seed" not in config_fields(impls["convert"].config_cls):
        convert_values.pop("seed", None)
    for task in c.tasks:
        collect = Step(f"collect {task}", "collect", make_config(
            impls["collect"], collect_values_for(task), c.options, f"recipe {src}: [collect]"),
            runtime=c.runtime.kwargs())
        convert = Step(f"convert {task}", "convert", make_config(
            impls["convert"], convert_values, v.options, f"recipe {src}: [convert]"),
            inputs={"raw": collect.id})
        steps += [collect, convert]
        converts[task] = convert
    # (policy, run) -> the pretrain step of its base: run "" is [pretrain]'s, shared by every
    # run without a base of its own (a run's `pretrain` table: its options over [pretrain]'s)
    bases: dict[tuple[str, str], Step] = {}
    own = {run: dict(settings["pretrain"]) for run, settings in t.runs.items()
           if "pretrain" in settings}
    if p.enabled:
        corpus = [converts[task].id for task in p.tasks or c.tasks]
        if p.episodes:
            corpus = []
            fallback = (c.values.get("variant", default(impls["collect"].config_cls, "variant")),)
            for task in p.tasks or c.tasks:
                known = tuple(getattr(tasks[task], "variants", ())) if tasks and task in tasks \
                    else fallback
                for variant in known or fallback:
                    values = {**collect_values_for(task), "variant": variant,
                              "episodes": p.episodes_for(task), "seed": p.corpus_seed}
                    name = f"{task} {variant} (corpus)"
                    col = Step(f"collect {name}", "collect", make_config(
                        impls["collect"], values, c.options, f"recipe {src}: [pretrain]"),
                        runtime=c.runtime.kwargs())
                    con = Step(f"convert {name}", "convert", make_config(
                        impls["convert"], convert_values, v.options, f"recipe {src}: [convert]"),
                        inputs={"raw": col.id})
                    steps += [col, con]
                    corpus.append(con.id)
        shared = not t.runs or any(run not in own for run in t.runs)
        for policy in t.policies:
            alike: dict[str, Step] = {}  # runs whose bases are configured alike share one
            for run, extra in ([("", {})] if shared else []) + list(own.items()):
                same = repr(sorted(extra.items()))
                if same in alike:
                    bases[(policy, run)] = alike[same]
                    continue
                values = {k: x for k, x in p.values.items() if k not in extra}
                pretrain = Step(
                    f"pretrain {policy}" + (f" run {run}" if run else ""), "pretrain",
                    make_config(impls["pretrain"], {"policy": policy, **values},
                                {**p.options, **extra}, f"recipe {src}: [pretrain]"
                                + (f" (runs.{run}.pretrain)" if run else "")),
                    inputs={"datasets": corpus})
                steps.append(pretrain)
                bases[(policy, run)] = alike[same] = pretrain
    for task in c.tasks:
        convert = converts[task]
        for policy in t.policies:
            features: dict[str, Step] = {}  # one cache per (base, dataset): variants, seeds share
            for variant, seed, run in ((v, s, r) for v in t.variants
                                       if t.trains(policy, variant=v, task=task)
                                       for s in t.seeds_for(v, task) for r in t.runs or ("",)):
                    run_name = f"{task} {policy}/{variant} seed {seed}" + (
                        f" run {run}" if run else "")
                    # a run's settings win over the table's; its `pretrain` table is its base's
                    extra = {k: x for k, x in t.runs.get(run, {}).items() if k != "pretrain"}
                    values = {k: x for k, x in t.values.items() if k not in extra}
                    where = f"recipe {src}: [train]" + (f" runs.{run}" if run else "")
                    base = None if t.from_scratch else bases.get(
                        (policy, run if run in own else ""))
                    adopted = {} if base is None else from_base(
                        base, impls["train"].config_cls,
                        {**{k: x for k, x in values.items() if x is not None}, **t.options,
                         **extra}, where)
                    train = Step(f"train {run_name}", "train", make_config(
                        impls["train"], {"policy": policy, "variant": variant, "seed": seed,
                                         **values}, {**adopted, **t.options, **extra}, where),
                        inputs={"dataset": convert.id},
                        runtime={"threads": 1} if t.workers > 1 else {})
                    if base is not None:
                        train.inputs["base"] = base.id
                    if frozen and base is not None:
                        if base.id not in features:
                            features[base.id] = Step(
                                f"features {task} {policy}" + (
                                    f" run {run}" if run in own else ""), "features",
                                make_config(impls["features"], {}, None, f"recipe {src}"),
                                inputs={"dataset": convert.id, "base": base.id})
                            steps.append(features[base.id])
                        train.inputs["features"] = features[base.id].id
                    steps.append(train)
                    for ev in e.variants:
                        if not task_has_variant(tasks, task, ev) or not e.evaluates(ev, policy):
                            continue
                        trials = e.values.get("trials") or default_trials(tasks, task, ev)
                        for split, snapshot in eval_points(e, ev, train.config):
                            values = {**e.values, "task": task, "variant": ev, "trials": trials}
                            where = f" ({split} scenes)" if split != "eval" else ""
                            if split != "eval":  # train: the training demos' own seeds;
                                values["split"] = split  # valid: its range (5000...)
                                values.pop("seed", None)
                            if snapshot:
                                values["snapshot"] = snapshot
                                where += f" at step {snapshot}"
                            evaluate = Step(f"eval {run_name} @ {ev}{where}", "eval",
                                            make_config(impls["eval"], values, e.options,
                                                        f"recipe {src}: [eval]"),
                                            inputs={"checkpoint": train.id},
                                            runtime=e.runtime.kwargs())
                            steps.append(evaluate)
                            results.append(evaluate.id)
    steps.append(Step(f"report {recipe.name}", "report", make_config(
        impls["report"], recipe.report.values, recipe.report.options, f"recipe {src}: [report]"),
        inputs={"results": results}))
    _assign_keys(steps, impls)
    return Plan(recipe, steps, impls, skipped, workers={"train": t.workers})


def from_base(base: Step, train_cls: type, explicit: Mapping[str, Any], where: str
              ) -> dict[str, Any]:
    """The settings a fine-tune takes from its planned base (``stages.train.FROM_BASE``: its
    action space and shapes) that the recipe leaves out; one the recipe sets otherwise is
    BadInput naming both values (the train stage would refuse the base)."""
    fields = config_fields(train_cls)
    adopted = {}
    for name in FROM_BASE:
        if name not in fields or not hasattr(base.config, name):
            continue
        value = getattr(base.config, name)
        if name not in explicit:
            adopted[name] = value
        elif explicit[name] != value:
            raise BadInput(f"{where}: {name} = {explicit[name]!r}, but its base ({base.id}) "
                           f"is trained with {value!r}, and a fine-tune takes its base's: "
                           f"leave {name} out (or set it in the base's [pretrain] options)")
    return adopted


def eval_points(e, variant: str, train_config: Any) -> list[tuple[str, int]]:
    """The (split, snapshot step) rollouts of one training run on ``variant``: each of the
    table's splits of the final policy (snapshot 0); with ``snapshots``, on the nominal
    variant, also every policy the run kept along the way on the validation scenes."""
    points = [(split, 0) for split in e.splits]
    if not (e.snapshots and variant == "nominal" and getattr(train_config, "snapshots", False)):
        return points
    every, steps = train_config.checkpoint_every, train_config.steps
    if ("valid", 0) not in points:
        points.append(("valid", 0))
    return points + [("valid", n) for n in range(every, steps, every)]


def task_has_variant(tasks: Mapping[str, Any] | None, task: str, variant: str) -> bool:
    """Whether ``task`` has the scene variant (True when the registry cannot tell)."""
    if tasks is None or task not in tasks:
        return True
    known = tuple(getattr(tasks[task], "variants", ()) or ())
    return not known or variant in known


def _assign_keys(steps: Iterable[Step], impls: Mapping[str, StageImpl]) -> None:
    by_id: dict[str, Step] = {}
    for step in steps:
        input_keys = {name: (by_id[ref].key if isinstance(ref, str) else [by_id[r].key for r in ref])
                      for name, ref in step.inputs.items()}
        step.material = key_material(step.stage, step.config, input_keys,
                                               impls[step.stage].schema_version)
        step.key = compute_key(step.stage, step.config, input_keys,
                                         impls[step.stage].schema_version)
        by_id[step.id] = step


def status(plan: Plan, cache: Cache) -> list[StepStatus]:
    """Hit or miss (and why) of every step, without running anything."""
    out = []
    for step in plan.steps:
        path = cache.lookup(step.stage, step.key)
        if path is not None:
            wall, span = build_time(read_manifest(path))
            out.append(StepStatus(step, True, path, "", wall, span))
        else:
            note = functools.partial(resume_mod.work_note, step.stage)
            out.append(StepStatus(step, False, cache.artifact_dir(step.stage, step.key),
                                  cache.explain(step.stage, step.key, step.material, note)))
    return out


class Reporter:
    """What :func:`execute` tells the user; the CLI's console implements it."""

    def progress(self, step: Step) -> Callable[[int, int, str], None] | None:
        return None

    def done(self, step: Step, outcome: Outcome) -> None:
        pass


def execute(plan: Plan, cache: Cache, reporter: Reporter | None = None,
            verify_inputs: bool = False) -> list[Outcome]:
    """Run every step of the plan through the cache, in order; the last outcome is the report.

    A train or pretrain step whose work dir exists (a killed run) resumes from its last
    checkpoint (:mod:`craft_cli.resume`); ``verify_inputs`` re-hashes every input first.
    With ``plan.workers[stage]`` = N > 1, a step of that stage runs together with the next
    N − 1 steps of the same stage whose inputs are ready (cache misses only), each in a process
    of its own (:mod:`craft_cli.workers`); every other step runs alone, in plan order."""
    from craft_cli.workers import StepPool

    reporter = reporter or Reporter()
    done: dict[str, Outcome] = {}
    with StepPool(max(plan.workers.values(), default=1)) as pool:
        for i, step in enumerate(plan.steps):
            if step.id in done:
                continue
            n = plan.workers.get(step.stage, 1)
            batch = [step]
            if n > 1 and cache.lookup(step.stage, step.key) is None:
                batch += [s for s in plan.steps[i + 1:] if s.stage == step.stage
                          and s.id not in done and _ready(s, done)
                          and cache.lookup(s.stage, s.key) is None][:n - 1]
            calls = [_call(plan, cache, s, done, verify_inputs) for s in batch]
            if len(batch) == 1:
                outcomes = [cache.run(*calls[0][0], progress=reporter.progress(step),
                                      **calls[0][1])]
            else:
                outcomes = pool.run(cache, batch, calls, reporter)
            for s, outcome in zip(batch, outcomes):
                if outcome.key != s.key:  # the plan's keys and the cache's must be one function
                    raise StageFailed(f"{s.id}: planned key {s.key[:16]} != cache key "
                                      f"{outcome.key[:16]}")
                done[s.id] = outcome
                if len(batch) == 1:
                    reporter.done(s, outcome)
    return [done[s.id] for s in plan.steps]


def _ready(step: Step, done: Mapping[str, Outcome]) -> bool:
    return all((ref in done) if isinstance(ref, str) else all(r in done for r in ref)
               for ref in step.inputs.values())


def _call(plan: Plan, cache: Cache, step: Step, done: Mapping[str, Outcome],
          verify_inputs: bool) -> tuple[tuple, dict[str, Any]]:
    """The arguments of ``cache.run`` for ``step`` (its inputs must be done)."""
    inputs = {name: (done[ref].path if isinstance(ref, str) else [done[r].path for r in ref])
              for name, ref in step.inputs.items()}
    impl = plan.impls[step.stage]
    runtime = resume_mod.runtime_for(step.stage, cache.work_dir(step.stage, step.key),
                                     step.runtime)
    return ((step.stage, impl.run, step.config, inputs),
            {"schema_version": impl.schema_version, "verify_inputs": verify_inputs, **runtime})
