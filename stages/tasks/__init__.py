"""The task registry: ``TASKS`` maps every task's name to it, in the paper's order.

A task is a :class:`~stages.tasks.base.Task` (the template: scene, seeded reset, peak-force
tracking, success check, metrics) with a scripted operator built on
:mod:`stages.tasks.operator`; a new task is a module here and one entry below.
"""

from __future__ import annotations

from stages.common.errors import UnknownName
from stages.tasks.base import Task
from stages.tasks.flip_carton import TASK as FLIP_CARTON
from stages.tasks.insertion import SHAFT_TASK, USB_TASK
from stages.tasks.roll_plasticine import TASK as ROLL_PLASTICINE
from stages.tasks.wipe_whiteboard import TASK as WIPE_WHITEBOARD

TASKS: dict[str, Task] = {task.name: task for task in (
    USB_TASK, SHAFT_TASK, FLIP_CARTON, WIPE_WHITEBOARD, ROLL_PLASTICINE)}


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
