"""The task registry: ``get_task(name)``; ``TASKS`` maps every name to its task."""

from __future__ import annotations

from stages.errors import UnknownName
from stages.tasks.base import Operator, OperatorCommand, OperatorView, Task
from stages.tasks.shaft_in_hole import ShaftInHole

TASKS: dict[str, Task] = {task.name: task for task in (ShaftInHole(),)}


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
