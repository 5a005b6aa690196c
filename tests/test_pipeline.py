"""The whole chain for real, tiny: collect -> convert -> train -> eval -> report in a temp dir.

Then the cache contract on real stages: a second run is all hits, one changed field re-runs
exactly what is downstream of it, an altered file is caught by ``cache verify``, and bad input
exits 2 with one line.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

RECIPE = """
name = "tiny"
seed = 0
[collect]
task = "shaft_in_hole"
episodes = 2
camera_size = 32
[convert]
rate = 20
image_size = 32
[train]
variants = ["craft"]
steps = {steps}
[train.options]
batch_size = 8
[eval]
trials = 2
[eval.options]
max_duration_s = 1.5
videos = 1
[report]
title = "tiny"
"""


def craft(cache: Path, *args: str) -> subprocess.CompletedProcess:
    root = str(Path(__file__).resolve().parents[1])  # this checkout's package, from any cwd
    env = {**os.environ, "CRAFT_CACHE_DIR": str(cache), "MUJOCO_GL": "egl",
           "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", "craft_cli", *args], check=False,
                          capture_output=True, text=True, env=env, timeout=600,
                          cwd=cache.parent)  # its runs/ links beside the cache, not in the repo


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    recipe = root / "tiny.toml"
    recipe.write_text(RECIPE.format(steps=6))
    first = craft(root / "cache", "run", str(recipe), "--json")
    assert first.returncode == 0, first.stderr
    return root, recipe, json.loads(first.stdout.strip().splitlines()[-1])


def test_every_stage_builds_and_the_report_exists(tiny):
    _, _, result = tiny
    assert [s["stage"] for s in result["steps"]] == ["collect", "convert", "train", "eval", "report"]
    assert not any(s["hit"] for s in result["steps"])
    report = Path(result["artifact"])
    assert report.parent.name == "report" and (report / "manifest.json").exists()
    text = (report / "report.md").read_text()
    assert "shaft_in_hole" in text and "craft" in text
    evaluation = Path(result["steps"][3]["artifact"])
    results = json.loads((evaluation / "results.json").read_text())
    assert results["trials"] == 2 and len(results["wilson95"]) == 2
    assert results["seed_stream"] == "eval"
    assert list((evaluation / "videos").glob("*.mp4"))


def test_score_takes_key_prefixes_and_says_how_a_policy_does_open_loop(tiny):
    root, _, result = tiny
    keys = {s["stage"]: s["key"][:10] for s in result["steps"]}
    out = craft(root / "cache", "score", keys["train"], keys["convert"], "--json")
    assert out.returncode == 0, out.stderr
    scores = json.loads(out.stdout)
    assert scores["open_loop_error_rad"] >= 0 and scores["hold_error_rad"] >= 0
    assert scores["open_loop_split"] in ("train", "valid")
    wrong = craft(root / "cache", "score", keys["convert"], keys["convert"])
    assert wrong.returncode == 2 and "no such artifact directory (expected a train" in wrong.stderr
    assert "Traceback" not in wrong.stderr


def test_second_run_is_all_hits(tiny):
    root, recipe, result = tiny
    again = craft(root / "cache", "run", str(recipe), "--json", "--out", str(root / "exported"))
    assert again.returncode == 0, again.stderr
    steps = json.loads(again.stdout.strip().splitlines()[-1])["steps"]
    assert [(s["stage"], s["hit"]) for s in steps] == [("report", True)]  # nothing upstream
    assert steps[-1]["artifact"] == result["artifact"]
    exported = (root / "exported" / "report.md").read_text()  # --out: the report's files, copied
    assert exported == (Path(result["artifact"]) / "report.md").read_text()


def test_changing_steps_reruns_exactly_downstream(tiny):
    root, _, _ = tiny
    changed = root / "changed.toml"
    changed.write_text(RECIPE.format(steps=7))
    plan = craft(root / "cache", "run", str(changed), "--dry-run", "--json")
    assert plan.returncode == 0, plan.stderr
    hits = {s["stage"]: s["hit"] for s in json.loads(plan.stdout)["steps"]}
    assert hits == {"collect": True, "convert": True, "train": False, "eval": False,
                    "report": False}


def test_a_suite_runs_its_recipes_as_one_with_one_report(tiny):
    """`include`: the tiny recipe and a second one on the same demos; what they share is one
    step (cached from the tiny run), and one report holds both parts' results."""
    root, recipe, first = tiny
    (root / "other.toml").write_text(RECIPE.format(steps=6).replace(
        'name = "tiny"', 'name = "other"').replace('variants = ["craft"]', 'variants = ["base"]'))
    (root / "suite.toml").write_text(
        f'name = "both"\ninclude = ["{recipe.name}", "other.toml"]\n'
        '[eval.options]\nvideos = 0\n[report]\ntitle = "both parts"\n')
    out = craft(root / "cache", "run", str(root / "suite.toml"), "--json")
    assert out.returncode == 0, out.stderr
    steps = json.loads(out.stdout.strip().splitlines()[-1])["steps"]
    # the demos' collection is not visited: the dataset made from it is cached
    assert [s["stage"] for s in steps] == ["convert", "train", "eval", "train", "eval",
                                           "report"]
    assert "1 not needed (what reads them is cached)" in out.stderr
    before = {s["stage"]: s for s in first["steps"]}
    assert steps[0]["hit"] and steps[0]["artifact"] == before["convert"]["artifact"]
    assert steps[1]["hit"] and steps[1]["artifact"] == before["train"]["artifact"]
    assert not steps[2]["hit"]  # the suite's [eval.options] laid over the part: a new eval
    assert steps[-1]["id"] == "report both"
    text = (Path(steps[-1]["artifact"]) / "report.md").read_text()
    assert text.startswith("# both parts") and "craft" in text and "base" in text
    # after the run, --dry-run gives what each part cost (its cached steps' stage time)
    dry = craft(root / "cache", "run", str(root / "suite.toml"), "--dry-run", "--json")
    parts = json.loads(dry.stdout)["parts"]
    assert len(parts) == 2 and sum(p["stages"] for p in parts.values()) == 6  # report aside
    assert all(p["would_run"] == 0 and p["built_wall_s"]["train"] > 0 for p in parts.values())
    table = craft(root / "cache", "run", str(root / "suite.toml"), "--dry-run").stdout
    assert "0 would run; the cached ones took " in table


