"""Fault injection (issue 11): the cache, the workers and bad data under faults.

One section per finding of the issue; each case injects the fault for real where that is cheap
(symlinks, NaN data, RLIMIT_FSIZE for a full disk, SIGKILL, a read-only directory) and fake
stages where the physics is not the point. What must hold: no file outside the cache touched,
no non-finite model published, no finished work lost, no wrong artifact under a valid key, no
worker alive after its parent, and the exit codes the README promises.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import faults_support as fs
import numpy as np
import pytest

from craft_cli.cache.files import MANIFEST, read_manifest, sha256_file
from craft_cli.cache.store import Cache
from stages.common.errors import BadInput, StageFailed
from stages.common.files import temp_name


@pytest.fixture
def cache(tmp_path: Path) -> Cache:
    return Cache(tmp_path / "cache")


# 1. gc and verify never touch anything outside the cache ----------------------------------------


def test_gc_never_follows_a_symlink_out_of_the_cache(cache: Cache, tmp_path: Path) -> None:
    good = cache.run("collect", fs.files_stage, fs.Cfg(), {})
    outside = tmp_path / "bigdisk"
    for name in ("work", "corrupt", "collect"):
        (outside / name / "precious").mkdir(parents=True)
        (outside / name / "precious" / "data.bin").write_bytes(b"keep me")
    shutil.rmtree(cache.root / ".work", ignore_errors=True)
    (cache.root / ".work").symlink_to(outside / "work")
    (cache.root / ".corrupt").symlink_to(outside / "corrupt")
    (cache.root / "raw").symlink_to(outside / "collect")  # a stage directory on another disk
    (cache.root / "collect" / "linked").symlink_to(outside / "collect" / "precious")
    kept: list[str] = []
    cache.log = kept.append
    cache.gc()
    for name in ("work", "corrupt", "collect"):
        assert (outside / name / "precious" / "data.bin").read_bytes() == b"keep me"
    assert (cache.root / "collect" / "linked").is_symlink() and len(kept) == 4
    assert cache.lookup("collect", good.key) == good.path


def test_verify_refuses_manifest_entries_outside_the_artifact(cache: Cache, tmp_path: Path) -> None:
    out = cache.run("collect", fs.files_stage, fs.Cfg(), {})
    secret = tmp_path / "x"
    secret.write_text("outside")
    manifest = read_manifest(out.path)
    rel = os.path.relpath(secret, out.path)  # ../../../x
    manifest["files"][rel] = {"sha256": sha256_file(secret), "size": secret.stat().st_size}
    (out.path / MANIFEST).write_text(json.dumps(manifest))
    checked, problems = cache.verify(quarantine=False)
    assert checked == 1 and [p.message for p in problems] == [
        f"{rel}: manifest entry outside the artifact; not hashed"]
    assert cache.lookup("collect", out.key) is None  # never a hit either


# 2. NaN or Inf never becomes a model --------------------------------------------------------------


@pytest.mark.parametrize("key", ["actions", "obs/robot0_joint_torque"])
def test_non_finite_data_is_refused_naming_file_demo_and_key(capsys, cache, key) -> None:
    data = cache.run("convert", fs.convert_stage(f"data/demo_0/{key}"), fs.Cfg(), {})
    code, _, err = fs.cli(capsys, "--cache-dir", str(cache.root), "train", str(data.path),
                       "--steps", "2")
    line = fs.one_error_line(err)
    assert code == 2 and "dataset.hdf5" in line and "demo_0" in line and f"'{key}'" in line
    assert ("Inf" if "torque" in key else "NaN") in line
    assert not (cache.root / "train").exists()


TINY = {"steps": 3, "batch_size": 2, "chunk": 2, "warmup_steps": 0, "checkpoints": 1,
        "ema": 0.0, "reliance_windows": 2}
NO_LANGUAGE = np.zeros((1, 384), np.float32)  # skips the language model


def test_a_diverging_training_publishes_nothing(cache: Cache) -> None:
    from stages import train

    data = cache.run("convert", fs.convert_stage(None), fs.Cfg(), {})
    config = train.TrainConfig(**TINY, lr=1e30)
    with pytest.raises(StageFailed, match="non-finite"):
        cache.run("train", train.run, config, {"dataset": data.path}, threads=1,
                  embeddings=NO_LANGUAGE)
    assert cache.entries("train") == [] and not (cache.root / "train").exists()


def test_non_finite_weights_are_never_saved_nor_loaded(cache: Cache, tmp_path: Path) -> None:
    import torch
    from safetensors.torch import load_file, save_file

    from stages import train
    from stages.policy.checkpoint import MODEL_FILE, load_model, load_policy, save_model

    data = cache.run("convert", fs.convert_stage(None), fs.Cfg(), {})
    ckpt = train.run(train.TrainConfig(**TINY), {"dataset": data.path}, tmp_path / "ckpt",
                     threads=1, embeddings=NO_LANGUAGE)
    load_policy(ckpt)  # finite: loads
    net, embeddings, config = load_model(ckpt)
    with torch.no_grad():
        next(net.parameters()).fill_(float("nan"))
    with pytest.raises(StageFailed, match="non-finite weights"):
        save_model(tmp_path / "nan", net, embeddings, config)
    tensors = load_file(str(ckpt / MODEL_FILE))
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name] = torch.full_like(tensors[name], float("inf"))
    save_file(tensors, str(ckpt / MODEL_FILE))
    with pytest.raises(BadInput, match="NaN or Inf"):
        load_policy(ckpt)


# 3. a failed publication loses no finished work ---------------------------------------------------


def test_a_full_disk_at_the_manifest_keeps_the_work_to_resume(tmp_path: Path) -> None:
    root = tmp_path / "cache"
    script = ("import resource, sys\n"
              "from craft_cli.cache.store import Cache\n"
              "from faults_support import Cfg, files_stage\n"
              "resource.setrlimit(resource.RLIMIT_FSIZE, (8000, 8000))\n"
              f"Cache({str(root)!r}).run('collect', files_stage, Cfg(n=300), {{}})\n")
    out = fs.python(script)
    assert out.returncode == 1 and "StageFailed" in out.stderr and "manifest.json" in out.stderr
    assert "file too large" in out.stderr and "301 file(s)" in out.stderr  # + summary.json
    cache = Cache(root)
    assert not (root / "collect").exists()  # nothing published, whole or not at all
    again = cache.run("collect", fs.files_stage, fs.Cfg(n=300), {})
    assert again.summary["resumed"] == 300  # the finished episodes were kept
    assert len(read_manifest(again.path)["files"]) == 301 and cache.verify() == (1, [])


# 4. an input edited in place is refused, not consumed under its old key -------------------------


def test_an_edited_input_is_refused(cache: Cache) -> None:
    up = cache.run("collect", fs.files_stage, fs.Cfg(), {})
    episode = up.path / "episodes" / "episode_000001.txt"
    calls: list[int] = []

    def down(config, inputs, out_dir, progress=None):
        calls.append(1)
        (out_dir / "out.txt").write_text("made")

    original = episode.read_bytes()
    episode.write_bytes(original.upper())  # same size: only the hash can tell
    with pytest.raises(BadInput, match="episode_000001.txt: content changed"):
        cache.run("convert", down, fs.Cfg(), {"raw": up.path})
    episode.write_bytes(original + b"more")
    sizes = f"{len(original) + 4} bytes, the manifest says {len(original)}"
    with pytest.raises(BadInput, match=f"episode_000001.txt: {sizes}"):
        cache.run("convert", down, fs.Cfg(), {"raw": up.path})
    episode.write_bytes(original)  # restored (a new mtime, same bytes): accepted
    (up.path / "episodes" / "episode_000009.txt").write_text("added")
    with pytest.raises(BadInput, match="episode_000009.txt: not in the manifest"):
        cache.run("convert", down, fs.Cfg(), {"raw": up.path})
    (up.path / "episodes" / "episode_000009.txt").unlink()
    assert calls == [] and not cache.run("convert", down, fs.Cfg(), {"raw": up.path}).hit
    assert calls == [1]


def test_verify_inputs_rehashes_what_the_mtime_cannot_show(cache: Cache, capsys) -> None:
    up = cache.run("collect", fs.files_stage, fs.Cfg(), {})
    episode = up.path / "episodes" / "episode_000000.txt"
    stat = episode.stat()
    episode.write_bytes(episode.read_bytes().upper())
    os.utime(episode, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # the edit hides its mtime
    with pytest.raises(BadInput, match="episode_000000.txt: content changed"):
        cache.run("convert", lambda *a, **k: None, fs.Cfg(), {"raw": up.path}, verify_inputs=True)
    code, _, err = fs.cli(capsys, "--cache-dir", str(cache.root), "convert", str(up.path),
                       "--verify-inputs")
    assert code == 2 and "content changed" in fs.one_error_line(err)


# 5. no worker outlives its parent -----------------------------------------------------------------


def test_map_jobs_workers_die_with_their_parent(tmp_path: Path) -> None:
    parent = subprocess.Popen([sys.executable, str(fs.TESTS / "faults_support.py"), str(tmp_path)],
                              env=fs.env())
    fs.wait_for(lambda: len(list(tmp_path.glob("beat-*"))) == 2, 60, "two workers")
    workers = [int(p.name.split("-")[1]) for p in tmp_path.glob("worker-*")]
    fs.kill_and_check_workers(parent, workers, tmp_path)  # and no beat after the parent's death


def test_collect_workers_die_when_the_main_process_is_killed(tmp_path: Path) -> None:
    root = tmp_path / "cache"
    parent = fs.craft_proc("--cache-dir", str(root), "collect", "shaft_in_hole", "--episodes", "40",
                        "--workers", "2", "--camera-size", "32")
    workers: list[int] = []

    def two_workers() -> bool:
        workers[:] = [c for c in fs.children(parent.pid) if "spawn_main" in fs.cmdline(c)]
        return len(workers) == 2

    fs.wait_for(two_workers, 60, "two collect workers")
    time.sleep(1.0)  # let them start their episodes
    fs.kill_and_check_workers(parent, workers, root / ".work")
    from stages.data import raw

    kept = list(root.glob(".work/*/episodes/episode_*.h5"))  # those finished before the kill
    assert len(kept) < 40 and all(raw.read_attrs(p) is not None for p in kept)  # each whole


# 6. a full disk is one line, not a crash ----------------------------------------------------------


def test_collect_on_a_full_disk_exits_1_with_one_line(tmp_path: Path) -> None:
    root = tmp_path / "cache"
    proc = fs.craft_proc("--cache-dir", str(root), "collect", "shaft_in_hole", "--episodes", "1",
                      "--camera-size", "32", limit_bytes=300_000)
    _, err = proc.communicate(timeout=300)
    line = fs.one_error_line(err)
    assert proc.returncode == 1, err  # not 139
    assert "disk limit" in line and "episode_000000.h5" in line and "kept" in line
    assert not [p for p in root.rglob("*") if ".tmp" in p.name]


def test_convert_on_a_full_disk_raises_one_clean_error(tmp_path: Path) -> None:
    script = ("import resource, sys\n"
              "from pathlib import Path\n"
              "from fake_raw import write_raw_episode\n"
              "from stages import convert\n"
              f"raw, out = Path({str(tmp_path)!r}) / 'raw', Path({str(tmp_path)!r}) / 'out'\n"
              "write_raw_episode(raw / 'episodes', 0)\n"
              "resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))\n"
              "try:\n"
              "    convert.run(convert.ConvertConfig(image_size=16), {'raw': raw}, out)\n"
              "except OSError as e:\n"
              "    print('clean', e.errno, e.filename)\n")
    out = fs.python(script)
    assert out.returncode == 0 and out.stdout.startswith("clean 27 "), out.stderr[-2000:]
    assert "dataset.hdf5" in out.stdout and not list((tmp_path / "out").glob("*.tmp*"))


# 7. craft run resumes a killed training ---------------------------------------------------------

def test_craft_run_resumes_killed_trainings_and_the_plan_says_so(tmp_path: Path) -> None:
    from faults_support import fake_loader

    from craft_cli import pipeline, planning
    from craft_cli.recipe import load_recipe

    (tmp_path / "r.toml").write_text(fs.RECIPE)
    calls: list = []
    plan = planning.plan_recipe(load_recipe(tmp_path / "r.toml"), fake_loader(calls), None)
    lines: list[str] = []
    cache = Cache(tmp_path / "cache", log=lines.append)
    steps = {s.stage: s for s in plan.steps}
    (cache.work_dir("train", steps["train"].key) / "checkpoints" / "step_0000003").mkdir(
        parents=True)  # what a training killed after its checkpoint at step 3 leaves
    (cache.work_dir("eval", steps["eval"].key) / "traces").mkdir(parents=True)
    reasons = {s.step.stage: s.reason for s in pipeline.status(plan, cache)}
    assert reasons["train"] == "no artifact (resumes from its checkpoint at step 3 of 5)"
    assert reasons["eval"] == "no artifact (partial work: starts over)"
    assert reasons["collect"] == "no artifact"
    pipeline.execute(plan, cache)
    runtime = dict(calls)
    assert runtime["train"] == {"resume": True}
    assert any(line.endswith(": resumes from its checkpoint at step 3 of 5") for line in lines)
    assert "resume" not in runtime["eval"] and "resume" not in runtime["collect"]


# 8. temp files never enter an artifact ----------------------------------------------------------


def test_temp_files_of_killed_writers_are_not_published(cache: Cache) -> None:
    # what writers killed mid-file leave behind: their temp names (stages.common.files)
    targets = ["episodes/episode_000001.h5", "dataset.hdf5", "metrics.jsonl"]

    def stage(config, inputs, out_dir: Path, progress=None) -> Path:
        fs.files_stage(config, inputs, out_dir)
        debris = [temp_name(out_dir / rel) for rel in targets]
        debris.append(temp_name(out_dir / "checkpoints" / "step_0000002") / "model.safetensors")
        for path in debris:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"half")
        return out_dir

    out = cache.run("collect", stage, fs.Cfg(), {})
    files = read_manifest(out.path)["files"]
    assert not [p for p in out.path.rglob("*") if ".tmp" in p.name]
    assert not [f for f in files if ".tmp" in f] and "episodes/episode_000001.txt" in files
    assert cache.verify() == (1, [])
    temp_name(out.path / "episodes" / "episode_000007.h5").write_bytes(b"late")
    assert [why for _, _, why in cache.gc()] == ["temp file"]
