"""The paper's "force first, vision later", read from the reliance curves
(stages/report/reliance.py): each CRAFT run beside base's of its seed, with intervals."""

from __future__ import annotations

import json
from pathlib import Path

from test_report import write_results

from stages import report


def _run(root: Path, name: str, variant: str, seed: int, proprio: list[float],
         images: list[float], split: str = "eval", t_decay: float = 200.0) -> Path:
    art = write_results(root, name, variant, successes=1)
    data = json.loads((art / "results.json").read_text())
    data["checkpoint"].update(seed=seed, train={"t_decay": t_decay, "steps": 600})
    data["split"] = split
    (art / "results.json").write_text(json.dumps(data))
    (root / f"train-{name}" / "reliance.jsonl").write_text("\n".join(
        json.dumps({"step": s, "proprio": p, "images": i})
        for s, p, i in zip((100, 200, 400, 600), proprio, images)))
    return art


def test_force_first_vision_later_holds_where_every_pair_shows_it(tmp_path: Path) -> None:
    arts = []
    for seed in range(3):
        arts.append(_run(tmp_path, f"b{seed}", "base", seed, [0.2] * 4, [0.2] * 4))
        # CRAFT: proprio leads while λ is large (steps <= T_decay 200), images come back
        arts.append(_run(tmp_path, f"c{seed}", "craft", seed, [0.3, 0.3, 0.2, 0.2],
                         [0.05 + 0.01 * seed, 0.1, 0.15, 0.16 + 0.01 * seed]))
    out = tmp_path / "out"
    text = report.run(report.ReportConfig(), {"results": arts}, out).read_text()
    assert "## Force first, vision later (the reliance curves)" in text
    # seed 0: shares 0.3/0.35 and 0.3/0.4 early (mean 80%) against base's 50%: +30 points
    assert "| shaft_in_hole | flow | 0 | 200 | 80% | 50% | +30 pts | 80% |" in text
    found = json.loads((out / "summary.json").read_text())["force_first_vision_later"]
    assert [r["reading"] for r in found["readings"]] == ["holds", "holds", "holds"]
    assert len(found["pairs"]) == 3


def test_vision_that_never_returns_does_not_hold_and_validation_runs_are_left_out(
        tmp_path: Path) -> None:
    arts = []
    for seed in range(3):
        arts.append(_run(tmp_path, f"b{seed}", "base", seed, [0.2] * 4, [0.2] * 4))
        arts.append(_run(tmp_path, f"c{seed}", "craft", seed, [0.3] * 4, [0.02] * 4))
    # a grid's run on validation scenes: a choice, not a reported figure
    arts.append(_run(tmp_path, "v0", "craft", 0, [0.0] * 4, [0.5] * 4, split="valid"))
    out = tmp_path / "out"
    report.run(report.ReportConfig(), {"results": arts}, out)
    found = json.loads((out / "summary.json").read_text())["force_first_vision_later"]
    assert [r["reading"] for r in found["readings"]] == ["holds", "does not hold",
                                                         "does not hold"]
    assert {p["seed"] for p in found["pairs"]} == {0, 1, 2} and len(found["pairs"]) == 3
    alone = report.run(report.ReportConfig(), {"results": arts[1:2]}, tmp_path / "alone")
    assert "Force first, vision later" not in alone.read_text()  # no base run to pair with


def test_the_early_window_reaches_the_first_logged_point_where_t_decay_comes_before_it(
        tmp_path: Path) -> None:
    """T_decay 50 steps, the reliance first logged at step 100: the window is that point."""
    arts = [_run(tmp_path, "b0", "base", 0, [0.2] * 4, [0.2] * 4, t_decay=50.0),
            _run(tmp_path, "c0", "craft", 0, [0.3, 0.2, 0.2, 0.2], [0.1, 0.2, 0.2, 0.2],
                 t_decay=50.0)]
    text = report.run(report.ReportConfig(), {"results": arts}, tmp_path / "out").read_text()
    # step 100 only: 0.3 / 0.4 = 75% against base's 50%
    assert "| shaft_in_hole | flow | 0 | 100 | 75% | 50% | +25 pts | 100% |" in text
