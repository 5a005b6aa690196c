"""What a stage does with the partial work a killed (or interrupted) run left in its work dir.

- the stages that declare ``resumes`` (train, pretrain) continue from their last periodic
  checkpoint: :meth:`craft_cli.cache.store.Cache.run` passes them ``resume=True`` whenever
  the key's work dir exists, for ``craft run`` and the stage commands alike;
- ``collect`` always keeps its finished episodes and records only the missing ones;
- the other stages start over in the same work dir.

:func:`work_note` says which: the line a run prints when it finds the work, and the reason
column of ``craft run --dry-run``. ``--restart`` discards the work instead.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from stages.common.stage import Stage

_STEP = re.compile(r"^step_(\d+)$")


def last_checkpoint(work: Path, checkpoints: str = "checkpoints") -> int | None:
    """The step of the newest periodic checkpoint in a train work dir's ``checkpoints`` folder
    (``checkpoints/step_<n>/``; None: there is none)."""
    steps = [int(m.group(1)) for p in (work / checkpoints).glob("step_*")
             if p.is_dir() and (m := _STEP.match(p.name))]
    return max(steps) if steps else None


def work_note(stage: Stage, work: Path, config: Any = None) -> str:
    """What a run of ``stage`` (of ``config``, when given) will do with the partial work in
    ``work``."""
    if stage.resumes:
        step = last_checkpoint(work, stage.checkpoints)
        if step is None:
            return "partial work without a checkpoint yet: starts over"
        steps = getattr(config, "steps", None)
        return f"resumes from its checkpoint at step {step}" + (f" of {steps}" if steps else "")
    if stage.name == "collect":
        episodes = [p for p in (work / "episodes").glob("episode_*.h5") if p.is_file()]
        return f"resumes: keeps {len(episodes)} finished episode(s)"
    return "partial work: starts over"
