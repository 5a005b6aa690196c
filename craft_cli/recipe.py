"""TOML recipes -> validated tables; every error names the key, its table and what is allowed.

A recipe describes one whole run of the chain (``recipes/quickstart.toml``, commented; a
file with ``include = [recipes]`` is a suite of them, :mod:`craft_cli.recipe_suite`)::

    name = "quickstart"          # optional; defaults to the file's stem
    seed = 0                     # default seed of collect, convert, pretrain and train
    [collect]  task | tasks, episodes, seed, variant, operator, camera_size, workers,
               backend, scheduler   # runtime only (local | dask; a dask scheduler address)
    [convert]  rate, image_size  # rate: the policy rate = the demos' command rate (collect)
    [pretrain] steps, seed       # present: a base model over every task's dataset (per
                                 # policy); training fine-tunes from it unless from_scratch;
               episodes, corpus_seed, tasks   # a corpus of its own: episodes per task and
                                 # variant from seed corpus_seed (disjoint from [collect]'s)
               episodes_per_task = {roll_plasticine = 20}   # per-task overrides
    [train]    policy | policies, variant | variants, steps, seed | seeds, from_scratch,
               workers,         # trainings at once, one thread each (runtime only)
               seeds_per_variant = {craft = [0, 1, 2]},   # per-variant overrides of the grid
               seeds_per_task = {roll_plasticine = [0]},  # per-task: every variant's seeds
               variants_per_task = {roll_plasticine = ["base", "craft"]},  # a task's variants
               policies_per_variant = {vib = ["flow"]},
               options_per_variant = {factr = {encoder = "train"}},  # a variant's own
               runs = {joint = {action_mode = "relative"},   # each run trains the grid once
                       coarse = {pretrain = {keypoint_stride = 16}}}  # a base of its own
               grid = {t_decay_fraction = [0.1, 0.3]},   # each combination a run of its own
               grid_variants = ["craft"],   # the variants the grid trains (default: all)
    [eval]     variant | variants, trials, seed, workers, backend, scheduler,
               splits = ["eval", "train"]   # also roll out on the demos' own scenes
               diagnostic_seeds = [0]       # only seed 0's runs on the other splits and curve,
                                            # and filmed
               policies_per_variant = {ood-task = ["flow"]}  # backbones evaluated on a variant
               # an eval variant runs on the tasks that have it (others are skipped)
    [report]   title
    [<stage>.options]            # any further field of the stage's config dataclass, passed as is

Every table but ``[collect]`` is optional; singular and plural forms (``task``/``tasks``) are
alternatives. A key that sets a stage config's field (``episodes``) is that field: its type,
default and bounds are the config's (:mod:`stages.common.settings`), so a recipe and a command
line mean the same thing; the tables' own keys (``tasks``, ``from_scratch``, ...) are declared
below the same way. The expansion into stage runs lives in :mod:`craft_cli.planning`.
"""

from __future__ import annotations

import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from craft_cli.recipe_grid import check_grid, grid_runs
from craft_cli.recipe_table import Table, config_keys, keys_of, read_recipe_file, read_toml
from stages.collect import CollectConfig
from stages.common.backends import Runtime
from stages.common.errors import BadInput
from stages.common.settings import MAX_SEED, default, setting, type_name
from stages.evaluate import SPLITS, EvalConfig
from stages.registry import STAGES
from stages.train import TrainConfig


@dataclass(frozen=True)
class Top:
    """The recipe's top-level keys (its tables aside)."""

    name: str | None = setting(None, "The report's name; default: the file's stem.")
    seed: int = setting(0, "Default seed of collect, convert, pretrain and train.", low=0,
                        high=MAX_SEED)


@dataclass(frozen=True)
class StageTable:
    """A stage's table (named for the stage, whose config class ``stages.registry`` holds): the
    config fields its main keys set (``values``, checked by the fields' settings) and
    ``[<stage>.options]``, further fields passed as they are. ``MAIN``: the config fields that
    are main keys; ``PLURALS``: a plural key -> the config field it lists."""

    MAIN: ClassVar[tuple[str, ...]] = ()
    PLURALS: ClassVar[Mapping[str, str]] = {}
    values: Mapping[str, Any] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ConvertTable(StageTable):
    MAIN = ("rate_hz", "image_size")


