"""The paper's claims read over every task they cover (stages/report/claims.py), and the paper's
tables with one run per backbone (stages/report/tables.py)."""

from __future__ import annotations

import json

from stages import report
from stages.report.claims import claim_rows, paper_claims
from stages.report.curves import with_runs
from stages.report.loading import load_result
from stages.report.tables import paper_tables


def _result(root, name: str, variant: str, seed: int, outcomes: list[int], task: str,
            eval_variant: str = "nominal", policy: str = "flow", split: str = "eval",
            train: dict | None = None):
    art = root / name
    art.mkdir()
    first = 5000 if split == "valid" else 3000
    seeds = list(range(first, first + len(outcomes)))
    (art / "results.json").write_text(json.dumps({
        "task": task, "variant": eval_variant, "policy": policy, "train_variant": variant,
        "trials": len(outcomes), "successes": sum(outcomes), "seeds": seeds, "split": split,
        "seed_stream": split,
        "trial_records": [{"seed": s, "success": bool(o)} for s, o in zip(seeds, outcomes)],
        "checkpoint": {"steps": 300, "seed": seed,
                       "train": {"seed": seed, "steps": 300, **(train or {})}}}))
    return art


def _load(arts):
    return with_runs(load_result(a) for a in arts)


def _two_tasks(tmp_path, a: str, b: str, usb: tuple[list[int], list[int]],
               shaft: tuple[list[int], list[int]]) -> list:
    """Variants a and b on usb_insertion and shaft_in_hole at training seeds 0 and 1, each
    seed with the same outcomes (a's, b's) per task."""
    arts = []
    for seed in (0, 1):
        for task, outcomes in (("usb_insertion", usb), ("shaft_in_hole", shaft)):
            for variant, trials in zip((a, b), outcomes):
                arts.append(_result(tmp_path, f"{task[0]}{variant[0]}{seed}", variant, seed,
                                    trials, task))
    return arts


def test_table_i_is_the_mean_over_tasks_of_the_paired_differences(tmp_path) -> None:
    """usb: CRAFT wins every scene (+100 pp), shaft: the same trials (0): Δ = +50 pp with no
    spread, above 0 (holds) and above the paper's +35.4 pp."""
    arts = _two_tasks(tmp_path, "craft", "base", usb=([1, 1, 1, 1], [0, 0, 0, 0]),
                      shaft=([1, 1, 0, 0], [1, 1, 0, 0]))
    (claim,) = [c for c in paper_claims(_load(arts)) if c.name == "Table I (flow)"]
    assert claim.cells == (("shaft_in_hole", "nominal"), ("usb_insertion", "nominal"))
    assert claim.scenes == 16 and (claim.rate_a, claim.rate_b) == (0.75, 0.25)
    assert (claim.delta, claim.low, claim.high) == (0.5, 0.5, 0.5)
    assert claim.reading == "holds" and claim.paper_size == "below the interval"
    rows = {r[0]: r for r in claim_rows(paper_claims(_load(arts)))}
    # every claim has its row, those without paired trials said so
    assert list(rows) == ["Table I (flow)", "Table I (diffusion)", "Table II (flow, OOD)",
                          "Table III (+VIB − base)", "Table III (CRAFT − +VIB)",
                          "the bottleneck over torque (flow)",
                          "the bottleneck over torque (diffusion)"]
    assert rows["Table I (diffusion)"][7] == "cannot be told (no paired trials)"
    assert rows["Table I (flow)"][9] == "+35.4 pp: below the interval"
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    md = (out / "report.md").read_text()
    assert "## The paper's claims, read (held-out scenes)" in md
    # what answers the paper comes right after its tables, before every result's rows
    assert md.index("## The paper's claims") < md.index("## Success rates")
    assert md.index("## Paired comparisons") < md.index("## Success rates")
    html = (out / "report.html").read_text()
    assert html.index("The paper&#x27;s claims") < html.index("<h2>Success rates</h2>")
    (found,) = [c for c in json.loads((out / "summary.json").read_text())["claims"]
                if c["name"] == "Table I (flow)"]
    assert found["reading"] == "holds" and found["delta"] == 0.5


def test_the_bottleneck_over_torque_is_read_beside_the_papers_claims(tmp_path) -> None:
    """CRAFT − +force over every task with both: a reading of ours, no figure of the paper's
    beside it (the paper has no +force row)."""
    arts = _two_tasks(tmp_path, "craft", "force", usb=([0, 0, 1, 0], [1, 1, 1, 0]),
                      shaft=([1, 0, 0, 0], [1, 0, 0, 0]))
    (claim,) = [c for c in paper_claims(_load(arts))
                if c.name == "the bottleneck over torque (flow)"]
    assert (claim.a, claim.b, claim.delta) == ("craft", "force", -0.25)
    assert claim.reading == "does not hold" and claim.paper is None
    row = {r[0]: r for r in claim_rows([claim])}["the bottleneck over torque (flow)"]
    assert row[8:] == ("— (no +force row)", "—")
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": arts}, out)
    (found,) = [c for c in json.loads((out / "summary.json").read_text())["claims"]
                if c["name"] == "the bottleneck over torque (flow)"]
    assert found["paper"] is None and found["reading"] == "does not hold"


