"""Several rollouts in lockstep, their predictions made as one batch.

A trial's prediction at batch 1 is mostly fixed cost (a flow policy's ten Euler steps through a
small transformer cost little more for eight rows than for one), so ``craft eval`` rolls
``batch_size`` trials out together: each in a thread of its own, running
:func:`stages.sim.rollout.rollout` unchanged, and each thread's planner hands its request to a
:class:`Lockstep`, which makes the predictions once every live rollout waits for one. One
thread runs at a time (they pass a baton, the condition's lock), so a worker still uses one
core, and the order in which the threads run changes nothing: each rollout has its own env
and its own policy state, and a batch's rows are independent
(:func:`stages.policy.checkpoint.predict_batch`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

R = TypeVar("R")


class Aborted(RuntimeError):
    """Raised in a rollout's planner when another rollout of its group has failed."""


class Lockstep:
    """Gathers the requests of ``n`` rollouts into batches.

    ``predict(indices, requests)`` -> one answer per request; it is called with the requests of
    every live rollout (by rollout index, ascending) once each of them waits in :meth:`ask`.
    ``pause()`` runs in a thread each time it hands the baton on (e.g. to release the OpenGL
    context current in it, which another thread's env will make current next).
    """

    def __init__(self, n: int, predict: Callable[[list[int], list[Any]], Sequence[Any]],
                 pause: Callable[[], None] = lambda: None):
        self._predict, self._pause = predict, pause
        self._baton = threading.Condition()
        self._live = set(range(n))
        self._asked: dict[int, Any] = {}
        self._answers: dict[int, Any] = {}
        self._failure: BaseException | None = None

    def ask(self, i: int, request: Any) -> Any:
        """Rollout ``i``'s request -> its answer, once the batch it joins is made (holding the
        baton; it waits without it)."""
        self._asked[i] = request
        self._serve()
        while i not in self._answers:
            if self._failure is not None:
                raise Aborted("another trial of this batch failed")
            self._pause()
            self._baton.wait()
        answer = self._answers.pop(i)
        if isinstance(answer, BaseException):
            raise answer
        return answer

    def _serve(self) -> None:
        """Make the batch if every live rollout has asked."""
        if self._failure is not None or not self._asked or set(self._asked) != self._live:
            return
        indices = sorted(self._asked)
        requests = [self._asked.pop(i) for i in indices]
        try:
            answers: Sequence[Any] = self._predict(indices, requests)
        except Exception as e:  # noqa: BLE001 - every rollout of the batch raises it
            answers = [e] * len(indices)
        self._answers.update(zip(indices, answers))
        self._baton.notify_all()

    def run(self, bodies: Sequence[Callable[[], R]]) -> list[R]:
        """Run ``bodies[i]`` (rollout i, which calls :meth:`ask` with its own ``i``) each in a
        thread, one at a time; -> their results in order. The first exception is raised after
        every thread has ended (the others are aborted at their next request)."""
        results: list[Any] = [None] * len(bodies)

        def thread(i: int) -> None:
            with self._baton:
                try:
                    results[i] = bodies[i]()
                except BaseException as e:  # noqa: BLE001 - re-raised by run
                    if self._failure is None:
                        self._failure = e
                finally:
                    self._pause()
                    self._live.discard(i)
                    self._asked.pop(i, None)
                    self._serve()  # the rollouts still waiting may now make a batch
                    self._baton.notify_all()

        threads = [threading.Thread(target=thread, args=(i,), daemon=True)
                   for i in range(len(bodies))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if self._failure is not None:
            raise self._failure
        return results


def lockstep(bodies: Sequence[Callable[[Callable[[Any], Any]], R]],
             predict: Callable[[list[int], list[Any]], Sequence[Any]],
             pause: Callable[[], None] = lambda: None) -> list[R]:
    """Run rollout bodies in lockstep: ``bodies[i](ask)`` gets its own ``ask(request) ->
    answer``; -> their results in order. One body runs alone, in this thread. ``pause``: as
    :class:`Lockstep`'s; it runs here too before the threads start."""
    if len(bodies) == 1:
        return [bodies[0](lambda request: predict([0], [request])[0])]
    pause()
    group = Lockstep(len(bodies), predict, pause)
    return group.run([(lambda i=i: bodies[i](lambda request: group.ask(i, request)))
                      for i in range(len(bodies))])
