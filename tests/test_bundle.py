"""A run's results carried without the bytes (``craft cache pack`` / ``unpack``), and a plan that
builds nothing upstream of what is cached (``pipeline.needed``).

On fake stages through the real cache (fast), then the real chain: a tiny recipe run, packed,
unpacked into an empty cache, where ``craft run`` builds the report alone, the same report.
"""

from __future__ import annotations

import gzip
import io
import json
import tarfile
from pathlib import Path

import pytest
from faults_support import fake_stage
from test_pipeline import RECIPE, craft

from craft_cli import pipeline, planning, plans
from craft_cli.cache import bundle
from craft_cli.cache.artifacts import resolve_artifact
from craft_cli.cache.files import hash_tree
from craft_cli.cache.store import Cache
from craft_cli.recipe import parse_recipe
from stages.common.errors import BadInput
from stages.common.stage import Stage

FAKE_RECIPE = """
[collect]
task = "shaft_in_hole"
episodes = 2
[train]
variants = ["base"]
steps = 5
[eval]
trials = 1
"""


def fake_run(name: str, out_dir: Path) -> Path:
    """Writes what each stage would: a train its weights and logs, an eval its results and a
    video; every stage a marker that says it ran."""
    (out_dir / "ran").write_text("yes")
    if name == "train":
        (out_dir / "model.safetensors").write_bytes(b"w" * 4096)
        (out_dir / "metrics.jsonl").write_text('{"step": 1, "loss": 0.5}\n')
        (out_dir / "summary.json").write_text('{"steps": 5}')
    if name == "eval":
        (out_dir / "results.json").write_text('{"successes": 1}')
        (out_dir / "videos").mkdir()
        (out_dir / "videos" / "trial_0.mp4").write_bytes(b"v" * 8192)
    return out_dir


def loader(name: str) -> Stage:
    return fake_stage(name, lambda config, inputs, out_dir, progress=None, **runtime:
                      fake_run(name, out_dir))


def fake_plan() -> plans.Plan:
    return planning.plan_recipe(parse_recipe(FAKE_RECIPE, "b.toml"), loader, None)


def built(tmp_path: Path) -> tuple[plans.Plan, dict[str, Path]]:
    """The fake recipe run into a cache: its plan and each stage's artifact."""
    plan = fake_plan()
    outcomes = pipeline.execute(plan, Cache(tmp_path / "cache"))
    return plan, {s.stage: o.path for s, o in zip(plan.steps, outcomes)}


def test_pack_keeps_results_and_logs_and_unpacks_them_checked(tmp_path: Path) -> None:
    plan, paths = built(tmp_path)
    done = bundle.pack(paths.values(), tmp_path / "bundle")
    stages = sorted(p.parent.name for p in done.added)
    assert stages == sorted({"collect", "convert", "train", "eval"})  # no report
    again = bundle.pack(paths.values(), tmp_path / "bundle")
    assert not again.added and len(again.present) == 4
    other = bundle.pack(paths.values(), tmp_path / "bundle2")  # the same bytes each time
    for a, b in zip(sorted(done.added), sorted(other.added)):
        assert a.read_bytes() == b.read_bytes()

    fresh = Cache(tmp_path / "fresh")
    unpacked = bundle.unpack(fresh, tmp_path / "bundle")
    assert len(unpacked.added) == 4
    ev = plan.step(next(s.id for s in plan.steps if s.stage == "eval"))
    tr = plan.step(next(s.id for s in plan.steps if s.stage == "train"))
    hit = fresh.lookup("eval", ev.key)
    assert hit is not None and (hit / "results.json").read_text() == '{"successes": 1}'
    assert not (hit / "videos").exists()  # left out, and said so
    assert json.loads((hit / "manifest.json").read_text())["left_out"] == {
        "videos/trial_0.mp4": 8192}
    assert fresh.lookup("train", tr.key) is None  # its logs are no policy
    logs = fresh.artifact_dir("train", tr.key)
    assert (logs / "metrics.jsonl").is_file() and not (logs / "model.safetensors").exists()
    assert fresh.find(tr.key[:8]) is None  # `craft eval <prefix>` is not handed the logs
    checked, problems = fresh.verify(quarantine=False)
    assert checked == 4 and not problems
    assert bundle.unpack(fresh, tmp_path / "bundle").present  # what it has stays
    other = fresh.root / ".work" / "late"  # one built while unpacking: never replaced
    other.mkdir(parents=True)
    assert not fresh.install("eval", ev.key, other) and fresh.lookup("eval", ev.key) == hit
    with pytest.raises(BadInput, match="only the logs"):
        resolve_artifact(fresh, str(logs), "train", "CKPT")


def test_a_lean_bundle_leaves_out_traces_and_the_per_step_log(tmp_path: Path) -> None:
    plan, paths = built(tmp_path)
    (paths["eval"] / "traces").mkdir()
    (paths["eval"] / "traces" / "trial_0.npz").write_bytes(b"t" * 100)
    (paths["train"] / "reliance.jsonl").write_text('{"step": 1, "images": 0.1}\n')
    for stage in ("eval", "train"):  # as built: these files in their manifests
        manifest = json.loads((paths[stage] / "manifest.json").read_text())
        manifest["files"] = hash_tree(paths[stage])
        manifest["total_bytes"] = sum(m["size"] for m in manifest["files"].values())
        (paths[stage] / "manifest.json").write_text(json.dumps(manifest))
    bundle.pack(paths.values(), tmp_path / "lean", lean=True)
    fresh = Cache(tmp_path / "fresh")
    bundle.unpack(fresh, tmp_path / "lean")
    ev = next(s for s in plan.steps if s.stage == "eval")
    tr = next(s for s in plan.steps if s.stage == "train")
    hit = fresh.lookup("eval", ev.key)
    assert hit is not None and not (hit / "traces").exists()
    logs = fresh.artifact_dir("train", tr.key)
    assert sorted(p.name for p in logs.iterdir()) == ["manifest.json", "reliance.jsonl",
                                                      "summary.json"]


