"""Paired comparisons in the report (stages/report/paired.py): a variant against base on the
same held-out scenes, Δ over training seeds, a bootstrap interval over scenes within seeds."""

from __future__ import annotations

import json

import numpy as np

from stages import report
from stages.report.curves import with_runs
from stages.report.loading import load_result
from stages.report.paired import paired_comparisons


def _result(root, name: str, variant: str, seed: int, outcomes: list[int], split: str = "eval",
            first: int = 3000, train: dict | None = None, policy: str = "flow"):
    art = root / name
    art.mkdir()
    seeds = list(range(first, first + len(outcomes)))
    (art / "results.json").write_text(json.dumps({
        "task": "shaft_in_hole", "variant": "nominal", "policy": policy, "train_variant": variant,
        "trials": len(outcomes), "successes": sum(outcomes), "seeds": seeds, "split": split,
        "seed_stream": "eval",
        "trial_records": [{"seed": s, "success": bool(o)} for s, o in zip(seeds, outcomes)],
        "checkpoint": {"steps": 300, "seed": seed,
                       "train": {"seed": seed, "steps": 300, **(train or {})}}}))
    return art


def test_craft_against_base_trial_against_trial(tmp_path) -> None:
    rng = np.random.default_rng(1)
    arts, diffs = [], []
    for seed in (0, 1, 2):
        base = (rng.random(20) < 0.3).astype(int).tolist()
        craft = [1 if b else int(rng.random() < 0.6) for b in base]  # never worse, often better
        diffs.append(np.mean(craft) - np.mean(base))
        arts += [_result(tmp_path, f"b{seed}", "base", seed, base),
                 _result(tmp_path, f"c{seed}", "craft", seed, craft)]
    # a diagnostic on the training scenes is never paired
    arts.append(_result(tmp_path, "t0", "craft", 0, [1] * 20, split="train", first=0))
    results = with_runs(load_result(a) for a in arts)
    (p,) = paired_comparisons(results)
    assert (p.a, p.b, p.seeds, p.scenes) == ("craft", "base", (0, 1, 2), 60)
    assert abs(p.delta - np.mean(diffs)) < 1e-12 and p.delta > 0
    assert p.low <= p.delta <= p.high and p.low > 0 and p.reading == "holds"
    assert paired_comparisons(results) == [p]  # the bootstrap has its own seed
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    md = (out / "report.md").read_text()
    assert "## Paired comparisons (held-out scenes)" in md
    assert "| shaft_in_hole | nominal | flow | craft − base | 0, 1, 2 | 60 |" in md
    assert "+35.4 pp (π0, Table I, 5 tasks)" in md
    (row,) = json.loads((out / "summary.json").read_text())["paired"]
    assert row["reading"] == "holds" and row["scenes"] == 60


def test_only_the_scenes_and_seeds_both_rolled_out_are_paired(tmp_path) -> None:
    arts = [_result(tmp_path, "b0", "base", 0, [0, 1, 0, 1]),
            _result(tmp_path, "c0", "craft", 0, [0, 1], first=3002),  # scenes 3002, 3003
            _result(tmp_path, "c1", "craft", 1, [1, 1, 1, 1])]  # base has no seed 1
    (p,) = paired_comparisons(with_runs(load_result(a) for a in arts))
    assert p.seeds == (0,) and p.scenes == 2
    assert (p.rate_a, p.rate_b, p.delta) == (0.5, 0.5, 0.0)
    assert p.reading == "cannot be told"


def test_each_run_of_a_grid_is_paired_with_the_base_trained_once(tmp_path) -> None:
    arts = [_result(tmp_path, "b0", "base", 0, [0, 0, 1, 0])]
    arts += [_result(tmp_path, f"c{lam}", "craft", 0, outcomes, train={"lambda_calibrate": lam})
             for lam, outcomes in ((0.1, [1, 1, 1, 0]), (1.0, [0, 0, 1, 0]))]
    pairs = paired_comparisons(with_runs(load_result(a) for a in arts))
    assert [(p.run, p.delta) for p in pairs] == [("lambda_calibrate=0.1", 0.5),
                                                 ("lambda_calibrate=1.0", 0.0)]


def test_craft_is_paired_with_factr_on_the_one_backbone_factr_trains(tmp_path) -> None:
    """FACTR is ACT's (the paper's baseline row): CRAFT of each backbone against it, on the
    same scenes and seeds, the comparison naming FACTR's backbone."""
    arts = []
    for seed in (0, 1):
        arts += [_result(tmp_path, f"f{seed}", "factr", seed, [0, 1, 0, 0], policy="act"),
                 _result(tmp_path, f"c{seed}", "craft", seed, [1, 1, 0, 1]),
                 _result(tmp_path, f"d{seed}", "craft", seed, [0, 1, 0, 0], policy="diffusion")]
    pairs = paired_comparisons(with_runs(load_result(a) for a in arts))
    assert [(p.policy, p.a, p.b, p.b_policy, p.seeds, p.delta) for p in pairs] == [
        ("diffusion", "craft", "factr", "act", (0, 1), 0.0),
        ("flow", "craft", "factr", "act", (0, 1), 0.5)]
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    assert "| shaft_in_hole | nominal | flow | craft − factr on act | 0, 1 | 8 |" in (
        out / "report.md").read_text()


def test_craft_is_paired_with_force_the_bottleneck_over_torque_alone(tmp_path) -> None:
    """CRAFT − force reads what the bottleneck adds to torque as proprioception (the paper has
    no +force row: no claim beside it); +force − base, what torque adds."""
    arts = [_result(tmp_path, "b0", "base", 0, [0, 0, 0, 1]),
            _result(tmp_path, "f0", "force", 0, [1, 1, 0, 1]),
            _result(tmp_path, "c0", "craft", 0, [1, 0, 0, 1])]
    pairs = paired_comparisons(with_runs(load_result(a) for a in arts))
    assert [(p.a, p.b, p.delta) for p in pairs] == [("craft", "base", 0.25),
                                                     ("craft", "force", -0.25),
                                                     ("force", "base", 0.5)]
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    md = (out / "report.md").read_text()
    assert "| shaft_in_hole | nominal | flow | craft − force | 0 | 4 |" in md
