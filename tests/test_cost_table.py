"""tools/cost_table.py: a dry run's cost per part and stage, side-by-side stages counted once
in wall time (craft_cli.cache.files.busy_seconds), stages not built yet only in "planned";
a file that is not a dry run refused."""

from __future__ import annotations

import json

from tools_support import load_tool


def test_rows_per_part_and_the_total(tmp_path, capsys) -> None:
    steps = [
        {"stage": "train", "part": "a", "hit": True, "wall_s": 100.0, "span": [0.0, 100.0],
         "cpu_s": 90.0},
        {"stage": "train", "part": "a", "hit": True, "wall_s": 100.0, "span": [50.0, 150.0],
         "cpu_s": 80.0},
        {"stage": "eval", "part": "b", "hit": True, "wall_s": 30.0, "span": [200.0, 230.0]},
        {"stage": "eval", "part": "b", "hit": False, "reason": "not built"},
    ]
    tool = load_tool("cost_table")
    assert tool.rows(steps, "part") == [("a", 2, 2, 200.0, 150.0, 170.0, 2, 0, 0.0, 0),
                                        ("b", 1, 2, 30.0, 30.0, 0.0, 0, 0, 0.0, 0),
                                        ("all", 3, 4, 230.0, 180.0, 170.0, 2, 0, 0.0, 0)]
    assert [r[0] for r in tool.rows(steps, "both")] == ["a · train", "b · eval", "all"]
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"dry_run": True, "steps": steps}))
    assert tool.main([str(plan), "--by", "stage"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "| train | 2 / 2 | 3 min | 2 min | 3 min |"
    assert out[3] == "| eval | 1 / 2 | 30 s | 30 s | — |"  # built before CPU time was kept
    assert out[-1] == "| **all** | 3 / 4 | 4 min | 3 min | 3 min (2 of 3) |"
    plan.write_text("{}")
    assert tool.main([str(plan)]) == 2
    assert "not a dry run's JSON" in capsys.readouterr().err


def test_a_step_skipped_with_its_record_counts_as_built() -> None:
    """A train a lean bundle kept the manifest of (not needed, not a hit) was built: its
    recorded time counts; a step never built counts in "planned" only."""
    steps = [
        {"stage": "train", "hit": False, "runs": False, "wall_s": 60.0, "span": [0.0, 60.0]},
        {"stage": "train", "hit": False, "runs": True, "wall_s": None, "span": None},
    ]
    assert load_tool("cost_table").rows(steps, "stage")[-1] == ("all", 1, 2, 60.0, 60.0, 0.0, 0,
                                                                1, 0.0, 0)


def test_what_is_left_is_summed_where_the_dry_run_costed_it() -> None:
    """A dry run's ``estimate_s`` (craft_cli.estimate) adds a column of what is left: the
    estimate summed, with how many of the steps to build it covers; none left: "—"."""
    steps = [
        {"stage": "train", "hit": True, "runs": False, "wall_s": 60.0, "span": [0.0, 60.0],
         "cpu_s": 50.0},
        {"stage": "train", "runs": True, "estimate_s": 3600.0},
        {"stage": "train", "runs": True, "estimate_s": 1800.0},
        {"stage": "eval", "runs": True, "estimate_s": None},  # nothing cached alike
        {"stage": "report", "hit": True, "runs": False, "wall_s": 5.0, "span": [70.0, 75.0]},
    ]
    tool = load_tool("cost_table")
    lines = tool.markdown(tool.rows(steps, "stage"), "stage").splitlines()
    assert lines[0].endswith("| CPU time | left: estimated CPU |")
    assert lines[2] == "| train | 1 / 3 | 60 s | 60 s | 50 s | ~1.5 h |"
    assert lines[3] == "| eval | 0 / 1 | 0 s | 0 s | — | — |"
    assert lines[4] == "| report | 1 / 1 | 5 s | 5 s | — | — |"
    assert lines[5] == "| **all** | 2 / 5 | 65 s | 65 s | 50 s (1 of 2) | ~1.5 h (2 of 3) |"