def test_a_cached_step_needs_nothing_upstream(tmp_path: Path) -> None:
    plan, paths = built(tmp_path)
    fresh = Cache(tmp_path / "fresh")
    bundle.unpack(fresh, _packed(paths, tmp_path))
    statuses = {s.step.stage: s for s in pipeline.status(plan, fresh)}
    assert statuses["eval"].hit and statuses["report"].runs
    assert not statuses["train"].runs and not statuses["collect"].runs
    assert statuses["train"].wall_s is not None  # the record keeps its build time
    outcomes = pipeline.execute(plan, fresh)
    assert [o.stage for o in outcomes] == ["eval", "report"]
    assert outcomes[0].hit and not outcomes[1].hit
    assert not (fresh.artifact_dir("collect", plan.steps[0].key) / "ran").exists()
    assert [o.stage for o in pipeline.execute(plan, fresh)] == ["report"]  # all it needs
    # an eval the cache lacks brings back its policy and, before it, its data
    for stage in ("eval", "report"):
        fresh._discard(fresh.artifact_dir(stage, next(s for s in plan.steps
                                                      if s.stage == stage).key))
    outcomes = pipeline.execute(plan, fresh)
    assert [o.stage for o in outcomes] == [s.stage for s in plan.steps]
    tr = next(s for s in plan.steps if s.stage == "train")
    assert fresh.lookup("train", tr.key) is not None  # the logs replaced by the policy


def _packed(paths: dict[str, Path], tmp_path: Path) -> Path:
    bundle.pack(paths.values(), tmp_path / "bundle")
    return tmp_path / "bundle"


def test_a_truncated_or_altered_archive_is_refused_by_name(tmp_path: Path) -> None:
    _, paths = built(tmp_path)
    where = _packed(paths, tmp_path)
    archive = next((where / "eval").glob("*.tar.gz"))
    good = archive.read_bytes()
    archive.write_bytes(good[: len(good) // 2])
    fresh = Cache(tmp_path / "fresh")
    with pytest.raises(BadInput, match=archive.name):
        bundle.unpack(fresh, where)
    assert not (fresh.root / "eval").exists() or not any((fresh.root / "eval").iterdir())
    assert not any((fresh.root / ".work").iterdir())  # nothing half-written left

    members = {}  # the same archive with results.json changed
    with tarfile.open(fileobj=io.BytesIO(good), mode="r:gz") as tar:
        for m in tar.getmembers():
            members[m.name] = tar.extractfile(m).read()
    members["results.json"] = b'{"successes": 9}'
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as gz, \
            tarfile.open(fileobj=gz, mode="w") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    archive.write_bytes(buf.getvalue())
    with pytest.raises(BadInput, match="results.json does not match"):
        bundle.unpack(Cache(tmp_path / "fresh2"), where)
    with pytest.raises(BadInput, match="no such directory"):
        bundle.unpack(fresh, tmp_path / "nowhere")


def test_the_real_chain_packed_and_unpacked_rebuilds_the_report_alone(tmp_path: Path) -> None:
    recipe = tmp_path / "tiny.toml"
    recipe.write_text(RECIPE.format(steps=6))
    first = craft(tmp_path / "cache", "run", str(recipe), "--json")
    assert first.returncode == 0, first.stderr
    report = Path(json.loads(first.stdout.strip().splitlines()[-1])["artifact"])
    packed = craft(tmp_path / "cache", "cache", "pack", str(recipe), str(tmp_path / "b"),
                   "--json")
    assert packed.returncode == 0, packed.stderr
    assert json.loads(packed.stdout)["added"] == 4  # collect, convert, train, eval
    assert craft(tmp_path / "c2", "cache", "unpack", str(tmp_path / "b")).returncode == 0
    listed = craft(tmp_path / "c2", "cache", "ls").stdout
    ev = next(s for s in json.loads(first.stdout.strip().splitlines()[-1])["steps"]
              if s["stage"] == "eval")
    refused = craft(tmp_path / "c2", "export", "policy", ev["key"][:12], "--out",
                    str(tmp_path / "p"))
    assert refused.returncode == 2 and "only its logs" in refused.stderr
    assert "(no videos)" in listed and "(logs only)" in listed and "(record only)" in listed
    dry = craft(tmp_path / "c2", "run", str(recipe), "--dry-run", "--json")
    runs = {s["stage"]: (s["hit"], s["runs"]) for s in json.loads(dry.stdout)["steps"]}
    assert runs == {"collect": (False, False), "convert": (False, False),
                    "train": (False, False), "eval": (True, False), "report": (False, True)}
    second = craft(tmp_path / "c2", "run", str(recipe), "--json")
    assert second.returncode == 0, second.stderr
    assert "3 not needed" in second.stderr
    again = Path(json.loads(second.stdout.strip().splitlines()[-1])["artifact"])
    assert (again / "report.md").read_text() == (report / "report.md").read_text()
