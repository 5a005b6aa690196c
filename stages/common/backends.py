"""Where independent, seeded jobs (eval trials, collection episodes) run.

``map_jobs(fn, jobs, ...)`` yields ``fn(job)`` for every job, in the jobs' order, whatever the
backend:

- ``local``: in this process (``workers`` <= 1) or a ``ProcessPoolExecutor`` of ``workers``
  (spawned processes);
- ``dask``: on a Dask cluster, ``distributed.Client(scheduler)`` (e.g. ``tcp://host:8786``; a
  cluster made by dask-jobqueue or dask-kubernetes reaches SLURM or Kubernetes). With no
  scheduler a ``LocalCluster`` of ``workers`` processes bound to 127.0.0.1 is started for the run.
  Dask is an optional extra: ``pip install 'craft[dask]'``.

Every job carries its own seed, so the outcomes do not depend on the backend. The backend and
the scheduler are runtime choices, never part of a cache key. Local worker processes die with
the process that started them (:func:`_die_with_parent`): a killed stage leaves no worker
writing into its work directory after the cache's lock is gone.
"""

from __future__ import annotations

import ctypes
import functools
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from stages.common.errors import BadInput
from stages.common.settings import check, setting

BACKENDS = ("local", "dask")
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx", "inproc")
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_WATCH_S = 0.2  # [s] how often a worker looks for its parent where prctl is not available


@dataclass(frozen=True)
class Runtime:
    """Where a stage's jobs run (collect's episodes, eval's trials): never in a cache key."""

    workers: int = setting(1, "Parallel processes (not in the key).", low=1, high=256)
    backend: str = setting("local", "Where jobs run: local (worker processes) or dask (a Dask "
                           "cluster; optional extra).", choices=BACKENDS)
    scheduler: str | None = setting(
        None, "Dask scheduler address (e.g. tcp://host:8786); with backend dask and none "
        "given, a local cluster of `workers` processes on 127.0.0.1.")

    def __post_init__(self) -> None:
        check(self, "runtime")
        check_backend(self.backend, self.scheduler)

    def kwargs(self) -> dict[str, Any]:
        """The stage's runtime keywords: workers, and backend/scheduler unless the defaults."""
        out: dict[str, Any] = {"workers": self.workers}
        if self.backend != "local":
            out["backend"] = self.backend
        if self.scheduler:
            out["scheduler"] = self.scheduler
        return out


def check_backend(backend: str, scheduler: str | None) -> None:
    """BadInput for an unknown backend, a scheduler without the dask backend, or a scheduler
    address that is not ``SCHEME://HOST:PORT``."""
    if backend not in BACKENDS:
        raise BadInput(f"unknown backend {backend!r}; known: {', '.join(BACKENDS)}")
    if scheduler and backend != "dask":
        raise BadInput("--scheduler needs --backend dask")
    if scheduler:
        check_scheduler(scheduler)


def check_scheduler(address: str) -> None:
    """BadInput unless ``address`` is a Dask scheduler address, e.g. ``tcp://host:8786``."""
    what = f"scheduler address {address!r}"
    if not isinstance(address, str) or "://" not in address:
        raise BadInput(f"{what}: expected SCHEME://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    parts = urlsplit(address)
    if parts.scheme not in SCHEDULER_SCHEMES:
        raise BadInput(f"{what}: unknown scheme {parts.scheme!r}; known: "
                       f"{', '.join(SCHEDULER_SCHEMES)}")
    if parts.scheme == "inproc":
        return
    try:
        port = parts.port
    except ValueError:
        port = -1
    if not parts.hostname or port is None or not 0 < port < 65536 or parts.path not in ("", "/") \
            or parts.query or parts.fragment:
        raise BadInput(f"{what}: expected {parts.scheme}://HOST:PORT with a port in 1-65535")


def _die_with_parent(parent: int, init: Callable[[], None] | None) -> None:
    """Worker initializer: the kernel kills this process when its parent dies (Linux
    ``PR_SET_PDEATHSIG``), a watcher thread too wherever that is not available; then ``init``."""
    armed = False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        armed = libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)
    if not armed:
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(_WATCH_S)
            os._exit(1)

        threading.Thread(target=watch, daemon=True, name="parent-watch").start()
    if init is not None:
        init()


def _with_init(init: Callable[[], None] | None, fn: Callable[[Any], Any], job: Any) -> Any:
    if init is not None:
        init()
    return fn(job)


def map_jobs(fn: Callable[[Any], Any], jobs: Iterable[Any], runtime: Runtime | None = None,
             initializer: Callable[[], None] | None = None) -> Iterator[Any]:
    """``fn(job)`` for each job, yielded in order as they finish in order, where ``runtime``
    says (local processes by default).

    ``fn`` and ``initializer`` must be importable module-level functions (they travel to worker
    processes by reference); ``initializer`` runs once per local worker process, and before each
    job on dask (it must be cheap and idempotent).
    """
    runtime = runtime or Runtime()
    workers, scheduler = runtime.workers, runtime.scheduler
    jobs = list(jobs)
    if runtime.backend == "dask":
        yield from _dask_map(fn, jobs, workers, scheduler, initializer)
    elif workers > 1 and len(jobs) > 1:
        # spawn, not fork: a process that has already run torch (threads, OpenMP) can
        # deadlock in forked children
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=context,
                                 initializer=_die_with_parent,
                                 initargs=(os.getpid(), initializer)) as pool:
            yield from pool.map(fn, jobs)
    else:
        for job in jobs:
            yield fn(job)


def _dask_map(fn, jobs, workers, scheduler, initializer) -> Iterator[Any]:
    try:
        from distributed import Client, LocalCluster
    except ModuleNotFoundError:
        raise BadInput("the dask backend needs the optional extra: "
                       "pip install 'dask[distributed]>=2024' (or craft[dask])") from None
    cluster = None
    try:
        if scheduler:
            client = Client(scheduler)
        else:
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                                   host="127.0.0.1", dashboard_address=None, processes=True)
            client = Client(cluster)
    except (OSError, TimeoutError) as exc:
        raise BadInput(f"cannot reach the dask scheduler {scheduler!r}: {exc}") from None
    try:
        task = functools.partial(_with_init, initializer, fn)
        futures = client.map(task, jobs, pure=False)
        for future in futures:
            yield future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
