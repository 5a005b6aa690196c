"""A suite: several recipes run as one, with settings laid over each, and one report.

A recipe file with a top-level ``include`` is a suite::

    name = "protocol"
    include = ["fit_96.toml", "fit_flip_carton.toml"]   # paths relative to this file
    [train]                      # laid over every included recipe's [train]
    variants = ["base", "craft"]
    seeds = [0, 1, 2]
    [train.options]              # merged key by key into theirs
    lambda_calibrate = 0.1
    [report]                     # the suite's one report, over every part's results
    title = "..."

Each included recipe (a *part*) keeps what makes it fit its task (cameras, corpus, budgets);
the suite's tables are laid over it before it is read, so a part is checked exactly as a
recipe is, its messages naming both files. The overlay: a key the suite sets in a table
replaces the part's key of that table, whatever it holds (a list, an inline table such as
``policies_per_variant``), and ``[<stage>.options]`` merge key by key; the top-level ``seed``
replaces the part's. The parts' own [report] tables are not used. A suite may include a
suite: that one keeps its own tables (this one's are laid over the recipes it names itself),
and its parts go by its name (``protocol_grid/fit_96``), its report unused.

The parts' plans are joined: a step of two parts with the same key is one step (a shared
collection runs once); two different steps of the same name (every part's ``pretrain flow``)
are told apart by their part's name (``pretrain flow [fit_96]``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from craft_cli import planning, plans
from craft_cli.plans import Plan, StageLoader, Step, make_config
from craft_cli.recipe import (
    TABLES,
    Recipe,
    ReportTable,
    read_table,
    recipe_from_data,
)
from craft_cli.recipe_table import Table, read_recipe_file, read_toml
from stages.common.errors import BadInput
from stages.common.settings import MAX_SEED, setting

MERGED = "options"  # the sub-table of a stage's table merged key by key
NOT_LAID = ("report",)  # the suite's own: not laid over the parts


@dataclass(frozen=True)
class SuiteTop:
    """A suite's top-level keys (its tables aside)."""

    name: str | None = setting(None, "The report's name; default: the file's stem.")
    include: tuple[str, ...] = setting((), "The recipes run together (paths relative to the "
                                       "suite's file); the suite's tables are laid over each.")
    seed: int | None = setting(None, "Replaces each part's top-level seed.", low=0,
                               high=MAX_SEED)


@dataclass(frozen=True)
class Suite:
    """A validated suite: its parts read with its tables laid over them, and its report."""

    source: str
    name: str
    parts: tuple[Recipe, ...]
    report: ReportTable


def overlay(part: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``part``'s TOML data with ``over``'s tables laid over it (the module's rule)."""
    out = dict(part)
    for key, value in over.items():
        if key in NOT_LAID or key in ("name", "include"):
            continue
        if key in TABLES and isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            table = dict(out[key])
            for k, v in value.items():
                if k == MERGED and isinstance(v, Mapping) and isinstance(table.get(k), Mapping):
                    table[k] = {**table[k], **v}
                else:
                    table[k] = v
            out[key] = table
        else:
            out[key] = value
    return out


def is_suite(data: Mapping[str, Any]) -> bool:
    return "include" in data


def suite_from_data(data: Mapping[str, Any], source: str, default_name: str,
                    folder: Path, within: tuple[str, ...] = ()) -> Suite:
    """Read a suite's TOML data (``folder``: where its includes are looked up; ``within``:
    the files of the suites that include it, outermost first)."""
    top = Table(source, "", data, ["name", "include", "seed", *TABLES])
    head = SuiteTop(**top.read(SuiteTop))
    for name in TABLES:  # each table the suite lays over its parts must be a table
        if name in data and not isinstance(data[name], Mapping):
            raise top.error(f"'{name}' must be a table")
    parts: list[Recipe] = []
    seen: dict[str, str] = {}
    for entry in head.include:
        path = folder / entry
        where = f"{path} (in suite {source})"
        resolved = str(path.resolve())
        if resolved in seen:
            raise top.error(f"'include' names {entry!r} twice")
        if resolved in within:
            raise top.error(f"'include' names {entry!r}, a suite that includes this one")
        seen[resolved] = entry
        part = read_toml(_read(path, source, entry), where)
        if is_suite(part):  # a suite keeps its own tables; its parts go by its name
            inner = suite_from_data(part, str(path), Path(entry).stem, path.parent,
                                    (*within, str(Path(source).resolve())))
            parts += [replace(r, name=f"{inner.name}/{r.name}") for r in inner.parts]
            continue
        parts.append(recipe_from_data(overlay(part, data), where, Path(entry).stem))
    names = [p.name for p in parts]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise top.error(f"two included recipes share the name {twice[0]!r}: their steps "
                        "could not be told apart; give one a `name`")
    _, report = read_table(source, "report", data.get("report", {}))
    return Suite(source=source, name=head.name or default_name, parts=tuple(parts),
                 report=ReportTable(**report))


def _read(path: Path, source: str, entry: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadInput(f"recipe {source}: 'include' names {entry!r}: no such file "
                       f"({path})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"recipe {source}: 'include' names {entry!r}: cannot read: "
                       f"{exc}") from None


def load(path: Path | str) -> Recipe | Suite:
    """A recipe or a suite file, read and checked (BadInput names the file and key)."""
    path = Path(path)
    data = read_toml(read_recipe_file(path), str(path))
    if is_suite(data):
        return suite_from_data(data, str(path), path.stem, path.parent)
    return recipe_from_data(data, str(path), path.stem)


def plan(loaded: Recipe | Suite, loader: StageLoader | None = None, **kw: Any) -> Plan:
    """A recipe's plan, or a suite's: its parts' plans joined under one report."""
    if isinstance(loaded, Recipe):
        return planning.plan_recipe(loaded, loader, **kw)
    steps: list[Step] = []
    by_id: dict[str, Step] = {}
    by_key: dict[tuple[str, str], Step] = {}
    results: list[str] = []
    skipped: list[str] = []
    workers: dict[str, int] = {}
    impls: dict[str, Any] = {}
    every = tuple(t for part in loaded.parts for t in part.collect.tasks)
    for part in loaded.parts:  # an eval variant of the suite's may be one part's task's only
        sub = planning.plan_recipe(part, loader, beside=every, **kw)
        impls.update(sub.impls)
        skipped += [f"{s} [{part.name}]" for s in sub.skipped]
        for stage, n in sub.workers.items():
            workers[stage] = max(n, workers.get(stage, 1))
        renamed: dict[str, str] = {}
        for step in sub.steps[:-1]:  # its report aside
            same = by_key.get((step.stage, step.key))
            if same is not None:
                renamed[step.id] = same.id
                continue
            new = step.id if step.id not in by_id else f"{step.id} [{part.name}]"
            renamed[step.id] = new
            step.id, step.part = new, part.name
            step.inputs = {name: (renamed[ref] if isinstance(ref, str)
                                  else [renamed[r] for r in ref])
                           for name, ref in step.inputs.items()}
            steps.append(step)
            by_id[new] = by_key[(step.stage, step.key)] = step
        results += [renamed[r] for r in sub.final.inputs["results"]]
    if "report" not in impls:
        impls["report"] = (loader or plans.load_stage)("report")
    report = Step(f"report {loaded.name}", "report", make_config(
        impls["report"], loaded.report.values, loaded.report.options,
        f"recipe {loaded.source}: [report]"), inputs={"results": list(dict.fromkeys(results))})
    steps.append(report)
    planning.assign_keys([report], impls, known=by_id)
    return Plan(loaded, steps, impls, skipped, workers=workers)