def test_table_ii_reads_the_papers_ood_cells_and_table_iii_its_ablation_tasks(tmp_path) -> None:
    arts = []
    for task, ood in (("flip_carton", "ood-object"), ("shaft_in_hole", "ood-task")):
        arts += [_result(tmp_path, f"{task}b", "base", 0, [0, 0, 1, 1], task, ood),
                 _result(tmp_path, f"{task}c", "craft", 0, [1, 0, 1, 1], task, ood)]
    for task, vib in (("wipe_whiteboard", [1, 1, 0, 0]), ("shaft_in_hole", [0, 0, 0, 0])):
        arts += [_result(tmp_path, f"{task}nb", "base", 0, [0, 0, 0, 0], task),
                 _result(tmp_path, f"{task}nv", "vib", 0, vib, task)]
    claims = {c.name: c for c in paper_claims(_load(arts))}
    # shaft_in_hole's ood-task is not one of the paper's OOD cells
    assert claims["Table II (flow, OOD)"].cells == (("flip_carton", "ood-object"),)
    assert claims["Table II (flow, OOD)"].delta == 0.25
    # the paper's ablation ran on wipe_whiteboard (not shaft_in_hole): only that task is read
    assert claims["Table III (+VIB − base)"].cells == (("wipe_whiteboard", "nominal"),)
    assert claims["Table III (+VIB − base)"].delta == 0.5
    assert claims["Table III (+VIB − base)"].reading == "cannot be told"  # 4 scenes, 2 wins


def test_each_backbone_at_its_own_choice_fills_one_set_of_tables(tmp_path) -> None:
    """flow's grid chose λ 0.01 and diffusion's λ 0.1: each runs on the held-out scenes at its
    own choice, the grid's other runs on the validation scenes only; one Table I holds both
    backbones, and no table is repeated per run of the grid."""
    arts = []
    for policy, chosen in (("flow", 0.01), ("diffusion", 0.1)):
        for lam in (0.01, 0.1, 1.0):
            arts.append(_result(tmp_path, f"{policy}v{lam}", "craft", 0, [1, 0], "flip_carton",
                                policy=policy, split="valid", train={"lambda_calibrate": lam}))
        arts += [_result(tmp_path, f"{policy}b", "base", 0, [0, 0, 0, 0], "flip_carton",
                         policy=policy),
                 _result(tmp_path, f"{policy}c", "craft", 0, [1, 1, 0, 0], "flip_carton",
                         policy=policy, train={"lambda_calibrate": chosen}),
                 _result(tmp_path, f"{policy}o", "base", 0, [0, 1], "flip_carton", "ood-object",
                         policy=policy)]
    tables = paper_tables(_load(arts))
    assert [t.name for t in tables] == ["Table I", "Table II", "Table III"]
    (table_i, table_ii, _) = tables
    assert [row[0] for row in table_i.rows] == ["flow (π0-style)", "diffusion (RDT-style)"]
    assert "diffusion lambda_calibrate=0.1; flow lambda_calibrate=0.01." in table_i.caption
    assert table_ii.missing == ["flip_carton / ood-object: no flow/craft result"]
    # two runs of one backbone on the held-out scenes: each gets its tables, as before
    arts.append(_result(tmp_path, "flowc2", "craft", 1, [1, 1, 1, 1], "flip_carton",
                        train={"lambda_calibrate": 1.0}))
    names = [t.name for t in paper_tables(_load(arts))]
    assert names[:3] == ["Table I (lambda_calibrate=0.01)", "Table I (lambda_calibrate=0.1)",
                         "Table I (lambda_calibrate=1.0)"]


def test_a_figure_names_a_run_by_its_variant_where_it_is_its_tasks_only_one(tmp_path) -> None:
    """flip_carton reports one CRAFT run of a grid (named by its settings), wipe_whiteboard its
    only one (no name): the figures' legends call both flow/craft; two runs of one task keep
    their names."""
    from stages.report.loading import named_where_several

    arts = [_result(tmp_path, "fc", "craft", 0, [1, 0], "flip_carton",
                    train={"lambda_calibrate": 0.01}),
            _result(tmp_path, "fv", "craft", 0, [1, 0], "flip_carton", split="valid",
                    train={"lambda_calibrate": 1.0}),
            _result(tmp_path, "wc", "craft", 0, [1, 1], "wipe_whiteboard")]
    results = _load(arts)
    assert [r.label for r in results] == ["flow/craft (lambda_calibrate=0.01)",
                                          "flow/craft (lambda_calibrate=1.0)", "flow/craft"]
    held = [r for r in results if r.held_out]
    assert [r.label for r in named_where_several(held)] == ["flow/craft", "flow/craft"]
    assert [r.label for r in named_where_several(results)][:2] == [
        "flow/craft (lambda_calibrate=0.01)", "flow/craft (lambda_calibrate=1.0)"]
