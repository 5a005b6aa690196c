"""Helpers of tests/test_faults.py (child processes import them too): tiny fake stages, craft
in this process or a child one, a worker job that keeps writing, process inspection from /proc."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from stages.common.stage import Stage

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


@dataclass(frozen=True)
class Cfg:
    n: int = 3
    name: str = "a"


def files_stage(config: Cfg, inputs, out_dir: Path, progress=None, **runtime) -> Path:
    """Writes ``config.n`` small numbered files (keeping those a killed run left) + a summary."""
    (out_dir / "episodes").mkdir(exist_ok=True)
    kept = len(list((out_dir / "episodes").glob("episode_*.txt")))
    for i in range(config.n):
        path = out_dir / "episodes" / f"episode_{i:06d}.txt"
        if not path.exists():
            path.write_text(f"episode {i} of {config.name}\n")
    (out_dir / "summary.json").write_text(json.dumps({"resumed": kept, "inputs": sorted(inputs)}))
    return out_dir


@dataclass(frozen=True)
class AnyConfig:
    """A config that takes every field the pipeline sets on any stage (fake stages)."""

    task: str | None = None
    episodes: int | None = None
    seed: int | None = None
    variant: str | None = None
    operator: str | None = None
    camera_size: int | None = None
    rate_hz: float | None = None
    image_size: int | None = None
    policy: str | None = None
    steps: int | None = None
    trials: int | None = None
    split: str | None = None
    title: str | None = None


def fake_stage(name: str, run, config_cls: type = AnyConfig) -> Stage:
    """A stage of ``run`` declared as the real one of that name is (train and pretrain resume
    from checkpoints/)."""
    resumes = name in ("train", "pretrain")
    return Stage(name, config_cls, run, resumes=resumes,
                 checkpoints="checkpoints" if resumes else "")


def fake_loader(calls: list):
    """A stage loader for ``craft_cli.plans`` whose stages record (stage, runtime)."""

    def load(name: str) -> Stage:
        def run(config, inputs, out_dir: Path, progress=None, **runtime) -> Path:
            calls.append((name, runtime))
            (out_dir / f"{name}.txt").write_text(repr(config))
            return out_dir

        return fake_stage(name, run, AnyConfig)

    return load


def env(**extra: str) -> dict[str, str]:
    """The environment of a child process that imports this package and these helpers."""
    path = os.pathsep.join([str(TESTS), str(ROOT), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path, "MUJOCO_GL": "egl", **extra}


def linger(job: tuple[str, int]) -> int:
    """A worker job: write this process's pid, then append to a heartbeat file for 60 s."""
    directory, index = Path(job[0]), job[1]
    (directory / f"worker-{os.getpid()}").write_text(str(index))
    deadline = time.monotonic() + 60
    with open(directory / f"beat-{os.getpid()}", "a") as beat:
        while time.monotonic() < deadline:
            beat.write("x")
            beat.flush()
            time.sleep(0.02)
    return index


def cli(capsys, *args: str) -> tuple[int, str, str]:
    """``craft ARGS`` in this process: (exit code, stdout, stderr)."""
    from craft_cli.app import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out = capsys.readouterr()
    return int(exc.value.code or 0), out.out, out.err


PROGRESS_LINE = ("  working  ", "  logging ", "  built   ", "  cached  ")  # stderr's progress


def one_error_line(err: str) -> str:
    """The one ``error:`` line of a failed command's stderr, its last line; besides it only
    progress lines (a non-terminal stderr's plain progress), no traceback."""
    lines = [line for line in err.splitlines() if line.strip()]
    errors = [line for line in lines if not line.startswith(PROGRESS_LINE)]
    assert len(errors) == 1 and errors[0].startswith("error: ") and lines[-1] == errors[0], err
    assert "Traceback" not in err
    return errors[0]


def craft_proc(*args: str, limit_bytes: int | None = None) -> subprocess.Popen:
    """``craft ARGS`` in a child process; with ``limit_bytes``, no file it writes may grow past
    that (RLIMIT_FSIZE; python ignores SIGXFSZ, so the write fails with EFBIG: a full disk)."""
    head = ["-m", "craft_cli"]
    if limit_bytes:
        head = ["-c", ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, "
                       f"({limit_bytes}, {limit_bytes})); from craft_cli.app import main; main()")]
    return subprocess.Popen([sys.executable, *head, *args], env=env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def python(script: str, *prefix: str) -> subprocess.CompletedProcess:
    """Run ``script`` in a child python (after the command ``prefix``)."""
    return subprocess.run([*prefix, sys.executable, "-c", script], env=env(), check=False,
                          capture_output=True, text=True, timeout=300)


def unprivileged() -> list[str]:
    """A command prefix under which a mode-0555 directory is read-only, even for root."""
    if os.geteuid() != 0:
        return []
    prefix = ["setpriv", "--bounding-set", "-dac_override"]
    if not shutil.which("setpriv") or subprocess.run([*prefix, "true"], check=False).returncode:
        pytest.skip("root without setpriv: cannot make a directory read-only")
    return prefix


def convert_stage(poison: str | None):
    """A convert stage writing a tiny real dataset, with NaN (Inf for torque) at ``poison``."""
    def run(config, inputs, out_dir: Path, progress=None) -> Path:
        import h5py
        import numpy as np
        from policy_data import make_dataset

        make_dataset(out_dir / "dataset.hdf5", demos=1, steps=12, size=16)
        if poison:
            with h5py.File(out_dir / "dataset.hdf5", "r+") as f:
                f[poison][3, 2] = np.inf if "torque" in poison else np.nan
        return out_dir

    return run


def kill_and_check_workers(parent: subprocess.Popen, workers: list[int], watched: Path) -> None:
    """SIGKILL ``parent``; its ``workers`` must die at once and write nothing in ``watched``."""
    parent.send_signal(signal.SIGKILL)
    parent.communicate()
    try:
        wait_for(lambda: not any(alive(w) for w in workers), 5, "the workers to die with the parent")
        before = sorted((p.name, p.stat().st_size) for p in watched.rglob("*") if p.is_file())
        time.sleep(0.5)
        assert sorted((p.name, p.stat().st_size) for p in watched.rglob("*") if p.is_file()) == before
    finally:  # a failure leaves no orphan behind
        for pid in workers:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for a reaper counts as dead)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] not in ("Z", "X")


def children(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


if __name__ == "__main__":  # `python faults_support.py DIR`: map_jobs of two lingering jobs
    import faults_support  # the jobs travel by reference to this module, not to __main__

    from stages.common.backends import Runtime, map_jobs

    list(map_jobs(faults_support.linger, [(sys.argv[1], 0), (sys.argv[1], 1)], Runtime(workers=2)))


# a one-task recipe of fake stages (craft run's fault cases)
RECIPE = """
name = "faults"
[collect]
task = "shaft_in_hole"
episodes = 1
[train]
variants = ["craft"]
steps = 5
[eval]
trials = 1
"""
