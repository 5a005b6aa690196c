"""Every stage of the pipeline, in the order a recipe runs them: the one list of stages.

Each module declares its own :class:`stages.common.stage.Stage` (``STAGE``); this module only
gathers them. Importing it imports the stage modules, none of which imports torch, MuJoCo or
Pinocchio before its ``run`` is called.
"""

from __future__ import annotations

from stages import collect, convert, evaluate, features, pretrain, report, train
from stages.common.errors import UnknownName
from stages.common.stage import Stage

STAGES: dict[str, Stage] = {s.name: s for s in (
    collect.STAGE, convert.STAGE, pretrain.STAGE, features.STAGE, train.STAGE, evaluate.STAGE,
    report.STAGE,
)}


def get_stage(name: str) -> Stage:
    """The stage ``name``; UnknownName lists the stages."""
    if name not in STAGES:
        raise UnknownName("stage", name, STAGES)
    return STAGES[name]