def test_verify_names_an_altered_file(tiny):
    root, _, result = tiny
    assert craft(root / "cache", "cache", "verify").returncode == 0
    dataset = Path(result["steps"][1]["artifact"]) / "summary.json"
    dataset.write_text(dataset.read_text() + " ")
    check = craft(root / "cache", "cache", "verify")
    assert check.returncode != 0
    assert "convert/" in check.stdout + check.stderr


def test_bad_inputs_exit_2_with_one_line(tmp_path):
    truncated = tmp_path / "dataset.hdf5"
    truncated.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    cases = [
        ("collect", "no_such_task"),
        ("train", str(tmp_path / "missing")),
        ("train", str(truncated)),
    ]
    for args in cases:
        out = craft(tmp_path / "cache", *args)
        assert out.returncode == 2, (args, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:"), (args, out.stderr)
        assert "Traceback" not in out.stderr
    assert "shaft_in_hole" in craft(tmp_path / "cache", "collect", "no_such_task").stderr


def test_killed_collect_leaves_no_artifact_and_resumes(tmp_path):
    """SIGKILL a collect after its first episode: nothing is published, the re-run resumes."""
    import signal
    import time

    cache = tmp_path / "cache"
    env = {**os.environ, "CRAFT_CACHE_DIR": str(cache), "MUJOCO_GL": "egl"}
    args = [sys.executable, "-m", "craft_cli", "collect", "shaft_in_hole", "--episodes", "3",
            "--camera-size", "32"]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(cache.glob(".work/collect-*/episodes/episode_*.h5")):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not list(cache.glob("collect/*/manifest.json"))  # no half-written artifact
    out = craft(cache, "collect", "shaft_in_hole", "--episodes", "3", "--camera-size", "32",
                "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["resumed"] >= 1 and summary["episodes"] == 3


def test_a_pretrain_table_fine_tunes_from_the_base_model(tiny, tmp_path):
    """[pretrain] adds one pretrain stage per policy; train starts from it, upstream stays cached."""
    root, recipe, first = tiny
    with_base = tmp_path / "pretrained.toml"
    with_base.write_text(recipe.read_text().replace("[train]\n", "[pretrain]\nsteps = 4\n[train]\n"))
    out = craft(root / "cache", "run", str(with_base), "--json")
    assert out.returncode == 0, out.stderr
    steps = {s["stage"]: s for s in json.loads(out.stdout.strip().splitlines()[-1])["steps"]}
    before = {s["stage"]: s for s in first["steps"]}
    # the same data as the tiny run: its dataset (cached unless an earlier test altered it),
    # and the demonstrations only where the dataset was rebuilt (a cached one reads nothing)
    assert steps["convert"]["artifact"] == before["convert"]["artifact"]
    assert steps.get("collect", before["collect"])["artifact"] == before["collect"]["artifact"]
    assert not steps["pretrain"]["hit"] and not steps["train"]["hit"]
    config = json.loads((Path(steps["train"]["artifact"]) / "config.json").read_text())
    assert config["base"]  # the digest of the pretrain checkpoint it started from
    pretrained = json.loads((Path(steps["pretrain"]["artifact"]) / "config.json").read_text())
    assert pretrained["train"]["variant"] == "base" and pretrained["train"]["steps"] == 4