@dataclass(frozen=True)
class ReportTable(StageTable):
    MAIN = ("title",)


@dataclass(frozen=True)
class CollectTable(StageTable):
    MAIN = ("episodes", "seed", "variant", "operator", "camera_size", "search", "perturb_rad",
            "perturb_tau_s")
    PLURALS: ClassVar[Mapping[str, str]] = {"tasks": "task"}
    tasks: tuple[str, ...] = setting((), "The tasks, each collected on its own (task = ... for "
                                     "one).")
    runtime: Runtime = field(default_factory=Runtime)


@dataclass(frozen=True)
class PretrainTable(StageTable):
    MAIN = ("steps", "seed")
    enabled: bool = False  # the recipe has a [pretrain] table
    tasks: tuple[str, ...] = setting((), "The corpus's tasks; default: [collect]'s.")
    episodes: int = setting(0, "A corpus of its own: demos per task and variant of the task; "
                            "0: pretrain on the fine-tuning datasets.", low=0)
    corpus_seed: int = setting(100_000, "The corpus's first collection seed (disjoint from "
                               "[collect]'s).", low=0, high=MAX_SEED)
    episodes_per_task: Mapping[str, int] = setting(
        {}, "task -> its corpus's demos per variant, overriding episodes for that task (e.g. "
        "fewer of a task whose simulation is slow).")

    def episodes_for(self, task: str) -> int:
        return self.episodes_per_task.get(task, self.episodes)


@dataclass(frozen=True)
class TrainTable(StageTable):
    MAIN = ("steps",)
    PLURALS: ClassVar[Mapping[str, str]] = {"policies": "policy", "variants": "variant", "seeds": "seed"}
    policies: tuple[str, ...] = setting((), "Backbones, each trained.")
    variants: tuple[str, ...] = setting((), "Variants, each trained.")
    seeds: tuple[int, ...] = setting((), "Training seeds; default: the recipe's seed.")
    from_scratch: bool = setting(False, "With [pretrain]: do not start from the base model.")
    seeds_per_variant: Mapping[str, tuple[int, ...]] = setting(
        {}, "variant -> its training seeds, overriding seeds for that variant (e.g. 3 "
        "seeds for the headline comparison only).", low=0, high=MAX_SEED)
    policies_per_variant: Mapping[str, tuple[str, ...]] = setting(
        {}, "variant -> the backbones it is trained on (default: every policy), e.g. the "
        "ablation's +VIB row on the pi0-style backbone only.")
    seeds_per_task: Mapping[str, tuple[int, ...]] = setting(
        {}, "task -> its training seeds for every variant, overriding seeds and "
        "seeds_per_variant for that task (e.g. one seed of a task whose trials are slow).",
        low=0, high=MAX_SEED)
    variants_per_task: Mapping[str, tuple[str, ...]] = setting(
        {}, "task -> the variants trained for it (default: every variant), e.g. only base, "
        "+VIB and CRAFT for a task whose trials are slow.")
    options_per_variant: Mapping[str, Any] = setting(
        {}, "variant -> training settings of its own, over [train.options] (e.g. { factr = { "
        "encoder = \"train\" } }: FACTR blurs images, so it cannot read cached features); "
        "a key \"policy/variant\" holds that backbone's own, over the variant's (e.g. { "
        "\"diffusion/craft\" = { lambda_calibrate = 0.1 } }: a curriculum chosen per "
        "backbone, leaving the other variants' trainings as they are); a run's settings win "
        "over them.")
    runs: Mapping[str, Any] = setting(
        {}, "name -> training settings of one run, over [train.options] and the main keys "
        "(e.g. { joint = { action_mode = \"relative\" }, long = { steps = 20000 } }): every "
        "policy, variant and seed is trained once per run, so one recipe holds an ablation; "
        "a run's `pretrain` table gives it a base of its own (pretraining settings over "
        "[pretrain.options], e.g. { pretrain = { keypoint_stride = 16 } }); a fine-tune takes "
        "its base's action space and shapes. Default: one run.")
    grid: Mapping[str, Any] = setting(
        {}, "setting -> the values it takes: every combination is a run of its own (each of "
        "`runs` once per combination), named by its values, e.g. { lambda_calibrate = [0.01, "
        "0.1, 1.0], t_decay_fraction = [0.1, 0.3] }: six runs; the report tells them apart "
        "(craft_cli/recipe_grid.py).")
    grid_variants: tuple[str, ...] = setting(
        (), "The variants the grid trains (default: every variant); the others once per run.")
    workers: int = setting(
        1, "Trainings run at once, each in a process of its own on one thread (not in the "
        "key): on a CPU, frozen-encoder fine-tunes gain more from a core each than from two "
        "threads each.", low=1, high=64)

    def options_for(self, variant: str, policy: str = "") -> dict[str, Any]:
        """[train.options] with ``variant``'s own settings over them, and those of
        ``policy/variant`` over both."""
        return {**self.options, **self.options_per_variant.get(variant, {}),
                **self.options_per_variant.get(f"{policy}/{variant}", {})}

    def seeds_for(self, variant: str, task: str | None = None) -> tuple[int, ...]:
        if task is not None and task in self.seeds_per_task:
            return self.seeds_per_task[task]
        return self.seeds_per_variant.get(variant, self.seeds)

    def runs_for(self, variant: str) -> list[tuple[str, dict[str, Any], str]]:
        """(run name, its training settings, the run whose base it takes) of every run
        ``variant`` trains: ``runs`` (or one unnamed run), each once per grid combination."""
        return grid_runs(self.runs, self.grid, self.grid_variants, variant)

    def trains(self, policy: str, variant: str, task: str | None = None) -> bool:
        if task is not None and variant not in self.variants_per_task.get(task, (variant,)):
            return False
        return policy in self.policies_per_variant.get(variant, (policy,))


