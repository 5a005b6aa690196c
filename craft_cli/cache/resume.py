"""What ``craft run`` does with the partial work a killed stage left in its work directory.

- ``train`` and ``pretrain`` resume from their last periodic checkpoint: the pipeline passes
  ``resume=True`` whenever the step's work dir exists (:func:`runtime_for`);
- ``collect`` always keeps its finished episodes and records only the missing ones;
- the other stages start over in the same work dir.

:func:`work_note` says which, for ``craft run --dry-run`` (the "reason" column).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stages.common.stage import Stage

_STEP = re.compile(r"^step_(\d+)$")


def runtime_for(stage: Stage, work: Path, runtime: Mapping[str, Any]) -> dict[str, Any]:
    """``runtime`` plus ``resume=True`` for a resuming stage whose work dir exists."""
    out = dict(runtime)
    if stage.resumes and work.is_dir():
        out["resume"] = True
    return out


def last_checkpoint(work: Path, checkpoints: str = "checkpoints") -> int | None:
    """The step of the newest periodic checkpoint in a train work dir's ``checkpoints`` folder
    (``checkpoints/step_<n>/``; None: there is none)."""
    steps = [int(m.group(1)) for p in (work / checkpoints).glob("step_*")
             if p.is_dir() and (m := _STEP.match(p.name))]
    return max(steps) if steps else None


def work_note(stage: Stage, work: Path) -> str:
    """What a run of ``stage`` will do with the partial work in ``work``."""
    if stage.resumes:
        step = last_checkpoint(work, stage.checkpoints)
        if step is None:
            return "partial work without a checkpoint yet: starts over"
        return f"resumes from its checkpoint at step {step}"
    if stage.name == "collect":
        episodes = [p for p in (work / "episodes").glob("episode_*.h5") if p.is_file()]
        return f"resumes: keeps {len(episodes)} finished episode(s)"
    return "partial work: starts over"
