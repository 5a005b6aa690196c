"""A recipe's grid of training settings: ``[train] grid = {name = [values], ...}`` makes every
combination of the values a run of its own (beside ``runs``: each run once per combination),
for the variants ``grid_variants`` names (default: every variant).

    [train]
    variants = ["base", "craft"]
    grid = { lambda_calibrate = [0.01, 0.1, 1.0], t_decay_fraction = [0.1, 0.3] }
    grid_variants = ["craft"]      # base trains once, craft six times

A combination's run is named by its values (``lambda_calibrate=0.1 t_decay_fraction=0.3``,
after the run it extends, if any); every such run is cached stages of its own, and the report
tells the runs apart by the settings that differ (its ablation table holds one row per run).
A run of the grid keeps its run's base: a grid never pretrains.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

from stages.common.settings import type_name

Run = tuple[str, dict[str, Any], str]  # (name, training settings, the run whose base it takes)


def check_grid(table: Any, grid: Mapping[str, Any], grid_variants: tuple[str, ...],
               variants: tuple[str, ...]) -> None:
    """BadInput (``table.error``) naming the key unless every grid entry is a non-empty array
    of values of a training setting and every grid variant is trained."""
    for name, values in grid.items():
        if name == "pretrain":
            raise table.error(f"{table.where('grid')}: 'pretrain' cannot be a grid's: a grid "
                              f"varies training settings (a base of its own is a run's "
                              f"`pretrain` table)")
        if not isinstance(values, (list, tuple)) or not values:
            raise table.error(f"{table.where('grid')}: '{name}' must be a non-empty array of "
                              f"its values, got {type_name(values)}")
        if len({repr(v) for v in values}) < len(values):
            raise table.error(f"{table.where('grid')}: '{name}' lists a value twice")
    if grid_variants and not grid:
        raise table.error(f"{table.where('grid_variants')} needs {table.where('grid')}")
    table.per_variant("grid_variants", {v: None for v in grid_variants}, variants,
                      "[train] variants")


def grid_runs(runs: Mapping[str, Any], grid: Mapping[str, Any], grid_variants: tuple[str, ...],
              variant: str) -> list[Run]:
    """The runs ``variant`` trains: every run of ``runs`` (or the one unnamed run), each once
    per combination of the grid's values where the grid applies to ``variant``."""
    base: list[Run] = [(name, dict(settings), name) for name, settings in runs.items()] \
        or [("", {}, "")]
    if not grid or (grid_variants and variant not in grid_variants):
        return base
    names = list(grid)
    out: list[Run] = []
    for name, settings, base_run in base:
        for values in itertools.product(*(grid[k] for k in names)):
            label = " ".join(f"{k}={v}" for k, v in zip(names, values))
            out.append((f"{name} {label}" if name else label,
                        {**settings, **dict(zip(names, values))}, base_run))
    return out
