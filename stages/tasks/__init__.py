"""The task registry: ``get_task(name)``; ``TASKS`` maps every name to its task.

Each module in this package that defines ``TASK`` (a :class:`Task`) is registered; modules
whose names start with ``_`` are skipped (work in progress). Order: the paper's, then by name.
"""

from __future__ import annotations

import importlib
import pkgutil

from stages.errors import UnknownName
from stages.tasks.base import Operator, OperatorCommand, OperatorView, Task

PAPER_ORDER = ("usb_insertion", "shaft_in_hole", "flip_carton", "wipe_whiteboard",
               "roll_plasticine")


def _discover() -> dict[str, Task]:
    found: dict[str, Task] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_") or info.name == "base":
            continue
        task = getattr(importlib.import_module(f"{__name__}.{info.name}"), "TASK", None)
        if isinstance(task, Task):
            found[task.name] = task
    rank = {name: i for i, name in enumerate(PAPER_ORDER)}
    return dict(sorted(found.items(), key=lambda kv: (rank.get(kv[0], len(rank)), kv[0])))


TASKS: dict[str, Task] = _discover()


def get_task(name: str) -> Task:
    """The task called ``name``; :class:`UnknownName` lists the tasks that exist."""
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownName("task", name, TASKS) from None


def check_variant(task: Task, variant: str) -> str:
    """``variant`` if the task has it, else :class:`UnknownName` listing the task's variants."""
    if variant not in task.variants:
        raise UnknownName(f"variant of {task.name}", variant, task.variants)
    return variant


__all__ = ["TASKS", "Operator", "OperatorCommand", "OperatorView", "Task", "check_variant",
           "get_task"]
