"""The paper's claims, each read from the paired trials of every task it covers.

The paper's Tables I–III are averages over tasks, so each claim is read as one: Δ = the mean
over the claim's cells (a task and eval variant) of the cell's paired difference (the mean
over training seeds of the per-seed difference in success over the scenes both variants rolled
out, :mod:`.paired`), its 95% interval a bootstrap over the scenes within every seed of every
cell (the same draw for both sides). Two readings: the direction — "holds" where the interval
lies above 0, "does not hold" where below, "cannot be told" where it holds 0 — and where the
paper's own difference lies: inside the interval, above it or below it.

- Table I: CRAFT − base on nominal trials, per backbone, over every task with both;
- Table II: CRAFT − base, flow, over the paper's OOD cells (``PAPER_TABLE_II``) that ran;
- Table III: +VIB − base and CRAFT − +VIB, flow, nominal, over the paper's ablation tasks
  (``PAPER_TABLE_III_TASKS``) where any ran, else every task with both;
- beside them, one the paper has no row for: CRAFT − +force (torque as proprioception without
  the bottleneck, λ = 0), nominal, per backbone, over every task with both: what the
  bottleneck's curriculum adds to torque.

Where a task has several runs of the compared variant (a recipe's ``runs``), each gets a row
of its own, the tasks with one run in every row.
"""

from __future__ import annotations

from dataclasses import dataclass

from stages.report.loading import Result, direction
from stages.report.paired import bootstrap, seed_pairs, trial_outcomes
from stages.report.tables import (
    PAPER_TABLE_I,
    PAPER_TABLE_II,
    PAPER_TABLE_II_AVG,
    PAPER_TABLE_III,
    PAPER_TABLE_III_TASKS,
)


@dataclass(frozen=True)
class Claim:
    name: str  # "Table I (flow)", ...
    a: str
    b: str
    policy: str
    run: str
    cells: tuple[tuple[str, str], ...]  # (task, eval variant) averaged over
    scenes: int  # trial pairs, summed over cells and seeds
    rate_a: float  # mean over the cells of each side's success
    rate_b: float
    delta: float
    low: float
    high: float
    paper: float | None  # the paper's difference, in [-1, 1]; None: no figure of the paper's
    paper_text: str

    @property
    def reading(self) -> str:
        return direction(self.low, self.high)

    @property
    def paper_size(self) -> str:
        if self.paper is None:
            return "—"
        if self.paper > self.high:
            return "above the interval"
        return "below the interval" if self.paper < self.low else "inside the interval"

    def row(self) -> tuple[str, ...]:
        def pp(x: float) -> str:
            return f"{100 * x:+.1f} pp"

        tasks = ", ".join(task if variant == "nominal" else f"{task} ({variant})"
                          for task, variant in self.cells)
        return (self.name, f"{self.a} − {self.b}" + (f" ({self.run})" if self.run else ""),
                tasks, str(self.scenes), f"{100 * self.rate_a:.1f}% vs {100 * self.rate_b:.1f}%",
                pp(self.delta), f"[{pp(self.low)}, {pp(self.high)}]", self.reading,
                self.paper_text,
                "—" if self.paper is None else f"{pp(self.paper)}: {self.paper_size}")


HEADER = ("claim", "comparison", "cells", "scenes × seeds", "success", "Δ",
          "95% CI (bootstrap)", "reading", "the paper's", "the paper's Δ")
NOTE = ("Each of the paper's claims read over every task it covers: Δ is the mean over the "
        "cells (task and eval variant) of the paired difference on the held-out scenes, its 95% "
        "interval a bootstrap over the scenes within every seed of every cell. The reading is "
        "the direction's (holds: the interval above 0; does not hold: below; cannot be told: it "
        "holds 0); the last column says where the paper's own difference lies against the "
        "interval. Table I: every task with both; Table II: the paper's OOD cells; Table III: "
        "the paper's ablation tasks (usb_insertion, wipe_whiteboard, roll_plasticine) where any "
        "ran, else every task with the three. CRAFT − +force (every task with both) is not the "
        "paper's: it reads what the bottleneck adds to torque as proprioception.")


