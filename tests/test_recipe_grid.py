"""A recipe's grid of training settings (``[train] grid``, craft_cli/recipe_grid.py): every
combination a run of its own for the variants it names, beside ``runs``; bad grids named."""

from __future__ import annotations

import re

import pytest
from test_recipe import error, parse

from stages.common.errors import BadInput

TEXT = """
[collect]
task = "shaft_in_hole"
[pretrain]
steps = 5
[train]
variants = ["base", "craft"]
steps = 3
grid = { lambda_calibrate = [0.01, 0.1, 1.0], t_decay_fraction = [0.1, 0.3] }
grid_variants = ["craft"]
"""


def _trains(text: str) -> list:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    plan = plan_recipe(parse(text), loader=load_stage, tasks=None)
    return [s for s in plan.steps if s.stage == "train"]


def test_every_combination_is_a_run_of_its_own_for_the_grid_variants() -> None:
    trains = _trains(TEXT)
    base = [s for s in trains if s.config.variant == "base"]
    craft = [s for s in trains if s.config.variant == "craft"]
    assert [s.id for s in base] == ["train shaft_in_hole flow/base seed 0"]
    assert len(craft) == 6
    assert {(s.config.lambda_calibrate, s.config.t_decay_fraction) for s in craft} == {
        (a, b) for a in (0.01, 0.1, 1.0) for b in (0.1, 0.3)}
    assert craft[0].id == ("train shaft_in_hole flow/craft seed 0 run lambda_calibrate=0.01 "
                           "t_decay_fraction=0.1")
    assert {s.inputs["base"] for s in trains} == {"pretrain flow"}  # a grid never pretrains
    # without grid_variants every variant trains the grid
    assert len(_trains(TEXT.replace('grid_variants = ["craft"]\n', ""))) == 12


def test_a_grid_multiplies_the_runs_and_keeps_each_runs_base() -> None:
    text = TEXT.replace("steps = 3\n", 'steps = 3\nruns = { a = {}, b = { pretrain = '
                        '{ keypoint_stride = 16 }, lr = 1e-3 } }\n')
    trains = _trains(text)
    craft = [s for s in trains if s.config.variant == "craft"]
    assert len(craft) == 12 and len([s for s in trains if s.config.variant == "base"]) == 2
    b = [s for s in craft if s.id.split(" run ")[1].startswith("b ")]
    assert len(b) == 6 and all(s.config.lr == 1e-3 for s in b)
    assert {s.inputs["base"] for s in b} == {"pretrain flow run b"}
    assert {s.inputs["base"] for s in craft if s not in b} == {"pretrain flow"}


@pytest.mark.parametrize(("grid", "expected"), [
    ('grid = { lambda_calibrate = 1.0 }',
     r"'grid' in \[train\]: 'lambda_calibrate' must be a non-empty array of its values, got"),
    ('grid = { lambda_calibrate = [] }', "must be a non-empty array"),
    ('grid = { lambda_calibrate = [0.1, 0.1] }', "'lambda_calibrate' lists a value twice"),
    ('grid = { pretrain = [1] }', "'pretrain' cannot be a grid's"),
    ('grid = { lambda_calibrate = [0.1] }\ngrid_variants = ["vib"]',
     r"'grid_variants' in \[train\] names 'vib', not in \[train\] variants \(base, craft\)"),
    ('grid_variants = ["craft"]', r"'grid_variants' in \[train\] needs 'grid'"),
])
def test_a_bad_grid_is_named(grid: str, expected: str) -> None:
    lines = [x for x in TEXT.splitlines() if not x.startswith("grid")]
    text = "\n".join(lines).replace("steps = 3", f"steps = 3\n{grid}")
    assert re.search(expected, error(text))


def test_a_bad_value_in_the_grid_names_its_run() -> None:
    text = TEXT.replace("[0.01, 0.1, 1.0]", '[0.01, "x"]')
    with pytest.raises(BadInput, match=r"\[train\] grid \(run 'lambda_calibrate=x "
                       r"t_decay_fraction=0.1'\): train.lambda_calibrate must be a number"):
        _trains(text)


def _result(root, name: str, train: dict, step: int, successes: int, split: str = "valid",
            variant: str = "craft", task: str = "shaft_in_hole"):
    import json

    art = root / name
    art.mkdir()
    (art / "results.json").write_text(json.dumps({
        "task": task, "variant": "nominal", "policy": "flow", "train_variant": variant,
        "trials": 10, "successes": successes, "seeds": list(range(5000, 5010)), "split": split,
        "seed_stream": "eval", "trial_records": [],
        "checkpoint": {"steps": 300, "seed": 0, "step": step, "epochs": step / 10,
                       "train": {"seed": 0, "steps": 300, **train}}}))
    return art