@dataclass(frozen=True)
class EvalTable(StageTable):
    MAIN = ("trials", "seed")
    PLURALS: ClassVar[Mapping[str, str]] = {"variants": "variant"}
    variants: tuple[str, ...] = setting((), "Scene variants, each evaluated on the tasks that "
                                        "have it.")
    snapshots: bool = setting(
        False, "Also roll out, on the validation scenes (nominal variant), every policy a "
        "training run kept along the way ([train.options] snapshots = true): the points of its "
        "learning curve, beside its final policy's.")
    splits: tuple[str, ...] = setting(
        ("eval",), "Scene splits rolled out: eval (held-out scenes, reported), valid "
        "(held-out scenes from seed 5000, to choose settings on) and/or train (the training "
        "demonstrations' own scenes): 'cannot fit' vs 'cannot generalise'.", choices=SPLITS)
    diagnostic_seeds: tuple[int, ...] | None = setting(
        None, "The training seeds whose runs are also rolled out on the splits beside eval "
        "and along their learning curves, and filmed (e.g. [0]: the other seeds' runs on the "
        "eval split only, where a comparison over seeds needs them, and unless "
        "[eval.options] sets videos, unfilmed); default: every seed.", low=0, high=MAX_SEED)
    policies_per_variant: Mapping[str, tuple[str, ...]] = setting(
        {}, "eval variant -> the backbones evaluated on it (default: every trained "
        "policy), e.g. OOD trials for the pi0-style backbone only, as in the paper's Table II.")
    runtime: Runtime = field(default_factory=Runtime)

    def diagnoses(self, seed: int) -> bool:
        """Whether a run of training seed ``seed`` gets the splits beside eval and its curve."""
        return self.diagnostic_seeds is None or seed in self.diagnostic_seeds

    def evaluates(self, variant: str, policy: str) -> bool:
        return policy in self.policies_per_variant.get(variant, (policy,))


