import json
from pathlib import Path

import numpy as np
import pytest

from stages import report
from stages.common.errors import BadInput
from stages.common.metrics import wilson_interval


def write_results(
    root: Path,
    name: str,
    train_variant: str,
    successes: int,
    trials: int = 10,
    variant: str = "nominal",
    metrics: bool = True,
) -> Path:
    art = root / name
    art.mkdir(parents=True)
    metrics_path = None
    if metrics:
        train = root / f"train-{name}"
        train.mkdir()
        metrics_path = train / "metrics.jsonl"
        lines = [
            json.dumps(
                {
                    "step": s,
                    "loss": 1.0 / (s + 1),
                    "task_loss": 0.9 / (s + 1),
                    "kl": 0.1 * s,
                    "lambda": 0.01 * 0.9**s,
                    "lr": 1e-4,
                }
            )
            for s in range(20)
        ]
        metrics_path.write_text("\n".join(lines) + '\n{"step": 20, "lo')  # a cut last line
    seeds = list(range(1000, 1000 + trials))
    data = {
        "task": "shaft_in_hole",
        "variant": variant,
        "policy": "flow",
        "train_variant": train_variant,
        "trials": trials,
        "successes": successes,
        "success_rate": successes / trials,
        "wilson95": list(wilson_interval(successes, trials)),
        "seeds": seeds,
        "trial_records": [
            {"seed": s, "success": i < successes, "time_s": 4.0, "peak_force_n": 20.0}
            for i, s in enumerate(seeds)
        ],
        "checkpoint": {
            "train_variant": train_variant,
            "policy": "flow",
            "steps": 20,
            "metrics_path": str(metrics_path) if metrics_path else None,
        },
    }
    (art / "results.json").write_text(json.dumps(data))
    return art


def test_report_has_table_and_figures(tmp_path: Path) -> None:
    inputs = [
        write_results(tmp_path, "craft", "craft", 7),
        write_results(tmp_path, "base", "base", 2),
        write_results(tmp_path, "craft-ood", "craft", 5, variant="ood-object", metrics=False),
    ]
    calls = []
    out = tmp_path / "report"
    md = report.run(
        report.ReportConfig(title="shaft report"),
        {"results": inputs},
        out,
        progress=lambda *a: calls.append(a),
    )
    assert md == out / "report.md"
    text = md.read_text()
    assert text.startswith("# shaft report")
    assert (
        "| task | eval variant | policy | train variant | training seed | policy at | "
        "successes/trials | rate | Wilson 95% CI |"
    ) in text
    assert "| shaft_in_hole | nominal | flow | craft | – | final | 7/10 | 70.0% | [39.7%, 89.2%] |" in text
    assert "| shaft_in_hole | nominal | flow | base | – | final | 2/10 | 20.0% |" in text
    assert "| shaft_in_hole | ood-object | flow | craft | – | final | 5/10 |" in text
    assert "1000–1009" in text and "60.68" in text  # seeds and the paper's numbers
    assert "unreadable line" in text
    for png in ("success.png", "training.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "<table>" in page
    summary = json.loads((out / "summary.json").read_text())
    assert summary["report"] == md.name and len(summary["rows"]) == 3
    assert calls[-1][0] == calls[-1][1]


def test_missing_metrics_file_is_a_note(tmp_path: Path) -> None:
    art = write_results(tmp_path, "a", "craft", 3)
    (tmp_path / "train-a" / "metrics.jsonl").unlink()
    md = report.run(report.ReportConfig(), {"results": [art]}, tmp_path / "out")
    assert "not found" in md.read_text() and (tmp_path / "out" / "training.png").exists()


def test_missing_results_names_the_file(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(BadInput, match=r"empty/results.json: no such results file"):
        report.run(report.ReportConfig(), {"results": [tmp_path / "empty"]}, tmp_path / "out")


_HEAD = {"task": "t", "variant": "v", "policy": "p", "train_variant": "c"}


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "expected a JSON object"),
        (json.dumps({**_HEAD, "trials": 3}), "missing key 'successes'"),
        (json.dumps({**_HEAD, "trials": 3, "successes": 4}), "successes = 4 with trials = 3"),
        (json.dumps({**_HEAD, "trials": "3", "successes": 1}), "'trials' has type str"),
        (json.dumps({**_HEAD, "trials": 3, "successes": 1, "wilson95": [2]}), "'wilson95'"),
    ],
)
def test_invalid_results_names_the_file(tmp_path: Path, content: str, message: str) -> None:
    art = tmp_path / "bad"
    art.mkdir()
    (art / "results.json").write_text(content)
    with pytest.raises(BadInput, match=message) as e:
        report.run(report.ReportConfig(), {"results": [art]}, tmp_path / "out")
    assert str(art / "results.json") in str(e.value)