def test_the_report_tabulates_a_grid_of_two_settings(tmp_path) -> None:
    import json

    from stages import report

    arts = []
    for i, (lam, frac) in enumerate((a, b) for a in (0.01, 0.1, 1.0) for b in (0.1, 0.3)):
        train = {"lambda_calibrate": lam, "t_decay_fraction": frac}
        arts += [_result(tmp_path, f"r{i}a", train, 150, i), _result(tmp_path, f"r{i}b", train,
                                                                     300, i + 1)]
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    md = (out / "report.md").read_text()
    assert "## The grid: shaft_in_hole, flow/craft (validation scenes)" in md
    assert ("| lambda_calibrate \\ t_decay_fraction | t_decay_fraction=0.1 | "
            "t_decay_fraction=0.3 |") in md
    # run 3 (λ 0.1, T 0.3): final 4/10, along its curve 3 + 4 of 20
    assert "| lambda_calibrate=0.1 | 3/10 · 5/20 | 4/10 · 7/20 |" in md
    (grid,) = json.loads((out / "summary.json").read_text())["grids"]
    assert grid["settings"] == ["lambda_calibrate", "t_decay_fraction"]
    assert {"values": ["1.0", "0.3"], "final": [6, 10], "curve": [11, 20]} in grid["cells"]


def test_the_grid_chooses_over_every_task_it_ran_on(tmp_path) -> None:
    """Each task alone would choose differently; the choice sums the curves of both."""
    import json

    from stages import report

    arts = []
    per_task = {"shaft_in_hole": {0.01: 9, 0.1: 6, 1.0: 0}, "flip_carton": {0.01: 1, 0.1: 7,
                                                                           1.0: 10}}
    for task, successes in per_task.items():
        for lam, s in successes.items():
            train = {"lambda_calibrate": lam}
            arts += [_result(tmp_path, f"{task}{lam}a", train, 150, s // 2, task=task),
                     _result(tmp_path, f"{task}{lam}b", train, 300, s, task=task)]
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    md = (out / "report.md").read_text()
    assert "## What the grid chose (validation scenes)" in md
    # λ 0.1: 3 + 6 + 3 + 7 = 19 of 40 along the curves (0.01: 14, 1.0: 15), 13 of 20 final
    assert ("| flow/craft | flip_carton, shaft_in_hole | lambda_calibrate=0.1 | 19/40 · 13/20 | "
            "lambda_calibrate=1.0: 15/40 · 10/20 |") in md
    (choice,) = json.loads((out / "summary.json").read_text())["grid_choices"]
    assert choice["chosen"] == ["0.1"] and choice["curve"] == [19, 40]
    assert choice["tasks"] == ["flip_carton", "shaft_in_hole"]


def test_the_papers_tables_are_per_run_never_pooled_over_a_grid(tmp_path) -> None:
    from stages.report.curves import with_runs
    from stages.report.loading import load_result
    from stages.report.tables import paper_tables

    arts = [_result(tmp_path, "base", {"lambda_calibrate": 0.0}, 300, 2, "eval", "base")]
    arts += [_result(tmp_path, f"c{lam}", {"lambda_calibrate": lam}, 300, s, "eval")
             for lam, s in ((0.01, 3), (1.0, 8))]
    tables = paper_tables(with_runs(load_result(a) for a in arts))
    names = [t.name for t in tables]
    assert names == ["Table I (lambda_calibrate=0.01)", "Table I (lambda_calibrate=1.0)",
                     "Table II", "Table III"]
    # each run's CRAFT beside the base trained once: 30% and 80% against 20%, not pooled 55%
    assert "30.0%" in tables[0].rows[0][3] and "20.0%" in tables[0].rows[0][2]
    assert "80.0%" in tables[1].rows[0][3] and "20.0%" in tables[1].rows[0][2]
    assert tables[2].missing and tables[3].missing


def test_the_curves_set_a_grids_other_cells_aside_once_its_choice_is_reported(tmp_path) -> None:
    """The learning-curve figure draws a grid's unreported cells thin and grey beside the
    choice the tables report; a grid with no run reported keeps every cell in colour."""
    from stages.report.curves import (
        beside_reported,
        learning_curves,
        plot_learning_curves,
        with_runs,
    )
    from stages.report.loading import load_result

    arts = [_result(tmp_path, f"c{lam}{step}", {"lambda_calibrate": lam}, step, 3)
            for lam in (0.01, 1.0) for step in (150, 300)]
    arts.append(_result(tmp_path, "base", {}, 300, 2, variant="base"))
    curves = learning_curves(with_runs(load_result(a) for a in arts))
    reported = {("shaft_in_hole", "flow", "craft", "lambda_calibrate=0.01"),
                ("shaft_in_hole", "flow", "base", "")}

    def set_aside(reported):
        return [c.label for c in curves
                if beside_reported(c.task, c.policy, c.train_variant, c.label, reported)]
    assert set_aside(reported) == ["lambda_calibrate=1.0"]
    assert set_aside(set()) == []
    assert plot_learning_curves(curves, tmp_path / "curves.png", reported)
    assert (tmp_path / "curves.png").stat().st_size > 0
