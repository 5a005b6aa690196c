"""The paper's Tables I–III in the report (stages/report/tables.py): cells pooled over
training seeds with each seed's rate, and FACTR's row beside the backbones."""

from __future__ import annotations

from pathlib import Path

from test_report import _fixture_result


def test_cells_with_several_training_seeds_give_each_seeds_rate_and_mean_and_std(
        tmp_path: Path) -> None:
    """Per-seed rates, their mean ± sample std, and the pooled Wilson interval: usb 4/20, 8/20,
    6/20 over seeds 0–2 is 30 ± 10%; with wipe 3/12, 6/12, 9/12 the seed means over the two
    tasks are 22.5, 45, 52.5%."""
    from stages.report.loading import load_result
    from stages.report.tables import paper_tables

    arts = []
    for task, n, counts in (("usb_insertion", 20, (4, 8, 6)), ("wipe_whiteboard", 12, (3, 6, 9))):
        for seed, k in enumerate(counts):
            for tv in ("base", "craft"):
                arts.append(_fixture_result(tmp_path, task, "ood-task", "flow", tv, k, n, seed))
                arts.append(_fixture_result(tmp_path, task, "nominal", "flow", tv, k, n, seed))
    tables = {t.name: t for t in paper_tables([load_result(a) for a in arts])}
    usb = next(r for r in tables["Table II"].rows if r[0] == "usb_insertion")
    assert usb[2] == ("30.0 ± 10.0% over seeds (0: 20%, 1: 40%, 2: 30%; pooled 18/60, "
                      "[19.9%, 42.5%])")
    flow = tables["Table I"].rows[0]
    assert flow[2].startswith("40.0 ± 15.6% over seeds (mean of 2 tasks per seed: 0: 22.5%, "
                              "1: 45.0%, 2: 52.5%; pooled 36/96, [")


def test_table_i_has_factr_as_the_papers_baseline_row(tmp_path: Path) -> None:
    """FACTR (ACT) is not a backbone with and without CRAFT: its own row, its mean over the
    tasks it was trained on, over its training seeds."""
    from stages.report.loading import load_result
    from stages.report.tables import paper_tables

    arts = []
    for seed, (b, c, f) in enumerate(((2, 6, 4), (4, 8, 2), (3, 7, 3))):
        arts += [_fixture_result(tmp_path, "shaft_in_hole", "nominal", "flow", "base", b, 20,
                                 seed),
                 _fixture_result(tmp_path, "shaft_in_hole", "nominal", "flow", "craft", c, 20,
                                 seed),
                 _fixture_result(tmp_path, "shaft_in_hole", "nominal", "act", "factr", f, 20,
                                 seed)]
    table = {t.name: t for t in paper_tables([load_result(a) for a in arts])}["Table I"]
    (factr,) = [r for r in table.rows if r[0].startswith("FACTR")]
    assert factr[0] == "FACTR (act, the paper's baseline)" and factr[1] == "shaft_in_hole"
    assert factr[2].startswith("15.0 ± 5.0% over seeds (mean of 1 tasks per seed: 0: 20.0%, "
                               "1: 10.0%, 2: 15.0%; pooled 9/60")
    assert table.rows[0][0].startswith("flow") and len(table.rows) == 2


def test_html_cells_wrap_a_long_run_name_at_its_joins_and_keep_signs() -> None:
    from stages.report.text import _html_table

    page = _html_table(("run", "Δ"), [("proprio=robot0_joint_pos+robot0_joint_vel", "+30 pts")])
    assert "proprio=robot0_joint_pos+<wbr>robot0_joint_vel" in page and ">+30 pts<" in page
