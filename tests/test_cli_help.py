"""The command line's help, its import cost, and bad input in a real subprocess (exit 2, one
line, no traceback); the stage commands over fake stages: test_cli.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from cli_support import CACHE_COMMANDS, COMMANDS, RECIPE, ROOT, Calls, craft, fake_stages, last_line  # noqa: F401
from typer.testing import CliRunner

from craft_cli.app import app

# --------------------------------------------------------------------------------------------
# help and import cost


def test_help_lists_every_command() -> None:
    result = craft("--help")
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.stdout
    for command in CACHE_COMMANDS:
        sub = craft(*command.split(), "--help")
        assert sub.exit_code == 0 and "--cache-dir" in sub.stdout and "--json" in sub.stdout


def test_train_help_lists_the_backbones_variants_and_resume() -> None:
    from stages.policy.variants import POLICIES, VARIANTS

    result = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "250"})
    assert result.exit_code == 0
    text = " ".join(result.stdout.split())
    for name in (*POLICIES, *VARIANTS):
        assert f"{name} (" in text, name
    assert {"flow", "diffusion", "act"} <= set(POLICIES)
    assert {"craft", "base", "vib", "force", "factr"} <= set(VARIANTS)
    assert "--restart" in text and "--device" in text


def test_collect_and_eval_take_the_scene_as_scene_too(calls: Calls) -> None:
    """train's --variant is the model's; collect's and eval's is the scene's, also --scene."""
    for command in ("collect", "eval"):
        result = CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "250"})
        assert result.exit_code == 0 and "--variant,--scene" in result.stdout, command
    by_scene = craft("collect", "peg", "--episodes", "1", "--scene", "nominal", "--json")
    by_variant = craft("collect", "peg", "--episodes", "1", "--variant", "nominal", "--json")
    assert by_scene.exit_code == 0, by_scene.output
    assert json.loads(by_scene.stdout)["artifact"] == json.loads(by_variant.stdout)["artifact"]


def test_pretrain_then_train_from_its_base(calls: Calls) -> None:
    raw = Path(last_line(craft("collect", "peg", "--episodes", "2").stdout))
    dataset = Path(last_line(craft("convert", str(raw)).stdout))
    out = craft("pretrain", str(dataset), str(dataset), "--steps", "3", "--json")
    assert out.exit_code == 0, out.output
    summary = json.loads(out.stdout)
    assert summary["stage"] == "pretrain"
    assert summary["inputs"] == {"datasets": str([dataset, dataset])}
    base = Path(summary["artifact"])
    trained = craft("train", str(dataset), "--base", base.name[:8], "--json")
    assert trained.exit_code == 0, trained.output
    assert json.loads(trained.stdout)["inputs"] == {"dataset": str(dataset), "base": str(base)}
    # eval finds the task through the dataset, not the base (which has none)
    evaluated = craft("eval", json.loads(trained.stdout)["artifact"], "--json")
    assert evaluated.exit_code == 0, evaluated.output
    assert "task='peg'" in (Path(json.loads(evaluated.stdout)["artifact"]) / "eval.txt").read_text()
    both = craft("train", str(dataset), "--base", str(base), "--from-scratch")
    assert both.exit_code == 2 and "exclude each other" in both.stderr
    wrong = craft("train", str(dataset), "--base", str(dataset))
    assert wrong.exit_code == 2 and "expected pretrain" in wrong.stderr


def test_a_policy_exported_out_of_the_cache_is_the_same_base(calls: Calls, tmp_path) -> None:
    raw = Path(last_line(craft("collect", "peg", "--episodes", "2").stdout))
    dataset = Path(last_line(craft("convert", str(raw)).stdout))
    base = Path(last_line(craft("pretrain", str(dataset), "--steps", "3").stdout))
    shipped = tmp_path / "models" / "peg_base"
    out = craft("export", "policy", base.name[:8], "--out", str(shipped), "--json")
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["key"].startswith(base.name)  # the dir: a prefix of the key
    assert (shipped / "manifest.json").is_file()
    assert sorted(p.name for p in shipped.iterdir()) == sorted(p.name for p in base.iterdir())
    first = craft("train", str(dataset), "--base", str(base), "--json")
    again = craft("train", str(dataset), "--base", str(shipped), "--json")
    assert first.exit_code == again.exit_code == 0, again.output
    # keyed by the base's key, not its path: the fine-tune from the copy is the cached one
    assert json.loads(again.stdout)["artifact"] == json.loads(first.stdout)["artifact"]
    assert calls.stages().count("train") == 1
    refused = craft("export", "policy", str(shipped), "--out", str(base.parent / "copy"))
    assert refused.exit_code == 2 and "inside the craft cache" in refused.stderr
    kept = craft("export", "policy", str(shipped), "--out", str(shipped))
    assert kept.exit_code == 2 and "not empty" in kept.stderr
    wrong = craft("export", "policy", str(dataset), "--out", str(tmp_path / "x"))
    assert wrong.exit_code == 2 and "not a pretrain or train artifact" in wrong.stderr


