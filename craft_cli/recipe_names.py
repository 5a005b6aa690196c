"""A recipe's names checked against the task registry and the runtime backends, before any
plan is made: an unknown task or scene variant names what exists."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from craft_cli.recipe import Recipe
from stages.collect import CollectConfig
from stages.common.backends import check_backend
from stages.common.errors import BadInput
from stages.common.settings import default


def check_names(recipe: Recipe, tasks: Mapping[str, Any] | None,
                beside: tuple[str, ...] = ()) -> None:
    """Check task names and the task variants the recipe asks for against the task registry.

    ``tasks`` is the registry (name -> task with ``.variants``); None skips the check. Policy and training-variant names are checked by the
    stage configs' settings. ``beside``: the tasks of a suite's other recipes (an eval variant
    one of them has is not unknown).
    """
    for table, runtime in (("collect", recipe.collect.runtime), ("eval", recipe.eval.runtime)):
        try:
            check_backend(runtime.backend, runtime.scheduler)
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
    everywhere = (*names, *(n for n in beside if n in tasks and n not in names))
    for variant in recipe.eval.variants:  # an eval variant must exist for at least one task;
        # the pipeline evaluates each task on the variants it has and skips the others
        if any(variant in (tuple(getattr(tasks[n], "variants", ()) or ()) or (variant,))
               for n in everywhere):
            continue
        known = sorted({v for n in everywhere
                        for v in (getattr(tasks[n], "variants", ()) or ())})
        which = (f"task {names[0]!r}" if len(everywhere) == 1
                 else "any of the tasks " + ", ".join(repr(n) for n in everywhere))
        raise BadInput(f"recipe {recipe.source}: unknown variant {variant!r} in [eval] for "
                       f"{which}; known: {', '.join(known)}")
    variant = recipe.collect.values.get("variant", default(CollectConfig, "variant"))
    for name in (*names, *recipe.pretrain.tasks):
        has = tuple(getattr(tasks[name], "variants", ()) or ())
        if has and variant not in has:
            raise BadInput(f"recipe {recipe.source}: unknown variant {variant!r} in "
                           f"[collect] for task {name!r}; known: {', '.join(has)}")
