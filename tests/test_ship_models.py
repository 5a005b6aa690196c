"""tools/ship_models.py: which of a report's evaluations ship (held-out nominal, final, the
backbone, variants and training seed asked), one per name."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tools_support import load_tool


def _eval(cache: Path, key: str, task: str, variant: str = "craft", policy: str = "flow",
          seed: int = 0, split: str = "eval", scene: str = "nominal", snapshot: int = 0) -> dict:
    art = cache / "eval" / key
    art.mkdir(parents=True)
    (art / "results.json").write_text(json.dumps({
        "task": task, "variant": scene, "policy": policy, "train_variant": variant,
        "split": split, "successes": 3, "trials": 20, "seeds": list(range(3000, 3020)),
        "checkpoint": {"seed": seed}}))
    (art / "manifest.json").write_text(json.dumps({"stage": "eval",
                                                   "config": {"snapshot": snapshot}}))
    return {"key": key * 4, "path": f"eval/{key}"}


def test_only_the_held_out_final_policies_asked_for_ship(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    inputs = [_eval(cache, "a" * 16, "shaft_in_hole"),
              _eval(cache, "b" * 16, "shaft_in_hole", variant="base"),
              _eval(cache, "c" * 16, "flip_carton"),
              _eval(cache, "d" * 16, "flip_carton", seed=1),  # another training seed
              _eval(cache, "e" * 16, "flip_carton", policy="diffusion"),
              _eval(cache, "f" * 16, "flip_carton", split="valid"),  # a choice's scenes
              _eval(cache, "g" * 16, "flip_carton", variant="base", snapshot=400),
              _eval(cache, "h" * 16, "flip_carton", scene="ood-object"),
              _eval(cache, "i" * 16, "flip_carton", variant="vib")]
    report = tmp_path / "report"
    report.mkdir()
    (report / "manifest.json").write_text(json.dumps({"inputs": {"results": inputs}}))
    chosen = load_tool("ship_models").picks(report, cache, "flow", ["base", "craft"], 0)
    assert [(name, art.name) for name, art, _ in chosen] == [
        ("flip_carton-flow-craft", "c" * 16), ("shaft_in_hole-flow-base", "b" * 16),
        ("shaft_in_hole-flow-craft", "a" * 16)]
    inputs.append(_eval(cache, "j" * 16, "shaft_in_hole"))  # a second run of one name
    (report / "manifest.json").write_text(json.dumps({"inputs": {"results": inputs}}))
    with pytest.raises(SystemExit, match="two evaluations would ship as shaft_in_hole-flow-craft"):
        load_tool("ship_models").picks(report, cache, "flow", ["base", "craft"], 0)
