"""What a stage is to the pipeline, declared once by the stage's own module.

    STAGE = Stage("train", TrainConfig, run, inputs=("dataset",), resumes=True, ...)

``stages.registry.STAGES`` lists every module's declaration; the cache, ``craft run``, resume,
the recipe's tables and the layer test read them from there (the one list of stages).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

Reuse = Callable[[Any, Path, Sequence[tuple[Path, Mapping[str, Any]]]], str]


@dataclass(frozen=True)
class Stage:
    """A stage: its name, config dataclass and ``run(config, inputs, out_dir, progress, **rt)``.

    inputs: the names of its input artifacts ("datasets" and "results" take a list);
    resumes: ``run(..., resume=True)`` continues a killed run from the periodic checkpoints in
    its work dir's ``checkpoints`` folder (else a killed run starts over, collect excepted: it
    keeps its finished episodes); live_logs: the files of its work dir a person can watch while
    it runs, given the runtime switches (e.g. a TensorBoard folder with ``logger``); reuse:
    ``reuse(config, work_dir, done)`` puts into a new run's work dir what finished artifacts of
    the same code and inputs (``done``: (directory, config as JSON) pairs) already hold of it,
    e.g. collect's episodes of the same seeds; it returns what it reused, in words ("" for
    nothing); makes_policy: its artifact is a policy (a checkpoint ``craft eval`` and ``craft
    export policy`` take).
    """

    name: str
    config_cls: type
    run: Callable[..., Any]
    inputs: tuple[str, ...] = ()
    resumes: bool = False
    checkpoints: str = ""
    live_logs: Callable[[Mapping[str, Any]], tuple[str, ...]] | None = None
    reuse: Reuse | None = None
    makes_policy: bool = False
    schema_version: int | str = 1

    @property
    def module(self) -> str:
        """The module its ``run`` lives in: what its cache key's code digest starts from."""
        return self.run.__module__

    def logs(self, runtime: Mapping[str, Any]) -> tuple[str, ...]:
        """The live logs of a run with ``runtime`` (none unless the stage declares them)."""
        return tuple(self.live_logs(runtime)) if self.live_logs is not None else ()