@dataclass(frozen=True)
class Recipe:
    """A validated recipe; ``source`` is the file it came from (for messages)."""

    source: str
    name: str
    seed: int
    collect: CollectTable
    convert: ConvertTable = field(default_factory=ConvertTable)
    train: TrainTable = field(default_factory=TrainTable)
    pretrain: PretrainTable = field(default_factory=PretrainTable)
    eval: EvalTable = field(default_factory=EvalTable)
    report: ReportTable = field(default_factory=ReportTable)


# the recipe's tables, each named for its stage, in the order of Recipe's fields
TABLES: dict[str, type[StageTable]] = {
    name: hint for name, hint in typing.get_type_hints(Recipe).items()
    if isinstance(hint, type) and issubclass(hint, StageTable)}


def read_table(source: str, name: str, data: Any) -> tuple[Table, dict[str, Any]]:
    """The table ``name`` read: (the reader, its own keys and ``values``/``options``)."""
    cls = TABLES[name]
    config, main, plurals = STAGES[name].config_cls, cls.MAIN, cls.PLURALS
    runtime = "runtime" in {f.name for f in fields(cls)}  # their keys include Runtime's
    allowed = [*keys_of(cls), *config_keys(config, main), "options"]
    allowed += [p for p in plurals.values() if p not in allowed]
    if runtime:
        allowed += keys_of(Runtime)
    table = Table(source, name, data, allowed)
    own = table.read(cls, plurals, config)  # a plural's singular is the config's field
    if runtime:
        own["runtime"] = Runtime(**table.read(Runtime))
    options = table.data.get("options", {})
    if not isinstance(options, Mapping):
        raise table.error(f"{table.where('options')} must be a table")
    return table, {**own, "values": table.values(config, main), "options": dict(options)}


def parse_recipe(text: str, source: str = "<recipe>", default_name: str = "recipe") -> Recipe:
    """Parse and validate recipe TOML text (``source`` names it in messages)."""
    return recipe_from_data(read_toml(text, source), source, default_name)


