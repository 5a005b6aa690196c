"""The evaluation benchmark runs and says what it measures (its figures are not tested: they
are timings, benchmarks/eval_trials.py prints them)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_eval_benchmark_times_every_row_on_the_same_scenes():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "eval_trials.py"),
                          "--trials", "2", "--batch-sizes", "1,2", "--json"],
                         capture_output=True, text=True, check=True, cwd=ROOT, timeout=600)
    result = json.loads(out.stdout)
    rows = result["rows"]
    default = result["default_batch_size"]
    sizes = sorted({1, 2, default})
    assert list(rows) == ["physics", "env", "eval, before", "eval, eager",
                          *(f"eval, batch {b}" for b in sizes), "eval, filmed"]
    assert rows["eval, before"]["ratio"] == 1.0
    # the same trials, bit for bit, one at a time however they are executed: the same
    # simulated time (batched trials round apart and may end at another tick)
    assert (rows["eval, batch 1"]["sim_s"] == rows["eval, before"]["sim_s"]
            == rows["eval, eager"]["sim_s"])
    assert all(r["wall_s"] > 0 and r["sim_s"] > 0 for r in rows.values())
    # frames rendered only where a chunk is predicted: far fewer renders' time
    assert rows["eval, batch 1"]["render_s"] < rows["eval, before"]["render_s"]
