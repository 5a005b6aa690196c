"""The stage cache alone, with tiny fake stage functions (the cache is generic over stages)."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from craft_cli.cache.files import MANIFEST, file_lock, read_manifest
from craft_cli.cache.keys import compute_key, key_material
from craft_cli.cache.store import Cache
from stages.common.errors import BadInput, StageFailed


@dataclass(frozen=True)
class Cfg:
    n: int = 3
    name: str = "a"


class FakeStage:
    """Writes a few files (one in a subdirectory) and summary.json; counts its calls."""

    def __init__(self) -> None:
        self.calls = 0
        self.runtime: list[dict] = []

    def __call__(self, config, inputs, out_dir: Path, progress=None, **runtime):
        self.calls += 1
        self.runtime.append(runtime)
        (out_dir / "data.txt").write_text(f"{config.n}\n")
        (out_dir / "sub").mkdir(exist_ok=True)
        (out_dir / "sub" / "x.bin").write_bytes(b"\0" * config.n)
        summary = {"n": config.n, "inputs": sorted(inputs)}
        (out_dir / "summary.json").write_text(json.dumps(summary))
        if progress is not None:
            progress(1, 1, "done")
        return out_dir


@pytest.fixture
def cache(tmp_path: Path) -> Cache:
    return Cache(tmp_path / "cache")


def test_miss_then_hit(cache: Cache) -> None:
    stage = FakeStage()
    first = cache.run("fake", stage, Cfg(), {})
    assert not first.hit and stage.calls == 1
    assert first.path == cache.root / "fake" / first.key[:16]
    assert first.summary == {"n": 3, "inputs": []}
    manifest = read_manifest(first.path)
    assert manifest is not None and manifest["key"] == first.key and manifest["stage"] == "fake"
    assert manifest["config"] == {"n": 3, "name": "a"}
    assert set(manifest["files"]) == {"data.txt", "sub/x.bin", "summary.json"}
    assert manifest["files"]["sub/x.bin"]["size"] == 3
    assert {"start", "end", "wall_s"} <= set(manifest["timings"])
    assert manifest["package_version"] and manifest["source_digest"]
    assert not cache.work_dir("fake", first.key).exists()  # the work dir was moved into place

    second = cache.run("fake", stage, Cfg(), {})
    assert second.hit and stage.calls == 1 and second.path == first.path


def test_the_manifest_keeps_what_a_stage_ran_apart_from_how_long_it_took(cache: Cache) -> None:
    """``timings.cpu_s``: a stage that waits costs wall time and next to no CPU; one that
    computes costs both (a child process's CPU counts once it has ended)."""
    import subprocess
    import sys

    def waits(config, inputs, out_dir, progress=None, **runtime):
        time.sleep(0.4)
        (out_dir / "x").write_text("waited")

    def computes(config, inputs, out_dir, progress=None, **runtime):
        end = time.process_time() + 0.3
        while time.process_time() < end:
            pass
        spin = "import time\nend = time.process_time() + 0.3\nwhile time.process_time() < end: pass"
        subprocess.run([sys.executable, "-c", spin], check=True)
        (out_dir / "x").write_text("computed")

    waited = read_manifest(cache.run("wait", waits, Cfg(), {}).path)["timings"]
    computed = read_manifest(cache.run("compute", computes, Cfg(), {}).path)["timings"]
    assert waited["wall_s"] >= 0.4 and waited["cpu_s"] < 0.2
    assert computed["cpu_s"] >= 0.55  # its own 0.3 s and the child's


def test_key_changes_with_config_inputs_schema_and_code(cache: Cache, monkeypatch) -> None:
    base = compute_key("fake", Cfg(), {})
    assert compute_key("fake", Cfg(), {}) == base
    assert compute_key("fake", Cfg(n=4), {}) != base
    assert compute_key("other", Cfg(), {}) != base
    assert compute_key("fake", Cfg(), {"raw": "ab" * 32}) != base
    assert compute_key("fake", Cfg(), {}, schema_version=2) != base
    import craft_cli.cache.keys

    monkeypatch.setattr(craft_cli.cache.keys, "source_digest", lambda stage=None: "edited")
    assert compute_key("fake", Cfg(), {}) != base


def test_a_stage_key_covers_only_the_code_that_stage_runs(tmp_path) -> None:
    import shutil

    import stages
    from craft_cli.cache.keys import digest_files, stage_sources
    from stages.registry import STAGES

    root = tmp_path / "stages"
    shutil.copytree(Path(stages.__file__).parent, root,
                    ignore=shutil.ignore_patterns("__pycache__"))

    def digests() -> dict[str, str]:
        return {st: digest_files(stage_sources(st, root)) for st in STAGES}

    before = digests()
    with open(root / "report" / "text.py", "a") as f:
        f.write("\n# an edit of the report\n")
    after_report = digests()
    assert after_report["report"] != before["report"]
    assert all(after_report[st] == before[st]
               for st in ("collect", "convert", "train", "eval", "features"))
    with open(root / "policy" / "heads.py", "a") as f:
        f.write("\n# an edit of the policy\n")
    after_policy = digests()
    assert after_policy["train"] != after_report["train"]
    assert after_policy["eval"] != after_report["eval"]  # eval runs the policy
    assert after_policy["collect"] == before["collect"]
    assert after_policy["convert"] == before["convert"]
    with open(root / "tasks" / "insertion.py", "a") as f:
        f.write("\n# an edit of a task\n")
    assert digests()["collect"] != after_policy["collect"]
    names = [name for name, _ in stage_sources("convert", root)]
    assert "stages/convert.py" in names and "stages/data/schema.py" in names
    assert not any(n.startswith(("stages/policy", "stages/report")) for n in names)


def test_key_is_canonical() -> None:
    assert compute_key("s", {"a": 1, "b": (1, 2)}, {}) == compute_key("s", {"b": [1, 2], "a": 1}, {})
    assert compute_key("s", Cfg(), {}) == compute_key("s", {"name": "a", "n": 3}, {})


def test_runtime_keywords_are_not_in_the_key(cache: Cache) -> None:
    stage = FakeStage()
    a = cache.run("fake", stage, Cfg(), {}, resume=True)
    b = cache.run("fake", stage, Cfg(), {}, resume=False, workers=4)
    assert a.key == b.key and b.hit and stage.runtime == [{"resume": True}]


def test_input_digest_is_the_upstream_key(cache: Cache) -> None:
    up = cache.run("up", FakeStage(), Cfg(), {})
    down_stage = FakeStage()
    down = cache.run("down", down_stage, Cfg(), {"raw": up.path})
    assert down.key == compute_key("down", Cfg(), {"raw": up.key})  # what a dry run computes
    manifest = read_manifest(down.path)
    assert manifest["inputs"] == {"raw": {"key": up.key, "path": f"up/{up.key[:16]}"}}
    listed = cache.run("report", FakeStage(), Cfg(), {"results": [up.path, down.path]})
    assert listed.key == compute_key("report", Cfg(), {"results": [up.key, down.key]})
    # a different upstream config gives a different downstream key
    up2 = cache.run("up", FakeStage(), Cfg(n=5), {})
    assert cache.run("down", down_stage, Cfg(), {"raw": up2.path}).key != down.key


def test_an_input_that_is_not_an_artifact_is_bad_input(cache: Cache, tmp_path: Path) -> None:
    (tmp_path / "plain").mkdir()
    with pytest.raises(BadInput, match="not a craft artifact"):
        cache.run("down", FakeStage(), Cfg(), {"raw": tmp_path / "plain"})


def test_manifest_is_written_last(cache: Cache, monkeypatch) -> None:
    seen = []

    def stage(config, inputs, out_dir, progress=None):
        seen.append(list((cache.root / "fake").glob("*")) if (cache.root / "fake").exists() else [])
        return FakeStage()(config, inputs, out_dir)

    def crash(self, directory, manifest):
        raise OSError(28, "No space left on device", str(directory / MANIFEST))

    monkeypatch.setattr(Cache, "_write_manifest", crash)
    with pytest.raises(StageFailed, match="disk full writing .*manifest.json"):
        cache.run("fake", stage, Cfg(), {})
    assert seen == [[]]  # nothing was published while the stage ran
    key = compute_key("fake", Cfg(), {})
    assert not cache.artifact_dir("fake", key).exists()  # a failed publication publishes nothing
    assert cache.lookup("fake", key) is None and cache.entries() == []
    assert (cache.work_dir("fake", key) / "sub" / "x.bin").is_file()  # ... and keeps the work

    monkeypatch.undo()
    again = cache.run("fake", stage, Cfg(), {})
    assert not again.hit and len(seen) == 2
    manifest_mtime = (again.path / MANIFEST).stat().st_mtime_ns
    assert all(p.stat().st_mtime_ns <= manifest_mtime for p in again.path.rglob("*") if p.is_file())


def test_failing_stage_leaves_no_artifact_and_keeps_its_work_dir(cache: Cache) -> None:
    def failing(config, inputs, out_dir, progress=None):
        (out_dir / "episode_0.h5").write_text("finished episode")
        raise ValueError("simulation exploded")

    with pytest.raises(StageFailed, match="stage fake failed: ValueError: simulation exploded"):
        cache.run("fake", failing, Cfg(), {})
    key = compute_key("fake", Cfg(), {})
    assert not (cache.root / "fake").exists() or not any((cache.root / "fake").iterdir())
    work = cache.work_dir("fake", key)
    assert (work / "episode_0.h5").read_text() == "finished episode"

    resumed_from = []

    def resuming(config, inputs, out_dir, progress=None):
        resumed_from.extend(sorted(p.name for p in out_dir.iterdir()))
        (out_dir / "episode_1.h5").write_text("second episode")

    out = cache.run("fake", resuming, Cfg(), {})
    assert resumed_from == ["episode_0.h5"]
    assert sorted(read_manifest(out.path)["files"]) == ["episode_0.h5", "episode_1.h5"]
    assert not work.exists()


def test_craft_errors_pass_through(cache: Cache) -> None:
    def bad(config, inputs, out_dir, progress=None):
        raise BadInput("dataset.hdf5 is truncated")

    with pytest.raises(BadInput, match="truncated"):
        cache.run("fake", bad, Cfg(), {})
    assert cache.entries() == []


def test_verify_detects_an_altered_file_and_the_entry_is_rebuilt(cache: Cache) -> None:
    stage = FakeStage()
    out = cache.run("fake", stage, Cfg(), {})
    (out.path / "data.txt").write_text("9\n")  # same size: the cheap check cannot see it
    assert cache.lookup("fake", out.key) == out.path
    checked, problems = cache.verify()
    assert checked == 1 and len(problems) == 1
    problem = problems[0]
    assert problem.entry == f"fake/{out.key[:16]}"
    assert "data.txt" in problem.message and "sha256" in problem.message
    assert problem.moved_to is not None and problem.moved_to.is_dir()
    assert cache.lookup("fake", out.key) is None  # never used again
    again = cache.run("fake", stage, Cfg(), {})
    assert not again.hit and stage.calls == 2
    assert (again.path / "data.txt").read_text() == "3\n"
    assert cache.verify() == (1, [])


def test_verify_reports_missing_and_extra_files(cache: Cache) -> None:
    a = cache.run("fake", FakeStage(), Cfg(n=1), {})
    b = cache.run("fake", FakeStage(), Cfg(n=2), {})
    (a.path / "sub" / "x.bin").unlink()
    (b.path / "stray.txt").write_text("?")
    _, problems = cache.verify(quarantine=False)
    messages = {p.entry: p.message for p in problems}
    assert messages == {f"fake/{a.key[:16]}": "sub/x.bin: missing",
                        f"fake/{b.key[:16]}": "stray.txt: not in the manifest"}


def test_a_missing_or_truncated_file_makes_a_miss(cache: Cache) -> None:
    stage = FakeStage()
    out = cache.run("fake", stage, Cfg(), {})
    (out.path / "sub" / "x.bin").write_bytes(b"\0")  # truncated
    assert cache.lookup("fake", out.key) is None
    assert not cache.run("fake", stage, Cfg(), {}).hit and stage.calls == 2
    (out.path / "data.txt").unlink()
    assert not cache.run("fake", stage, Cfg(), {}).hit and stage.calls == 3


def test_concurrent_runs_of_one_key_are_serialised(cache: Cache) -> None:
    calls, active, overlap = [], [0], []
    lock = threading.Lock()

    def slow(config, inputs, out_dir, progress=None):
        with lock:
            active[0] += 1
            overlap.append(active[0])
        calls.append(1)
        time.sleep(0.3)
        (out_dir / "data.txt").write_text("done")
        with lock:
            active[0] -= 1

    outcomes = []
    threads = [threading.Thread(target=lambda: outcomes.append(cache.run("fake", slow, Cfg(), {})))
               for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and overlap == [1]
    assert len({o.path for o in outcomes}) == 1
    assert sorted(o.hit for o in outcomes) == [False, True, True]


def test_file_lock_blocks_a_second_holder(tmp_path: Path) -> None:
    path = tmp_path / "locks" / "k.lock"
    events = []

    def second():
        with file_lock(path, on_wait=lambda: events.append("waiting")):
            events.append("second")

    with file_lock(path):
        thread = threading.Thread(target=second)
        thread.start()
        time.sleep(0.2)
        events.append("first done")
    thread.join()
    assert events == ["waiting", "first done", "second"]


def test_other_keys_run_while_one_is_locked(cache: Cache) -> None:
    key = compute_key("fake", Cfg(n=1), {})
    cache.ensure_root()
    with file_lock(cache.lock_path(key)):
        out = cache.run("fake", FakeStage(), Cfg(n=2), {})  # does not wait
    assert not out.hit


def test_gc_removes_work_dirs_and_non_artifacts(cache: Cache) -> None:
    good = cache.run("fake", FakeStage(), Cfg(), {})

    def failing(config, inputs, out_dir, progress=None):
        (out_dir / "partial").write_text("x")
        raise RuntimeError("boom")

    with pytest.raises(StageFailed):
        cache.run("fake", failing, Cfg(n=7), {})
    stray = cache.root / "fake" / "0123456789abcdef"
    stray.mkdir()
    (stray / "orphan.bin").write_bytes(b"1234")

    planned = cache.gc(dry_run=True)
    whys = sorted(why for _, _, why in planned)
    assert whys == ["not an artifact (no manifest)", "work dir"]
    assert stray.exists() and any((cache.root / ".work").iterdir())

    removed = cache.gc()
    assert sorted(p for p, _, _ in removed) == sorted(p for p, _, _ in planned)
    assert not stray.exists() and not any((cache.root / ".work").iterdir())
    assert cache.lookup("fake", good.key) == good.path
    assert not any((cache.root / ".locks").glob("*.lock"))


def test_gc_refuses_a_directory_that_is_not_a_cache(tmp_path: Path) -> None:
    (tmp_path / "project" / "src").mkdir(parents=True)
    with pytest.raises(BadInput, match="not a craft cache"):
        Cache(tmp_path / "project").gc()
    assert (tmp_path / "project" / "src").exists()


def test_explain_names_the_reason_for_a_miss(cache: Cache, monkeypatch) -> None:
    up = cache.run("up", FakeStage(), Cfg(), {})
    cache.run("down", FakeStage(), Cfg(), {"raw": up.path})

    def reason(stage, config, inputs):
        material = key_material(stage, config, inputs)
        return cache.explain(stage, compute_key(stage, config, inputs), material)

    assert reason("new", Cfg(), {}) == "no artifact"
    assert reason("up", Cfg(n=4), {}) == "config changed: n"
    assert reason("down", Cfg(), {"raw": "f" * 64}) == "input changed"
    import craft_cli.cache.keys

    monkeypatch.setattr(craft_cli.cache.keys, "source_digest", lambda stage=None: "edited")
    assert reason("up", Cfg(), {}) == "code changed"


def test_entries_and_find(cache: Cache) -> None:
    a = cache.run("fake", FakeStage(), Cfg(n=1), {})
    cache.run("other", FakeStage(), Cfg(n=2), {})
    entries = cache.entries()
    assert [e.stage for e in entries] == ["fake", "other"]
    assert entries[0].config == {"n": 1, "name": "a"} and entries[0].size > 0
    assert cache.find(a.key[:8], "fake") == a.path
    assert cache.find(a.key[:8], "other") is None
    assert cache.find("zz") is None
