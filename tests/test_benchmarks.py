"""The evaluation benchmark runs and says what it measures (its figures are not tested: they
are timings, benchmarks/eval_trials.py prints them)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_eval_benchmark_times_every_row_on_the_same_scenes():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "eval_trials.py"),
                          "--trials", "1", "--json"], capture_output=True, text=True,
                         check=True, cwd=ROOT, timeout=600)
    result = json.loads(out.stdout)
    rows = result["rows"]
    assert list(rows) == ["physics", "env", "eval, before", "eval, eager", "eval",
                          "eval, filmed"]
    assert rows["eval, before"]["ratio"] == 1.0
    # the same trial, however it is executed: the same simulated time in every eval row
    assert (rows["eval"]["sim_s"] == rows["eval, before"]["sim_s"] == rows["eval, eager"]["sim_s"]
            == rows["eval, filmed"]["sim_s"])
    assert all(r["wall_s"] > 0 for r in rows.values())
    # frames rendered only where a chunk is predicted: far fewer renders' time
    assert rows["eval"]["render_s"] < rows["eval, before"]["render_s"]
