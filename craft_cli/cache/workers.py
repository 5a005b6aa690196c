"""Steps of a plan run at once, each in a process of its own (``[train] workers = N``).

On a CPU a frozen-encoder fine-tune is a stream of small matrix products that a second
thread barely speeds up (``benchmarks/train_throughput.py --threads 2``), so N trainings on a
core each finish sooner than N trainings one after another on every core. Each step runs
through the same cache (``Cache.run``: a lock per key, an artifact published whole), its
progress and the cache's notes forwarded to the parent's reporter through a queue.
Processes are spawned (no forked torch or MuJoCo state) and started on the first batch.

They start with ``OMP_WAIT_POLICY=PASSIVE`` unless the user's environment sets it
(:func:`passive_waits`): steps side by side share the cores, and OpenMP threads that spin while
they wait (the default) take the cores from the threads they wait for. On 2 cores, two
trainings at once on 2 threads each (``craft run --jobs 2``) took 632 ms a step with a frozen
encoder under the default and 32 ms so, 1188 and 189 ms with the encoders learning
(``benchmarks/train_workers.py``); a training alone runs as fast either way, and its weights
are the same bytes (the policy changes how threads wait, not how work is split).
"""

from __future__ import annotations

import multiprocessing
import os
import queue
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

from stages.common.backends import _die_with_parent
from stages.common.errors import BadInput, CraftError, StageFailed

if TYPE_CHECKING:
    from craft_cli.cache.store import Cache

_QUEUE: Any = None  # the worker process's end of the parent's message queue
WAIT_POLICY = "OMP_WAIT_POLICY"


@contextmanager
def passive_waits() -> Iterator[None]:
    """Within the block, processes started get ``OMP_WAIT_POLICY=PASSIVE`` (OpenMP threads
    that wait sleep instead of spinning) unless the environment sets the variable already.
    It must be there when a process loads torch's OpenMP runtime, so it goes into the
    environment they inherit; the parent's own, loaded already, does not change."""
    if WAIT_POLICY in os.environ:
        yield
        return
    os.environ[WAIT_POLICY] = "PASSIVE"
    try:
        yield
    finally:
        os.environ.pop(WAIT_POLICY, None)


def _init(parent: int, messages: Any) -> None:
    """Worker initializer: die with the parent (a killed ``craft run`` leaves no training
    behind, as collect's and eval's workers), then keep the queue."""
    global _QUEUE
    _QUEUE = messages
    _die_with_parent(parent, None)


def _run_step(root: str, step_id: str, args: tuple, kwargs: dict) -> tuple[str, Any]:
    """In a worker: ``Cache(root).run(*args, **kwargs)``; -> ("ok", outcome) or, for an error
    of craft's own, ("error", (exit code, message)) (its class need not pickle)."""
    from craft_cli.cache.store import Cache

    def note(message: str) -> None:
        _QUEUE.put((step_id, "note", message))

    def progress(done: int, total: int, description: str = "") -> None:
        _QUEUE.put((step_id, "progress", (done, total, description)))

    try:
        return "ok", Cache(root, log=note).run(*args, progress=progress, **kwargs)
    except CraftError as exc:
        return "error", (exc.exit_code, str(exc))


class StepPool:
    """Up to ``size`` worker processes (none until a batch of two or more arrives)."""

    def __init__(self, size: int):
        self.size = size
        self._pool: ProcessPoolExecutor | None = None
        self._messages: Any = None
        self._running: dict[Future, Any] = {}
        self._updates: dict[str, Any] = {}

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=exc_type is None, cancel_futures=True)

    def _start(self) -> ProcessPoolExecutor:
        if self._pool is None:
            ctx = multiprocessing.get_context("spawn")
            self._messages = ctx.Queue()
            self._pool = ProcessPoolExecutor(self.size, mp_context=ctx, initializer=_init,
                                             initargs=(os.getpid(), self._messages))
        return self._pool

    def run(self, cache: Cache, steps: list, calls: list[tuple[tuple, dict]],
            reporter: Any) -> list:
        """Run ``cache.run(*args, **kwargs)`` of every (args, kwargs) of ``calls`` at once;
        -> their outcomes in the order of ``steps``. The reporter hears each step's progress
        and its end as it happens; when one fails, the others still finish (and are cached),
        then its error is raised."""
        for step, call in zip(steps, calls):
            self.submit(cache, step, call, reporter)
        outcomes: dict[str, Any] = {}
        failure: CraftError | None = None
        while self.running:
            for step, outcome, error in self.finished(cache, reporter):
                if error is None:
                    outcomes[step.id] = outcome
                elif failure is None:
                    failure = error
        if failure is not None:
            raise failure
        return [outcomes[s.id] for s in steps]

    def submit(self, cache: Cache, step: Any, call: tuple[tuple, dict], reporter: Any) -> None:
        """Start ``cache.run(*args, **kwargs)`` of ``call`` for ``step`` in a worker."""
        args, kwargs = call
        self._updates[step.id] = reporter.progress(step)
        with passive_waits():  # the executor starts its processes as steps are submitted
            future = self._start().submit(_run_step, str(Path(cache.root)), step.id, args,
                                          kwargs)
        self._running[future] = step

    @property
    def running(self) -> list:
        """The steps started and not yet finished."""
        return list(self._running.values())

    def finished(self, cache: Cache, reporter: Any, timeout: float = 0.2) -> list:
        """Wait up to ``timeout`` s for a step to end; -> (step, outcome, None) or (step, None,
        its error) of each that did. The reporter hears progress meanwhile and each success."""
        done, _ = wait(set(self._running), timeout=timeout, return_when=FIRST_COMPLETED)
        self._drain(cache)
        out: list[tuple[Any, Any, CraftError | None]] = []
        for future in done:
            step = self._running.pop(future)
            status, value = future.result()
            self._drain(cache)  # its last progress first, then its end
            self._updates.pop(step.id, None)
            if status == "ok":
                reporter.done(step, value)
                out.append((step, value, None))
            else:
                code, message = value
                out.append((step, None,
                            (BadInput if code == BadInput.exit_code else StageFailed)(message)))
        return out

    def _drain(self, cache: Cache) -> None:
        """Hand the queued notes to the cache's log and progress to its step's callback."""
        while True:
            try:
                step_id, kind, payload = self._messages.get_nowait()
            except queue.Empty:
                return
            if kind == "note":
                cache.log(payload)
            elif self._updates.get(step_id) is not None:
                self._updates[step_id](*payload)