def recipe_from_data(data: Mapping[str, Any], source: str = "<recipe>",
                     default_name: str = "recipe") -> Recipe:
    """Validate a recipe's TOML data (a suite's, with ``include``, is read by
    :mod:`craft_cli.recipe_suite`)."""
    if "include" in data:  # craft_cli.recipe_suite reads it
        raise BadInput(f"recipe {source}: 'include' makes it a suite of recipes, which "
                       "`craft run` reads; not a recipe here")
    top = Table(source, "", data, [*keys_of(Top), *TABLES])
    head = Top(**top.read(Top))
    if "collect" not in data:
        raise top.error("missing table [collect] (it needs at least 'task')")
    tables = {name: read_table(source, name, data.get(name, {})) for name in TABLES}
    seeded = {name: {"seed": head.seed, **kw["values"]} for name, (_, kw) in tables.items()
              if name in ("collect", "convert", "pretrain")}

    c, ckw = tables["collect"]
    if not ckw.get("tasks"):
        raise c.error("missing key 'task' (or 'tasks') in [collect]")
    collect = CollectTable(**{**ckw, "values": seeded["collect"]})
    convert = ConvertTable(**{**tables["convert"][1], "values": seeded["convert"]})

    t, tkw = tables["train"]
    train = TrainTable(**{**tkw, "policies": tkw.get("policies") or (default(TrainConfig, "policy"),),
                          "variants": tkw.get("variants") or (default(TrainConfig, "variant"),),
                          "seeds": tkw.get("seeds") or (head.seed,)})
    t.per_variant("seeds_per_variant", train.seeds_per_variant, train.variants,
                  "[train] variants")
    t.per_variant("policies_per_variant", train.policies_per_variant, train.variants,
                  "[train] variants")
    _policies_known(t, train.policies_per_variant, train.policies)

    t.per_variant("seeds_per_task", train.seeds_per_task, collect.tasks, "[collect] tasks")
    t.per_variant("variants_per_task", train.variants_per_task, collect.tasks, "[collect] tasks")
    for task, names in train.variants_per_task.items():
        unknown = [v for v in names if v not in train.variants]
        if unknown:
            raise t.error(f"{t.where('variants_per_task')}: '{task}' names "
                          f"{', '.join(unknown)}, not in [train] variants "
                          f"({', '.join(train.variants)})")

    pairs = tuple(f"{p}/{v}" for p in train.policies for v in train.variants)
    t.per_variant("options_per_variant", train.options_per_variant, train.variants + pairs,
                  "[train] variants, or policy/variant of [train] policies and variants")
    for name, opts in train.options_per_variant.items():
        if not isinstance(opts, Mapping):
            raise t.error(f"{t.where('options_per_variant')}: '{name}' must be a table of "
                          f"training settings, got {type_name(opts)}")
    check_grid(t, train.grid, train.grid_variants, train.variants)
    for name, run in train.runs.items():
        if not isinstance(run, Mapping):
            raise t.error(f"{t.where('runs')}: '{name}' must be a table of training settings, "
                          f"got {type_name(run)}")
        if "pretrain" in run and not isinstance(run["pretrain"], Mapping):
            raise t.error(f"[train] runs.{name}.pretrain must be a table of pretraining "
                          f"settings (its base's, over [pretrain.options]), got "
                          f"{type_name(run['pretrain'])}")
        if "pretrain" in run and "pretrain" not in data:
            raise t.error(f"[train] runs.{name}.pretrain: a base of its own needs a "
                          f"[pretrain] table (its corpus and budget)")

    p, pkw = tables["pretrain"]
    pretrain = PretrainTable(**{**pkw, "values": seeded["pretrain"], "enabled": "pretrain" in data})
    for name, n in pretrain.episodes_per_task.items():  # a table of integers: checked here
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise p.error(f"{p.where('episodes_per_task')}: '{name}' must be an integer >= 1, "
                          f"got {n!r}")
    if pretrain.episodes_per_task and not pretrain.episodes:
        raise p.error(f"{p.where('episodes_per_task')} needs a corpus of its own: set "
                      f"{p.where('episodes')} too")
    p.per_variant("episodes_per_task", pretrain.episodes_per_task,
                  pretrain.tasks or collect.tasks, "the corpus's tasks")
    if not pretrain.episodes:  # pretraining on the fine-tuning datasets: [collect]'s tasks
        p.per_variant("tasks", {name: None for name in pretrain.tasks}, collect.tasks,
                      "[collect] tasks (without 'episodes' the corpus is the fine-tuning "
                      "datasets)")
    if pretrain.episodes:
        first = collect.values["seed"]
        fine_tuning = range(first, first + collect.values.get(
            "episodes", default(CollectConfig, "episodes")))
        most = max([pretrain.episodes, *pretrain.episodes_per_task.values()])
        corpus = range(pretrain.corpus_seed, pretrain.corpus_seed + most)
        if corpus.start < fine_tuning.stop and fine_tuning.start < corpus.stop:
            raise p.error(f"{p.where('corpus_seed')}: the corpus's seeds {corpus.start}–"
                          f"{corpus.stop - 1} overlap the fine-tuning demos' {fine_tuning.start}–"
                          f"{fine_tuning.stop - 1}; the base must not have seen them")

    e, ekw = tables["eval"]
    evaluate = EvalTable(**{**ekw, "variants": ekw.get("variants")
                            or (default(EvalConfig, "variant"),)})
    e.per_variant("policies_per_variant", evaluate.policies_per_variant, evaluate.variants,
                  "[eval] variants")
    _policies_known(e, evaluate.policies_per_variant, train.policies)
    trained = {*train.seeds, *(s for v in train.seeds_per_variant.values() for s in v),
               *(s for v in train.seeds_per_task.values() for s in v)}
    for seed in evaluate.diagnostic_seeds or ():
        if seed not in trained:
            raise e.error(f"{e.where('diagnostic_seeds')} names seed {seed}, which no run "
                          f"trains (seeds: {', '.join(map(str, sorted(trained)))})")

    return Recipe(source=source, name=head.name or default_name, seed=head.seed,
                  collect=collect, convert=convert, train=train, pretrain=pretrain,
                  eval=evaluate, report=ReportTable(**tables["report"][1]))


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
    return parse_recipe(read_recipe_file(path), source=str(path), default_name=path.stem)