def _specs() -> list[tuple[str, str, str, str, float | None, str, str]]:
    """(name, a, b, policy, the paper's Δ (None: it has none), its text, which cells:
    nominal | ood | ablation) per claim."""
    out: list[tuple[str, str, str, str, float | None, str, str]] = [
        (f"Table I ({policy})", "craft", "base", policy, (after - before) / 100,
         f"{name} {before:.2f}% → {after:.2f}%", "nominal")
        for policy, (name, before, after) in PAPER_TABLE_I.items()]
    before, after = PAPER_TABLE_II_AVG
    out.append(("Table II (flow, OOD)", "craft", "base", "flow", (after - before) / 100,
                f"π0 {before}% → {after}%", "ood"))
    for a, b in (("vib", "base"), ("craft", "vib")):
        out.append((f"Table III ({'+VIB − base' if a == 'vib' else 'CRAFT − +VIB'})", a, b,
                    "flow", (PAPER_TABLE_III[a] - PAPER_TABLE_III[b]) / 100,
                    f"π0 {PAPER_TABLE_III[b]}% → {PAPER_TABLE_III[a]}%", "ablation"))
    out += [(f"the bottleneck over torque ({policy})", "craft", "force", policy, None,
             "— (no +force row)", "nominal") for policy in PAPER_TABLE_I]
    return out


def paper_claims(results: list[Result]) -> list[Claim]:
    """Every claim of the paper the results hold a paired comparison for."""
    import numpy as np

    outcomes = trial_outcomes(results)
    claims = []
    for name, a, b, policy, paper, paper_text, which in _specs():
        found: dict[tuple[str, str], dict[str, list]] = {}  # cell -> run -> per-seed pairs
        for key in sorted(outcomes, key=lambda k: tuple(map(str, k))):
            task, variant, p, variant_a, run = key
            if p != policy or variant_a != a or not _in(which, task, variant):
                continue
            paired = seed_pairs(outcomes, key, b)
            if paired is not None and paired[0] == policy:
                found.setdefault((task, variant), {})[run] = paired[2]
        if which == "ablation":
            found = {c: v for c, v in found.items() if c[0] in PAPER_TABLE_III_TASKS} or found
        labels = sorted({run for runs in found.values() for run in runs if run}) or [""]
        for label in labels:
            cells: dict[tuple[str, str], list] = {}
            for cell, runs in found.items():  # a task's one run, else the label's (or unnamed)
                pairs = next(iter(runs.values())) if len(runs) == 1 else \
                    runs.get(label) or runs.get("")
                if pairs:
                    cells[cell] = pairs
            if not cells:
                continue
            groups = [cells[c] for c in sorted(cells)]
            low, high = bootstrap(groups)
            claims.append(Claim(
                name, a, b, policy, label, tuple(sorted(cells)),
                sum(len(x) for g in groups for x, _ in g),
                float(np.mean([np.mean([x.mean() for x, _ in g]) for g in groups])),
                float(np.mean([np.mean([y.mean() for _, y in g]) for g in groups])),
                float(np.mean([np.mean([(x - y).mean() for x, y in g]) for g in groups])),
                low, high, paper, paper_text))
    return claims


def claim_rows(claims: list[Claim]) -> list[tuple[str, ...]]:
    """The rows of ``claims``, and a row for each claim of the paper they do not hold."""
    rows = []
    for name, a, b, _, paper, paper_text, _ in _specs():  # in the paper's order
        rows += [c.row() for c in claims if c.name == name] or [
            (name, f"{a} − {b}", "—", "0", "—", "—", "—", "cannot be told (no paired trials)",
             paper_text, "—" if paper is None else f"{100 * paper:+.1f} pp")]
    return rows


def _in(which: str, task: str, variant: str) -> bool:
    if which == "ood":
        return (task, variant) in PAPER_TABLE_II
    return variant == "nominal"