def test_a_policy_exported_from_its_evaluation_is_rolled_out_as_it_was(calls: Calls,
                                                                        tmp_path) -> None:
    """`export policy EVAL`: the policy that evaluation rolled out, and execution.json with
    how; `craft eval` of the export takes those settings unless given, so it is the same
    evaluation (the same key: cached here)."""
    from craft_cli.cache.files import cheap_check, read_manifest

    raw = Path(last_line(craft("collect", "peg", "--episodes", "2").stdout))
    dataset = Path(last_line(craft("convert", str(raw)).stdout))
    trained = Path(last_line(craft("train", str(dataset), "--steps", "3").stdout))
    evaluated = craft("eval", str(trained), "--action-steps", "4", "--json")
    assert evaluated.exit_code == 0, evaluated.output
    first = json.loads(evaluated.stdout)["artifact"]
    shipped = tmp_path / "models" / "peg-flow"
    out = craft("export", "policy", first, "--out", str(shipped), "--json")
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["key"].startswith(trained.name)  # the policy's key
    execution = json.loads((shipped / "execution.json").read_text())
    assert execution["action_steps"] == 4 and execution["evaluated"]["task"] == "peg"
    manifest = read_manifest(shipped)
    assert manifest is not None and "execution.json" in manifest["files"]
    assert cheap_check(shipped, manifest) is None
    again = craft("eval", str(shipped), "--json")
    assert again.exit_code == 0, again.output
    assert "as evaluated (peg-flow/execution.json): action_steps 4" in again.stderr
    assert json.loads(again.stdout)["artifact"] == first and calls.stages().count("eval") == 1
    snap = tmp_path / "snapshot_eval"
    snap.mkdir()
    (snap / "manifest.json").write_text(json.dumps({"stage": "eval", "key": "e" * 64,
                                                    "config": {"snapshot": 400}, "files": {}}))
    refused = craft("export", "policy", str(snap), "--out", str(tmp_path / "s"))
    assert refused.exit_code == 2 and "an evaluation of the snapshot at step 400" in refused.stderr
    other = craft("eval", str(shipped), "--action-steps", "8", "--json")
    assert other.exit_code == 0 and json.loads(other.stdout)["artifact"] != first
    assert "action_steps=8" in (Path(json.loads(other.stdout)["artifact"]) / "eval.txt"
                                ).read_text()


def test_a_slim_export_leaves_out_snapshots_and_the_training_log(tmp_path) -> None:
    """--slim: the weights, config and summaries only; the manifest lists what was copied
    (so the copy checks whole) and names what it left out, under the same key."""
    from craft_cli.cache.files import cheap_check, read_manifest

    art = tmp_path / "train_art"
    files = {"model.safetensors": b"w" * 64, "config.json": b"{}", "summary.json": b"{}",
             "metrics.jsonl": b"m" * 500, "snapshots/step_10/model.safetensors": b"s" * 64}
    listed = {}
    for rel, data in files.items():
        (art / rel).parent.mkdir(parents=True, exist_ok=True)
        (art / rel).write_bytes(data)
        listed[rel] = {"size": len(data), "sha256": "0" * 64}
    (art / "manifest.json").write_text(json.dumps(
        {"key": "c" * 64, "stage": "train", "files": listed,
         "total_bytes": sum(len(d) for d in files.values())}))
    out = craft("export", "policy", str(art), "--out", str(tmp_path / "slim"), "--slim",
                "--json")
    assert out.exit_code == 0, out.output
    assert json.loads(out.stdout)["bytes"] == 64 + 2 + 2
    slim = tmp_path / "slim"
    assert sorted(str(p.relative_to(slim)) for p in slim.rglob("*") if p.is_file()) == [
        "config.json", "manifest.json", "model.safetensors", "summary.json"]
    manifest = read_manifest(slim)
    assert manifest is not None and manifest["key"] == "c" * 64
    assert cheap_check(slim, manifest) is None  # its own listing: whole
    assert manifest["left_out"] == {"metrics.jsonl": 500,
                                    "snapshots/step_10/model.safetensors": 64}
    full = craft("export", "policy", str(art), "--out", str(tmp_path / "full"))
    assert full.exit_code == 0 and (tmp_path / "full" / "snapshots").is_dir()


def test_importing_the_app_imports_no_heavy_module() -> None:
    """The options come from the stage configs, so the app imports the stage modules: those
    (and what their configs need) import nothing heavy until a stage runs."""
    code = ("import sys, craft_cli.app\n"
            "heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'mujoco', 'pinocchio',"
            " 'numpy', 'h5py', 'matplotlib', 'sentence_transformers')"
            " or m.startswith(('stages.tasks', 'stages.data'))"
            " or m.startswith('stages.sim.') and m != 'stages.sim.clocks'"
            " or m.startswith('stages.policy.')"
            " and m not in ('stages.policy.variants', 'stages.policy.config')]\n"
            "print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------------------------
# bad input: exit 2, one line, no traceback (real subprocess, real stages never imported)


def _run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "CRAFT_CACHE_DIR": str(cwd / "cache")}
    return subprocess.run([sys.executable, "-m", "craft_cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, check=False)


def test_missing_recipe_exits_2_with_one_line(tmp_path: Path) -> None:
    out = _run_cli("run", "missing.toml", cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr == "error: recipe missing.toml: no such file\n"
    assert "Traceback" not in out.stdout + out.stderr


def test_recipe_with_unknown_key_exits_2_naming_it(tmp_path: Path) -> None:
    (tmp_path / "r.toml").write_text('[collect]\ntask = "peg"\n[train]\nstpes = 3\n')
    out = _run_cli("run", "r.toml", cwd=tmp_path)
    assert out.returncode == 2 and len(out.stderr.splitlines()) == 1
    assert "unknown key 'stpes' in [train]" in out.stderr and "Traceback" not in out.stderr


def test_missing_artifact_exits_2(tmp_path: Path) -> None:
    out = _run_cli("convert", str(tmp_path / "nothing"), cwd=tmp_path)
    assert out.returncode == 2 and len(out.stderr.splitlines()) == 1
    assert out.stderr.startswith("error: RAW ") and "no such artifact" in out.stderr


