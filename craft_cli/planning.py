"""A recipe expanded into stage runs with their configs and keys; nothing runs.

The chain is collect (per task) -> convert (per task) -> [pretrain (per policy, over every
task's dataset, when the recipe has a [pretrain] table; and per run with a ``pretrain`` table
of its own)] -> [features (per task x base: the base's cached image features, when
[train.options] encoder = "frozen")] -> train (per task x policy x variant x seed x run, from
its base unless [train] from_scratch, taking the base's action space and shapes) -> eval (per
checkpoint x eval variant x split x snapshot, on the checkpoint's own task) -> report (all
eval results). Keys are computed for the whole plan before anything runs: an input's digest
is its upstream key, so a dry run knows exactly what a real run would hit.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from craft_cli import plans
from craft_cli.cache.keys import compute_key, key_material
from craft_cli.plans import (
    Plan,
    StageLoader,
    Step,
    config_fields,
    default_trials,
    make_config,
)
from craft_cli.recipe import Recipe
from craft_cli.recipe_names import check_names
from stages.common.errors import BadInput
from stages.common.settings import default
from stages.common.stage import Stage
from stages.policy.config import checkpoint_every
from stages.registry import STAGES
from stages.train_io import FROM_BASE

_UNSET: Any = object()


def plan_recipe(recipe: Recipe, loader: StageLoader | None = None,
                tasks: Mapping[str, Any] | None = _UNSET, beside: tuple[str, ...] = ()) -> Plan:
    """Expand a recipe into stage runs with their configs and keys; nothing runs.

    ``loader`` maps a stage name to its :class:`Stage` (default: :func:`craft_cli.plans.load_stage`);
    ``tasks`` is the task registry (default: :func:`craft_cli.plans.load_tasks`; None skips name checks);
    ``beside``: the tasks of a suite's other recipes (:func:`craft_cli.recipe_names.check_names`).
    Every config is built here, so a bad name or value fails before any work.
    """
    if tasks is _UNSET:
        tasks = plans.load_tasks()
    check_names(recipe, tasks, beside)
    loader = loader or plans.load_stage  # looked up here: a test may patch it
    c, v, t, e, p = recipe.collect, recipe.convert, recipe.train, recipe.eval, recipe.pretrain

    def reads_features(variant: str, policy: str, extra: Mapping[str, Any]) -> bool:
        return {**t.options_for(variant, policy), **extra}.get("encoder") == "frozen"

    frozen = any(reads_features(variant, policy, extra) for variant in t.variants
                 for policy in t.policies
                 for _, extra, _ in t.runs_for(variant))  # fine-tuning reads cached features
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
    if "rate_hz" in v.values and "rate_hz" in config_fields(impls["collect"].config_cls):
        # the demos are commanded at that rate, and convert takes theirs (None): one key
        # whether the recipe writes the default rate or not
        convert_values["rate_hz"] = None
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
            for variant, seed, (run, settings, base_run) in (
                    (v, s, r) for v in t.variants if t.trains(policy, variant=v, task=task)
                    for s in t.seeds_for(v, task) for r in t.runs_for(v)):
                    run_name = f"{task} {policy}/{variant} seed {seed}" + (
                        f" run {run}" if run else "")
                    # a run's settings win over the table's; its `pretrain` table is its base's
                    extra = {k: x for k, x in settings.items() if k != "pretrain"}
                    values = {k: x for k, x in t.values.items() if k not in extra}
                    where = f"recipe {src}: [train]" + (
                        "" if not run else f" runs.{run}" if run == base_run
                        else f" grid (run '{run}')")
                    base = None if t.from_scratch else bases.get(
                        (policy, base_run if base_run in own else ""))
                    options = t.options_for(variant, policy)
                    adopted = {} if base is None else from_base(
                        base, impls["train"].config_cls,
                        {**{k: x for k, x in values.items() if x is not None}, **options,
                         **extra}, where)
                    train = Step(f"train {run_name}", "train", make_config(
                        impls["train"], {"policy": policy, "variant": variant, "seed": seed,
                                         **values}, {**adopted, **options, **extra}, where),
                        inputs={"dataset": convert.id},
                        runtime={"threads": 1} if t.workers > 1 else {})
                    if base is not None:
                        train.inputs["base"] = base.id
                    if base is not None and reads_features(variant, policy, extra):
                        if base.id not in features:
                            features[base.id] = Step(
                                f"features {task} {policy}" + (
                                    f" run {base_run}" if base_run in own else ""), "features",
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
                            if "videos" not in e.options and (
                                    split == "valid" or not e.diagnoses(seed)):
                                values["videos"] = 0  # a learning curve's points, and the
                                # other seeds' runs where diagnostic seeds are named: unfilmed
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
    assign_keys(steps, impls)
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
    variant, also every policy the run kept along the way on the validation scenes. A run
    whose seed is not one of ``diagnostic_seeds``: the eval split only."""
    if not e.diagnoses(getattr(train_config, "seed", 0)):
        return [("eval", 0)] if "eval" in e.splits else []
    points = [(split, 0) for split in e.splits]
    if not (e.snapshots and variant == "nominal" and getattr(train_config, "snapshots", False)):
        return points
    steps = train_config.steps
    every = checkpoint_every(train_config, steps)
    if ("valid", 0) not in points:
        points.append(("valid", 0))
    return points + [("valid", n) for n in range(every, steps, every)]


def task_has_variant(tasks: Mapping[str, Any] | None, task: str, variant: str) -> bool:
    """Whether ``task`` has the scene variant (True when the registry cannot tell)."""
    if tasks is None or task not in tasks:
        return True
    known = tuple(getattr(tasks[task], "variants", ()) or ())
    return not known or variant in known


def assign_keys(steps: Iterable[Step], impls: Mapping[str, Stage],
                known: Mapping[str, Step] | None = None) -> None:
    """Every step's key from its config and its inputs' keys (an input is an earlier step of
    ``steps`` or of ``known``, whose keys are set)."""
    by_id: dict[str, Step] = dict(known or {})
    for step in steps:
        input_keys = {name: (by_id[ref].key if isinstance(ref, str) else [by_id[r].key for r in ref])
                      for name, ref in step.inputs.items()}
        step.material = key_material(step.stage, step.config, input_keys,
                                               impls[step.stage].schema_version)
        step.key = compute_key(step.stage, step.config, input_keys,
                                         impls[step.stage].schema_version)
        by_id[step.id] = step
