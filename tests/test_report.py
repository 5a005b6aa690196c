import json
from pathlib import Path

import pytest

from stages import report
from stages.errors import BadInput
from stages.metrics import wilson_interval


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
        "| task | eval variant | policy | train variant | successes/trials | rate | Wilson 95% CI |"
    ) in text
    assert "| shaft_in_hole | nominal | flow | craft | 7/10 | 70.0% | [39.7%, 89.2%] |" in text
    assert "| shaft_in_hole | nominal | flow | base | 2/10 | 20.0% |" in text
    assert "| shaft_in_hole | ood-object | flow | craft | 5/10 |" in text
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
