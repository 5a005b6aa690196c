"""Resume that keeps its word, through the real command line: an interrupted `craft train`
or `craft collect` (SIGINT, as Ctrl-C sends) run again continues from what it saved and says
so; a collect of more episodes records only the new ones."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import faults_support as fs
from policy_data import make_dataset


def _craft(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "craft_cli", *args], env=fs.env(), text=True,
                          capture_output=True, timeout=600, check=False)


def _start(*args: str) -> subprocess.Popen:
    """``craft ARGS`` in a child that takes SIGINT as a terminal's Ctrl-C (a child of a
    background job inherits SIGINT ignored: restored here)."""
    code = ("import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from craft_cli.app import main; main()")
    return subprocess.Popen([sys.executable, "-c", code, *args], env=fs.env(), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _interrupt_when(proc: subprocess.Popen, predicate, what: str) -> str:
    fs.wait_for(predicate, 300, what)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0, err
    return err


def test_an_interrupted_training_resumes_from_its_checkpoint_and_says_so(tmp_path: Path) -> None:
    dataset = make_dataset(tmp_path / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    cache = tmp_path / "cache"
    args = ("--cache-dir", str(cache), "train", str(dataset), "--variant", "base", "--steps",
            "400", "--checkpoints", "40", "--batch-size", "4", "--chunk", "4")
    proc = _start(*args)
    err = _interrupt_when(proc, lambda: any(cache.glob(".work/train-*/checkpoints/step_*")),
                          "a checkpoint")
    assert "interrupted" in err
    step = max(int(p.name.split("_")[1]) for p in cache.glob(".work/train-*/checkpoints/step_*"))
    again = _craft(*args, "--json")  # the same command
    assert again.returncode == 0, again.stderr
    assert "resumes from its checkpoint at step" in again.stderr
    resumed_at = int(again.stderr.split("checkpoint at step ")[1].split()[0])
    assert resumed_at >= step and "of 400" in again.stderr
    out = Path(json.loads(again.stdout)["artifact"])
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(400))  # one run, continued: no step twice, none missing


def test_a_restart_discards_the_partial_work(tmp_path: Path) -> None:
    dataset = make_dataset(tmp_path / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    cache = tmp_path / "cache"
    args = ("--cache-dir", str(cache), "train", str(dataset), "--variant", "base", "--steps",
            "400", "--checkpoints", "40", "--batch-size", "4", "--chunk", "4")
    _interrupt_when(_start(*args), lambda: any(
        cache.glob(".work/train-*/checkpoints/step_*")), "a checkpoint")
    fresh = _craft(*args, "--restart")
    assert fresh.returncode == 0, fresh.stderr
    assert "partial work discarded (--restart)" in fresh.stderr
    assert "resumes from" not in fresh.stderr


def test_an_interrupted_collect_keeps_its_episodes_and_more_episodes_reuse_them(
        tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    base = ("--cache-dir", str(cache), "collect", "shaft_in_hole", "--camera-size", "16")
    proc = _start(*base, "--episodes", "4")
    _interrupt_when(proc, lambda: len(list(cache.glob(".work/collect-*/episodes/episode_*.h5")))
                    >= 1, "a finished episode")
    kept = len(list(cache.glob(".work/collect-*/episodes/episode_*.h5")))
    again = _craft(*base, "--episodes", "4", "--json")
    assert again.returncode == 0, again.stderr
    assert f"resumes: keeps {kept} finished episode(s)" in again.stderr
    assert json.loads(again.stdout)["resumed"] == kept

    three = _craft(*base, "--episodes", "3", "--seed", "10", "--json")
    assert three.returncode == 0 and json.loads(three.stdout)["resumed"] == 0
    five = _craft(*base, "--episodes", "5", "--seed", "10", "--json")
    assert five.returncode == 0, five.stderr
    assert "reuses 3 episode(s) of collect" in five.stderr
    summary = json.loads(five.stdout)
    assert summary["resumed"] == 3 and summary["episodes"] == 5  # only 2 recorded
    direct = _craft("--cache-dir", str(tmp_path / "other"), *base[2:], "--episodes", "5",
                    "--seed", "10", "--json")
    files = {p.name: p.read_bytes() for p in
             Path(json.loads(five.stdout)["artifact"]).glob("episodes/*.h5")}
    assert files == {p.name: p.read_bytes() for p in
                     Path(json.loads(direct.stdout)["artifact"]).glob("episodes/*.h5")}