def test_config_validation() -> None:
    with pytest.raises(BadInput, match="report.title"):
        report.ReportConfig(title="")


def test_training_seeds_are_pooled_in_the_plot(tmp_path: Path) -> None:
    arts = [write_results(tmp_path, f"s{i}", "craft", 3 + i) for i in range(2)]
    for i, art in enumerate(arts):  # two training seeds of one variant
        data = json.loads((art / "results.json").read_text())
        data["checkpoint"]["seed"] = i
        (art / "results.json").write_text(json.dumps(data))
    md = report.run(report.ReportConfig(), {"results": arts}, tmp_path / "out")
    text = md.read_text()
    assert "| 3/10 |" in text and "| 4/10 |" in text and "training seed 1" in text
    assert (tmp_path / "out" / "success.png").exists()


def test_reliance_is_plotted_when_training_logged_it(tmp_path: Path) -> None:
    art = write_results(tmp_path, "a", "craft", 3)
    reliance = tmp_path / "train-a" / "reliance.jsonl"
    reliance.write_text("\n".join(
        json.dumps({"step": s, "proprio": 0.1 * s, "images": 0.01 * s}) for s in (5, 10, 15)))
    out = tmp_path / "report"
    report.run(report.ReportConfig(), {"results": [art]}, out)
    assert (out / "reliance.png").read_bytes()[:4] == b"\x89PNG"
    assert "reliance.png" in (out / "report.md").read_text()
    assert "reliance.png" in json.loads((out / "summary.json").read_text())["figures"]
    # without the diagnostic there is no empty figure
    art_b = write_results(tmp_path / "b", "b", "base", 1)
    report.run(report.ReportConfig(), {"results": [art_b]}, tmp_path / "report-b")
    assert not (tmp_path / "report-b" / "reliance.png").exists()


def _fixture_result(root: Path, task: str, variant: str, policy: str, train_variant: str,
                    successes: int, trials: int, train_seed: int | None = None,
                    traces: bool = False) -> Path:
    import numpy as np

    art = root / f"{task}-{variant}-{policy}-{train_variant}-{train_seed}"
    (art / "traces").mkdir(parents=True)
    seeds = list(range(1000, 1000 + trials))
    records = [{"seed": s, "success": i < successes, "time_s": 3.0, "peak_force_n": 12.0}
               for i, s in enumerate(seeds)]
    if traces:
        t = np.linspace(0.05, 2.0, 40, dtype=np.float32)
        for s in seeds:
            tau = np.sin(t[:, None] * (1 + np.arange(7))).astype(np.float32)
            np.savez(art / "traces" / f"trial_{s:06d}.npz", t=t, tau=tau, tau_ext=0.3 * tau, q=tau)
    (art / "results.json").write_text(json.dumps({
        "task": task, "variant": variant, "policy": policy, "train_variant": train_variant,
        "trials": trials, "successes": successes, "seeds": seeds, "trial_records": records,
        "checkpoint": {"path": str(root / "ckpt"), "policy": policy, "seed": train_seed,
                       "train_variant": train_variant}}))
    return art


