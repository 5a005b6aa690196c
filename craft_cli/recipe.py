"""TOML recipes -> frozen dataclasses, validated; every error names the key and its table.

A recipe describes one whole run of the chain (see ``recipes/quickstart.toml`` for a commented
example)::

    name = "quickstart"          # optional; defaults to the file's stem
    seed = 0                     # default seed of collect and train
    [collect]  task | tasks, episodes, seed, variant, operator, camera_size, workers,
               backend, scheduler   # runtime only (local | dask; a dask scheduler address)
    [convert]  rate, image_size  # rate: the policy rate = the demos' command rate (collect)
    [pretrain] steps, seed       # present: a base model over every task's dataset (per
                                 # policy); training fine-tunes from it unless from_scratch;
               episodes, corpus_seed, tasks   # a corpus of its own: episodes per task and
                                 # variant from seed corpus_seed (disjoint from [collect]'s)
    [train]    policy | policies, variant | variants, steps, seed | seeds, from_scratch,
               seeds_per_variant = {craft = [0, 1, 2]},   # per-variant overrides of the grid
               policies_per_variant = {vib = ["flow"]}
    [eval]     variant | variants, trials, seed, workers, backend, scheduler,
               splits = ["eval", "train"]   # also roll out on the demos' own scenes
               policies_per_variant = {ood-task = ["flow"]}  # backbones evaluated on a variant
               # an eval variant runs on the tasks that have it (others are skipped)
    [report]   title
    [<stage>.options]            # any further field of the stage's config dataclass, passed as is

Every table but ``[collect]`` is optional. Singular and plural forms (``task``/``tasks``) are
alternatives; setting both is an error. The expansion into stage runs lives in ``pipeline.py``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from craft_cli.recipe_table import Table
from stages.common.errors import BadInput

# CLI defaults, shared with app.py so a recipe and a command line mean the same thing.
DEFAULT_EPISODES = 50
DEFAULT_VARIANT = "nominal"
DEFAULT_OPERATOR = "scripted"
DEFAULT_CAMERA_SIZE = 128  # [px]
DEFAULT_RATE_HZ = 20.0  # [Hz]
DEFAULT_IMAGE_SIZE = 96  # [px]
DEFAULT_POLICY = "flow"
DEFAULT_TRAIN_VARIANT = "craft"
DEFAULT_EVAL_SEED = 1000  # held-out: disjoint from the collection seeds
DEFAULT_WORKERS = 1


@dataclass(frozen=True)
class CollectSpec:
    tasks: tuple[str, ...]
    episodes: int = DEFAULT_EPISODES
    seed: int = 0
    variant: str = DEFAULT_VARIANT
    operator: str = DEFAULT_OPERATOR
    camera_size: int = DEFAULT_CAMERA_SIZE
    workers: int = DEFAULT_WORKERS  # runtime only: not part of any cache key
    options: Mapping[str, Any] = field(default_factory=dict)
    backend: str = "local"  # runtime only: local | dask (stages.common.backends)
    scheduler: str | None = None  # runtime only: dask scheduler address


@dataclass(frozen=True)
class ConvertSpec:
    rate: float = DEFAULT_RATE_HZ
    image_size: int = DEFAULT_IMAGE_SIZE
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PretrainSpec:
    enabled: bool = False  # the recipe has a [pretrain] table
    steps: int | None = None  # None: the PretrainConfig default
    seed: int = 0
    options: Mapping[str, Any] = field(default_factory=dict)
    # a pretraining corpus of its own: ``episodes`` demos per task and per variant of the task,
    # collection seeds from ``corpus_seed`` (disjoint from [collect]'s); 0: pretrain on the
    # fine-tuning datasets themselves
    episodes: int = 0
    corpus_seed: int = 100_000
    tasks: tuple[str, ...] = ()  # () = [collect] tasks


@dataclass(frozen=True)
class TrainSpec:
    policies: tuple[str, ...] = (DEFAULT_POLICY,)
    variants: tuple[str, ...] = (DEFAULT_TRAIN_VARIANT,)
    steps: int | None = None  # None: the TrainConfig default
    seeds: tuple[int, ...] = (0,)
    options: Mapping[str, Any] = field(default_factory=dict)
    from_scratch: bool = False  # with [pretrain]: do not start from the base model
    # variant -> its training seeds, overriding ``seeds`` for that variant (e.g. 3 seeds for
    # the headline comparison only)
    seeds_per_variant: Mapping[str, tuple[int, ...]] = field(default_factory=dict)

    # variant -> the backbones it is trained on (default: every policy), e.g. the ablation's
    # +VIB row on the π0-style backbone only
    policies_per_variant: Mapping[str, tuple[str, ...]] = field(default_factory=dict)

    def seeds_for(self, variant: str) -> tuple[int, ...]:
        return self.seeds_per_variant.get(variant, self.seeds)

    def trains(self, policy: str, variant: str) -> bool:
        return policy in self.policies_per_variant.get(variant, (policy,))


@dataclass(frozen=True)
class EvalSpec:
    variants: tuple[str, ...] = (DEFAULT_VARIANT,)
    trials: int | None = None  # None: the task's trial count for the variant
    seed: int = DEFAULT_EVAL_SEED
    workers: int = DEFAULT_WORKERS  # runtime only: not part of any cache key
    options: Mapping[str, Any] = field(default_factory=dict)
    backend: str = "local"  # runtime only: local | dask (stages.common.backends)
    scheduler: str | None = None  # runtime only: dask scheduler address
    # eval variant -> the backbones evaluated on it (default: every trained policy), e.g. OOD
    # trials for the π0-style backbone only, as in the paper's Table II
    policies_per_variant: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    # seed streams rolled out: "eval" (held-out scenes, from ``seed``) and/or "train" (the
    # demonstrations' own scenes, from the collection seed): "cannot fit" vs "cannot generalise"
    splits: tuple[str, ...] = ("eval",)

    def evaluates(self, variant: str, policy: str) -> bool:
        return policy in self.policies_per_variant.get(variant, (policy,))


@dataclass(frozen=True)
class ReportSpec:
    title: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Recipe:
    """A validated recipe; ``source`` is the file it came from (for messages)."""

    source: str
    name: str
    seed: int
    collect: CollectSpec
    convert: ConvertSpec = field(default_factory=ConvertSpec)
    train: TrainSpec = field(default_factory=TrainSpec)
    pretrain: PretrainSpec = field(default_factory=PretrainSpec)
    eval: EvalSpec = field(default_factory=EvalSpec)
    report: ReportSpec = field(default_factory=ReportSpec)


_SCHEMA: dict[str, dict[str, tuple[str, float | None]]] = {
    "": {"name": ("str", None), "seed": ("int", 0), "collect": ("table", None),
         "convert": ("table", None), "train": ("table", None), "eval": ("table", None),
         "report": ("table", None), "pretrain": ("table", None)},
    "pretrain": {"steps": ("int", 1), "seed": ("int", 0), "options": ("table", None),
                 "episodes": ("int", 0), "corpus_seed": ("int", 0), "task": ("str", None),
                 "tasks": ("strs", None)},
    "collect": {"task": ("str", None), "tasks": ("strs", None), "episodes": ("int", 1),
                "seed": ("int", 0), "variant": ("str", None), "operator": ("str", None),
                "camera_size": ("int", 8), "workers": ("int", 1), "options": ("table", None),
                "backend": ("str", None), "scheduler": ("str", None)},
    "convert": {"rate": ("number", None), "image_size": ("int", 8), "options": ("table", None)},
    "train": {"policy": ("str", None), "policies": ("strs", None), "variant": ("str", None),
              "variants": ("strs", None), "steps": ("int", 1), "seed": ("int", 0),
              "seeds": ("ints", None), "options": ("table", None), "from_scratch": ("bool", None),
              "seeds_per_variant": ("table_ints", None),
              "policies_per_variant": ("table_strs", None)},
    "eval": {"variant": ("str", None), "variants": ("strs", None), "trials": ("int", 1),
             "seed": ("int", 0), "workers": ("int", 1), "options": ("table", None),
             "backend": ("str", None), "scheduler": ("str", None),
             "policies_per_variant": ("table_strs", None), "splits": ("strs", None)},
    "report": {"title": ("str", None), "options": ("table", None)},
}


def parse_recipe(text: str, source: str = "<recipe>", default_name: str = "recipe") -> Recipe:
    """Parse and validate recipe TOML text (``source`` names it in messages)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"recipe {source}: not valid TOML: {exc}") from None
    top = Table(source, "", data, _SCHEMA[""])
    seed = top.get("seed", 0)
    tables = {name: Table(source, name, top.get(name, {}), _SCHEMA[name]) for name in _SCHEMA if name}

    c = tables["collect"]
    if "collect" not in data:
        raise top.error("missing table [collect] (it needs at least 'task')")
    tasks = c.one_or_many("task", "tasks", None)
    if tasks is None:
        raise c.error("missing key 'task' (or 'tasks') in [collect]")
    collect = CollectSpec(
        tasks=tasks, episodes=c.get("episodes", DEFAULT_EPISODES), seed=c.get("seed", seed),
        variant=c.get("variant", DEFAULT_VARIANT), operator=c.get("operator", DEFAULT_OPERATOR),
        camera_size=c.get("camera_size", DEFAULT_CAMERA_SIZE),
        workers=c.get("workers", DEFAULT_WORKERS), options=c.options(),
        backend=c.get("backend", "local"), scheduler=c.get("scheduler"))

    v = tables["convert"]
    convert = ConvertSpec(rate=float(v.get("rate", DEFAULT_RATE_HZ)),
                          image_size=v.get("image_size", DEFAULT_IMAGE_SIZE), options=v.options())

    t = tables["train"]
    train_variants = t.one_or_many("variant", "variants", (DEFAULT_TRAIN_VARIANT,))
    train = TrainSpec(
        policies=t.one_or_many("policy", "policies", (DEFAULT_POLICY,)), variants=train_variants,
        steps=t.get("steps"), seeds=t.one_or_many("seed", "seeds", (seed,)), options=t.options(),
        from_scratch=t.get("from_scratch", False),
        seeds_per_variant=t.per_variant("seeds_per_variant", train_variants, "[train] variants"),
        policies_per_variant=t.per_variant("policies_per_variant", train_variants,
                                           "[train] variants"))
    _policies_known(t, train.policies_per_variant, train.policies)

    p = tables["pretrain"]
    pretrain = PretrainSpec(enabled="pretrain" in data, steps=p.get("steps"),
                            seed=p.get("seed", seed), options=p.options(),
                            episodes=p.get("episodes", 0),
                            corpus_seed=p.get("corpus_seed", 100_000),
                            tasks=p.one_or_many("task", "tasks", ()))
    if pretrain.episodes:
        fine_tuning = range(collect.seed, collect.seed + collect.episodes)
        corpus = range(pretrain.corpus_seed, pretrain.corpus_seed + pretrain.episodes)
        if corpus.start < fine_tuning.stop and fine_tuning.start < corpus.stop:
            raise p.error(f"{p.where('corpus_seed')}: the corpus's seeds {corpus.start}–"
                          f"{corpus.stop - 1} overlap the fine-tuning demos' {fine_tuning.start}–"
                          f"{fine_tuning.stop - 1}; the base must not have seen them")

    e = tables["eval"]
    eval_variants = e.one_or_many("variant", "variants", (DEFAULT_VARIANT,))
    splits = e.get("splits", ["eval"])
    bad = [x for x in splits if x not in ("eval", "train")] or (not splits and ["(none)"])
    if bad:
        raise e.error(f"{e.where('splits')}: {bad[0]!r} is not a split; known: eval, train")
    evaluate = EvalSpec(
        splits=tuple(dict.fromkeys(splits)),
        variants=eval_variants,
        trials=e.get("trials"), seed=e.get("seed", DEFAULT_EVAL_SEED),
        workers=e.get("workers", DEFAULT_WORKERS), options=e.options(),
        backend=e.get("backend", "local"), scheduler=e.get("scheduler"),
        policies_per_variant=e.per_variant("policies_per_variant", eval_variants,
                                           "[eval] variants"))
    _policies_known(e, evaluate.policies_per_variant, train.policies)

    r = tables["report"]
    report = ReportSpec(title=r.get("title"), options=r.options())

    return Recipe(source=source, name=top.get("name", default_name), seed=seed, collect=collect,
                  convert=convert, train=train, pretrain=pretrain, eval=evaluate,
                  report=report)


