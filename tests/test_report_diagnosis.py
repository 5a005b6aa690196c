"""The report's "Where does each task fail?" section (stages.report.diagnosis)."""

import json
from pathlib import Path

from test_report import _base_and_craft, _fixture_result

from stages import report


def test_the_report_says_which_run_locates_each_tasks_failure(tmp_path: Path) -> None:
    """Base at 0% beside privileged and privileged-force: the first rule that holds names the
    cause (perception when privileged succeeds, not perception alone when it fails too,
    generalisation only when the training scenes do better by the margin too), and
    the trial metrics' medians show base against privileged."""
    def result(name: str, task: str, train_variant: str, successes: int, off_axis: float,
               seed_stream: str = "eval") -> Path:
        art = _fixture_result(tmp_path / name, task, "nominal", "flow", train_variant,
                              successes, 10)
        data = json.loads((art / "results.json").read_text())
        for i, record in enumerate(data["trial_records"]):
            record["off_axis_m"] = off_axis * (1 + i % 3)  # median: 2 * off_axis
        (art / "results.json").write_text(json.dumps({**data, "seed_stream": seed_stream}))
        return art

    arts = [result("s0", "shaft_in_hole", "base", 0, 0.02),
            result("s1", "shaft_in_hole", "base", 1, 0.02),  # seeds pooled: 1/20
            result("st", "shaft_in_hole", "base", 2, 0.02, seed_stream="train"),  # 20%: < 5% + 20
            result("sp", "shaft_in_hole", "privileged", 6, 0.002),
            result("c0", "flip_carton", "base", 0, 0.02),
            result("ct", "flip_carton", "base", 3, 0.02, seed_stream="train"),
            result("u0", "usb_insertion", "base", 0, 0.01),
            result("ut", "usb_insertion", "base", 0, 0.01, seed_stream="train"),
            result("up", "usb_insertion", "privileged", 0, 0.002),
            result("uf", "usb_insertion", "privileged-force", 1, 0.002),
            result("w0", "wipe_whiteboard", "base", 5, 0.0),
            result("f0", "roll_plasticine", "base", 4, 0.0),  # off the floor, short of the
            result("ft", "roll_plasticine", "base", 7, 0.0, seed_stream="train"),  # others
            result("fp", "roll_plasticine", "privileged", 9, 0.0)]
    out = tmp_path / "out"
    text = report.run(report.ReportConfig(), {"results": arts}, out).read_text()
    assert "## Where does each task fail?" in text
    assert ("| shaft_in_hole | flow | 1/20 (5%) | 2/10 (20%) | 6/10 (60%) | — | off_axis_m 0.04 "
            "→ 0.004; peak_force_n 12 → 12 | perception: given the object's true pose the same "
            "fine-tune succeeds in 60% (base 5%)") in text
    assert "on its own training scenes base succeeds in 20%" in text
    assert ("generalisation: base succeeds in 30% of its own training scenes but 0% of "
            "held-out ones") in text
    assert ("| usb_insertion | flow | 0/10 (0%) | 0/10 (0%) | 0/10 (0%) | 1/10 (10%) | "
            "off_axis_m 0.02 → 0.004; peak_force_n 12 → 12 | not perception alone: even given the object's true "
            "pose the fine-tune succeeds in 0% (10% with torque); what fails is turning it into "
            "actions precise enough (perception is part of it: with the true pose the medians "
            "fall, off_axis_m 0.02 → 0.004)") in text
    assert "base fails on its own training scenes too (0%): a failure to fit" in text
    assert "| wipe_whiteboard | flow | 5/10 (50%) |" in text and "off the floor" in text
    assert ("off the floor: base succeeds in 40% of held-out scenes; the shortfall is "
            "perception: given the object's true pose the same fine-tune succeeds in 90%; on "
            "its own training scenes 70% (it generalises less than it fits)") in text
    entries = json.loads((out / "summary.json").read_text())["diagnosis"]
    assert [(e["task"], e["cells"]["base"]) for e in entries] == [
        ("flip_carton", [0, 10]), ("roll_plasticine", [4, 10]), ("shaft_in_hole", [1, 20]),
        ("usb_insertion", [0, 10]), ("wipe_whiteboard", [5, 10])]
    assert "Where does each task fail?" in (out / "report.html").read_text()


def test_a_train_split_result_is_labelled_and_kept_out_of_the_paper_tables(tmp_path: Path) -> None:
    arts = _base_and_craft(tmp_path, seed_stream="train")
    text = report.run(report.ReportConfig(), {"results": arts}, tmp_path / "out").read_text()
    assert "nominal (train scenes)" in text
    assert "missing: flow: no task evaluated on nominal with both base and craft" in text
    table_ii = text.split("## Table II", 1)[1].split("## Table III", 1)[0]
    assert "train scenes" not in table_ii  # a diagnostic, not an OOD variant
    assert "no out-of-distribution results of the flow backbone" in table_ii