def test_report_from_a_fixture_has_every_paper_table(tmp_path: Path) -> None:
    arts = []
    for task, n in (("usb_insertion", 20), ("wipe_whiteboard", 12)):
        for policy in ("flow", "diffusion"):
            for tv, k in (("base", 4), ("craft", 9)):
                for seed in (0, 1):
                    arts.append(_fixture_result(tmp_path, task, "nominal", policy, tv, k, n, seed,
                                                traces=(task, policy, tv) == ("usb_insertion",
                                                                              "flow", "craft")))
        arts.append(_fixture_result(tmp_path, task, "nominal", "flow", "vib", 6, n, 0))
    arts.append(_fixture_result(tmp_path, "usb_insertion", "ood-task", "flow", "base", 1, 10))
    arts.append(_fixture_result(tmp_path, "usb_insertion", "ood-task", "flow", "craft", 5, 10))
    arts.append(_fixture_result(tmp_path, "flip_carton", "ood-object", "flow", "craft", 12, 20))
    out = tmp_path / "report"
    text = report.run(report.ReportConfig(title="paper"), {"results": arts}, out).read_text()
    for name in ("Table I", "Table II", "Table III", "Fig. 4", "Fig. 5"):
        assert name in text, name
    # Table I: flow over 2 seeds x 2 tasks: base 4/20 and 4/12 -> mean (20% + 33.3%) / 2 a seed
    assert ("26.7 ± 0.0% over seeds (mean of 2 tasks per seed: 0: 26.7%, 1: 26.7%; pooled "
            "16/64, [") in text  # base, flow and diffusion alike
    assert "| flow (π0-style) | usb_insertion, wipe_whiteboard |" in text
    assert "25.32% → 60.68%" in text and "22.66% → 48.32%" in text
    assert "(mean of 2 tasks; pooled 12/32, [" in text and "; train seeds 0)" in text  # +VIB
    # Table II: the cell present, the missing one named, the paper's counts beside them
    assert "| usb_insertion | ood-task | 10.0% (1/10, [" in text and "1/10 → 4/10" in text
    assert "flip_carton / ood-object: no flow/base result" in text
    # Table III: base, +VIB, +VIB & force with the paper's numbers
    assert "| +VIB | vib |" in text and "46.7%" in text and "56.7%" in text
    assert (out / "torque.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "summary.json").read_text())
    assert "torque.png" in summary["figures"] and set(summary["tables"]) == {
        "Table I", "Table II", "Table III"}
    assert "Table III" in (out / "report.html").read_text()


def test_paper_tables_with_missing_cells_say_so(tmp_path: Path) -> None:
    art = _fixture_result(tmp_path, "shaft_in_hole", "nominal", "flow", "craft", 3, 20)
    text = report.run(report.ReportConfig(), {"results": [art]}, tmp_path / "out").read_text()
    assert "missing: flow: no task evaluated on nominal with both base and craft" in text
    assert "missing: no out-of-distribution results of the flow backbone" in text
    assert "missing: no task evaluated on nominal with every one of" in text
    assert "no torque-trace figure" in text


def test_task_progress_gives_the_mean_of_every_trial_metric(tmp_path: Path) -> None:
    art = write_results(tmp_path, "a", "craft", successes=0, trials=4)
    data = json.loads((art / "results.json").read_text())
    for i, rec in enumerate(data["trial_records"]):
        rec["depth_m"] = 0.001 * i  # 0, 1, 2, 3 mm: mean 1.5 mm, std 1.118 mm
        rec["time_to_success_s"] = 3.0 if i == 0 else None
    (art / "results.json").write_text(json.dumps(data))
    out = tmp_path / "report"
    text = report.run(report.ReportConfig(), {"results": [art]}, out).read_text()
    assert "## Task progress" in text and "**shaft_in_hole**" in text
    assert "| nominal | flow | craft | 20 ± 0 | 0.0015 ± 0.0011 | 3 ± 0 (n=1) |" in text
    assert "<h2>Task progress" in (out / "report.html").read_text()


def test_checkpoints_table_reads_the_train_summary(tmp_path: Path) -> None:
    art = write_results(tmp_path, "a", "craft", successes=1)
    metrics = Path(json.loads((art / "results.json").read_text())["checkpoint"]["metrics_path"])
    metrics.with_name("summary.json").write_text(json.dumps(
        {"final_task_loss": 0.25, "open_loop_error_rad": 0.0061, "hold_error_rad": 0.0143}))
    art_b = write_results(tmp_path, "b", "base", successes=0)  # its train summary is absent
    text = report.run(report.ReportConfig(), {"results": [art, art_b]}, tmp_path / "r").read_text()
    assert "## Checkpoints" in text
    assert "| shaft_in_hole | flow/craft | 20 | 0.25 | — | 0.0061 | 0.0143 | — | — |" in text
    assert "| shaft_in_hole | flow/base | 20 | — | — | — | — | — | — |" in text


def _base_and_craft(tmp_path: Path, **craft_changes) -> list[Path]:
    """Two nominal results (flow/base 2/10, flow/craft 5/10), the second's results.json
    updated with ``craft_changes``."""
    arts = [write_results(tmp_path, name, tv, k) for name, tv, k in
            (("base", "base", 2), ("craft", "craft", 5))]
    data = json.loads((arts[1] / "results.json").read_text())
    (arts[1] / "results.json").write_text(json.dumps({**data, **craft_changes}))
    return arts


def test_cells_json_has_one_record_per_result(tmp_path: Path) -> None:
    checkpoint = {"train_variant": "craft", "policy": "flow", "steps": 20, "seed": 3}
    arts = _base_and_craft(tmp_path, checkpoint=checkpoint)
    key = "ab" * 32  # the eval's manifest names the policy it rolled out: the cell names it
    (arts[1] / "manifest.json").write_text(json.dumps(
        {"inputs": {"checkpoint": {"key": key, "path": f"train/{key[:16]}"}}}))
    out = tmp_path / "out"
    report.run(report.ReportConfig(), {"results": arts}, out)
    cells = json.loads((out / "cells.json").read_text())
    assert cells == [
        {"task": "shaft_in_hole", "eval_variant": "nominal", "policy": "flow",
         "train_variant": "base", "seed": None, "successes": 2, "trials": 10,
         "first_seed": 1000},
        {"task": "shaft_in_hole", "eval_variant": "nominal", "policy": "flow",
         "train_variant": "craft", "seed": 3, "successes": 5, "trials": 10,
         "checkpoint": key[:16], "first_seed": 1000},
    ]


def test_the_curriculum_figure_shows_craft_beside_base(tmp_path: Path) -> None:
    arts = _base_and_craft(tmp_path)
    for name in ("base", "craft"):
        (tmp_path / f"train-{name}" / "reliance.jsonl").write_text("\n".join(
            json.dumps({"step": s, "proprio": 0.1, "images": 0.02 * s}) for s in (5, 10)))
    out = tmp_path / "out"
    report.run(report.ReportConfig(), {"results": arts}, out)
    assert (out / "curriculum.png").read_bytes()[:4] == b"\x89PNG"
    assert "curriculum.png" in (out / "report.md").read_text()
    read, _ = report.loading.read_runs([report.loading.load_result(a) for a in arts])
    runs = report.loading.curriculum_runs(read)
    assert list(runs) == [("shaft_in_hole", "flow")]
    (_, series), = runs[("shaft_in_hole", "flow")]["craft"]
    assert series["kl"][1][:2] == [0.0, 0.1] and series["reliance/images"][1] == [0.1, 0.2]
    assert len(runs[("shaft_in_hole", "flow")]["base"]) == 1
    only_base = tmp_path / "only"
    report.run(report.ReportConfig(), {"results": arts[:1]}, only_base)
    assert not (only_base / "curriculum.png").exists()  # no CRAFT run: no figure


def test_training_figure_groups_runs_per_task_and_variant_over_seeds(tmp_path: Path) -> None:
    """One panel per task; a policy/variant's training seeds are pooled into one mean line (and
    band), each checkpoint read once however many evals it has."""
    from dataclasses import replace

    from stages.report.figures import _smooth, plot_training
    from stages.report.loading import load_result, read_runs, training_runs

    base = load_result(write_results(tmp_path, "a", "craft", 3))
    other_seed = load_result(write_results(tmp_path, "b", "craft", 4))
    results = [
        replace(base, train_seed=0),
        replace(base, train_seed=0, variant="ood-task"),  # the same checkpoint, another eval
        replace(other_seed, train_seed=1),
        replace(load_result(write_results(tmp_path, "c", "base", 1)), task="usb_insertion"),
    ]
    read, _ = read_runs(results)
    assert len(read) == 3  # the repeated eval's checkpoint read once
    runs = training_runs(read)
    assert sorted(runs) == ["shaft_in_hole", "usb_insertion"]
    assert len(runs["shaft_in_hole"]["flow/craft"]) == 2  # two seeds, the repeated eval once
    assert list(runs["usb_insertion"]) == ["flow/base"]
    assert runs["shaft_in_hole"]["flow/craft"][0]["task_loss"][0] == [float(s) for s in range(20)]
    plot_training(runs, tmp_path / "training.png")
    assert (tmp_path / "training.png").read_bytes()[:4] == b"\x89PNG"
    ramp = np.arange(10.0)
    assert np.allclose(_smooth(ramp, 1), ramp) and np.allclose(_smooth(np.ones(9), 3), 1.0)
    assert np.allclose(_smooth(ramp, 3)[1:-1], ramp[1:-1])  # a centred mean keeps a line


def test_the_report_says_whether_each_craft_run_reintegrated_vision(tmp_path: Path) -> None:
    def seeded(name: str, variant: str, seed: int, images: float, lam: float | None = None):
        art = write_results(tmp_path, name, variant, successes=1)
        data = json.loads((art / "results.json").read_text())
        data["checkpoint"]["seed"] = seed
        (art / "results.json").write_text(json.dumps(data))
        train = tmp_path / f"train-{name}"
        (train / "summary.json").write_text(json.dumps(
            {"reliance_images": images, **({"lambda_init": lam} if lam else {})}))
        (train / "config.json").write_text(json.dumps({"train": {"t_decay": 600.0,
                                                                 "steps": 3000}}))
        return art

    arts = [seeded("b0", "base", 0, 0.8), seeded("b1", "base", 1, 0.4),
            seeded("c0", "craft", 0, 0.5, lam=0.02), seeded("c1", "craft", 1, 0.1, lam=0.03)]
    out = tmp_path / "out"
    text = report.run(report.ReportConfig(), {"results": arts}, out).read_text()
    assert "1 of 2 CRAFT runs end training with an image reliance of at least 50%" in text
    assert ("In the other 1 the curriculum did not reintegrate vision (tried with λ(0) 0.03, "
            "T_decay 600 steps, of 3000 steps)") in text
    assert "| shaft_in_hole | flow | 0 | 0.02 | 600 | 0.5 | 0.8 | 62% | yes |" in text
    assert "| shaft_in_hole | flow | 1 | 0.03 | 600 | 0.1 | 0.4 | 25% | no |" in text
    entries = json.loads((out / "summary.json").read_text())["reintegration"]
    assert [(e["seed"], e["reintegrated"]) for e in entries] == [(0, True), (1, False)]
    assert "Does vision come back?" in (out / "report.html").read_text()
    # a CRAFT seed without a base run of its own is compared with the mean of the base runs
    alone = report.run(report.ReportConfig(), {"results": [arts[0], arts[1], arts[3]]},
                       tmp_path / "alone").read_text()
    assert "| shaft_in_hole | flow | 1 | 0.03 | 600 | 0.1 | 0.4 | 25% | no |" in alone
    lone = report.run(report.ReportConfig(), {"results": [arts[0], seeded(
        "c5", "craft", 5, 0.2)]}, tmp_path / "lone").read_text()
    assert "| shaft_in_hole | flow | 5 | — | 600 | 0.2 | 0.8 | 25% | no |" in lone


def test_a_policy_without_its_per_step_log_keeps_its_reliance_curve(tmp_path: Path) -> None:
    """A lean bundle keeps a policy's reliance.jsonl, not its metrics.jsonl: the reliance
    series (the force-first reading) is still read, and the missing log is said."""
    from stages.report.loading import load_result, read_runs

    art = write_results(tmp_path, "craft", "craft", 7)
    train = tmp_path / "train-craft"
    (train / "reliance.jsonl").write_text("\n".join(
        json.dumps({"step": s, "proprio": 0.1, "images": 0.02 * s}) for s in (5, 10)))
    (train / "metrics.jsonl").unlink()
    (run,), notes = read_runs([load_result(art)])
    assert run[1]["reliance/images"][1] == [0.1, 0.2] and run[1]["task_loss"] == ([], [])
    assert any("reliance log read alone" in n for n in notes)
    report.run(report.ReportConfig(), {"results": [art]}, tmp_path / "out")  # every section
    (train / "reliance.jsonl").unlink()
    assert read_runs([load_result(art)])[0] == []  # neither log: no run