def _policies_known(table: Table, per_variant: Mapping[str, tuple[str, ...]],
                    policies: tuple[str, ...]) -> None:
    for variant, names in per_variant.items():
        unknown = [p for p in names if p not in policies]
        if unknown:
            raise table.error(f"{table.where('policies_per_variant')}: '{variant}' names "
                              f"{', '.join(unknown)}, not in [train] policies "
                              f"({', '.join(policies)})")


def load_recipe(path: Path | str) -> Recipe:
    """Read and validate a recipe file; BadInput (exit 2) names the file and the offending key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadInput(f"recipe {path}: no such file") from None
    except IsADirectoryError:
        raise BadInput(f"recipe {path}: is a directory, not a TOML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"recipe {path}: cannot read: {exc}") from None
    return parse_recipe(text, source=str(path), default_name=path.stem)


def check_names(recipe: Recipe, tasks: Mapping[str, Any] | None) -> None:
    """Check task names and the task variants the recipe asks for against the task registry.

    ``tasks`` is the registry (name -> task with ``.variants``); None skips the check (the
    registry could not be imported). Policy and training-variant names are checked by the
    stage configs when the pipeline builds them, before anything runs.
    """
    from stages.common.backends import check_backend

    for table, spec in (("collect", recipe.collect), ("eval", recipe.eval)):
        try:
            check_backend(spec.backend, spec.scheduler)
        except BadInput as exc:
            raise BadInput(f"recipe {recipe.source}: [{table}] {exc}".replace(
                "--scheduler", "'scheduler'").replace("--backend dask", "backend = \"dask\"")
            ) from None
    if tasks is None:
        return
    for table, names in (("collect", recipe.collect.tasks), ("pretrain", recipe.pretrain.tasks)):
        for name in names:
            if name not in tasks:
                raise BadInput(f"recipe {recipe.source}: unknown task {name!r} in [{table}]; "
                               f"known: {', '.join(sorted(tasks))}")
    names = recipe.collect.tasks
    for variant in recipe.eval.variants:  # an eval variant must exist for at least one task;
        # the pipeline evaluates each task on the variants it has and skips the others
        if any(variant in (tuple(getattr(tasks[n], "variants", ()) or ()) or (variant,))
               for n in names):
            continue
        known = sorted({v for n in names for v in (getattr(tasks[n], "variants", ()) or ())})
        which = (f"task {names[0]!r}" if len(names) == 1
                 else "any of the tasks " + ", ".join(repr(n) for n in names))
        raise BadInput(f"recipe {recipe.source}: unknown variant {variant!r} in [eval] for "
                       f"{which}; known: {', '.join(known)}")
    for table, names in (("collect", recipe.collect.tasks), ("pretrain", recipe.pretrain.tasks)):
        for name in names:
            if name not in tasks:
                raise BadInput(f"recipe {recipe.source}: unknown task {name!r} in [{table}]; "
                               f"known: {', '.join(sorted(tasks))}")
        known = tuple(getattr(tasks[name], "variants", ()) or ())
        if not known:
            continue
        for table, variants in (("collect", (recipe.collect.variant,)),):
            for variant in variants:
                if variant not in known:
                    raise BadInput(f"recipe {recipe.source}: unknown variant {variant!r} in "
                                   f"[{table}] for task {name!r}; known: {', '.join(known)}")
