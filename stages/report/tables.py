"""The paper's tables (I–III) filled from simulated eval results, and the paper's own numbers.

Results that share a cell (several training seeds of one task x eval variant x policy x train
variant) are pooled: their trials are summed and the Wilson interval is that of the pooled
counts. With two or more training seeds a cell also gives each seed's rate and their mean ± the
sample standard deviation over seeds; an average over tasks does the same with each seed's mean
over the tasks. Rates are printed in percent, differences in percentage points (pp).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from stages.common.metrics import wilson_interval
from stages.report.loading import Result, on_eval_scenes

# The paper context that closes the report (the real-robot setup and its numbers).
PAPER_NOTE = """\
For context, the paper's numbers come from a real Franka robot, not this simulation, and are not
directly comparable (50 teleoperated demos per task; 20 trials for USB, shaft-to-hole and carton,
12 for wipe and plasticine):

- average success over five tasks: RDT 22.66% → 48.32% with CRAFT; π0-base 25.32% → 60.68%;
- out of distribution (π0): USB socket height/visual 1/10 → 4/10, different carton 10/20 → 15/20,
  whiteboard angle 2/10 → 6/10, plasticine colour 2/20 → 12/20 (average 22.5% → 58.75%);
- ablation (π0, USB + wipe + plasticine, 10 trials each): base 20.0%, +VIB 46.7%,
  +VIB & force (CRAFT) 56.7%."""


# The paper's real-robot numbers (its Tables I–III), in percent.
PAPER_TABLE_I = {"flow": ("π0", 25.32, 60.68), "diffusion": ("RDT", 22.66, 48.32)}
PAPER_TABLE_II = {  # (task, eval variant) -> (without, with) as (successes, trials)
    ("usb_insertion", "ood-task"): ((1, 10), (4, 10)),
    ("flip_carton", "ood-object"): ((10, 20), (15, 20)),
    ("wipe_whiteboard", "ood-task"): ((2, 10), (6, 10)),
    ("roll_plasticine", "ood-object"): ((2, 20), (12, 20)),
}
PAPER_TABLE_II_AVG = (22.5, 58.75)
PAPER_TABLE_III = {"base": 20.0, "vib": 46.7, "craft": 56.7}
PAPER_TABLE_III_TASKS = ("usb_insertion", "wipe_whiteboard", "roll_plasticine")
ABLATION_ROWS = (("base", "base"), ("vib", "+VIB"), ("craft", "+VIB & force (CRAFT)"))


@dataclass(frozen=True)
class PaperTable:
    """One of the paper's tables, filled only from the results given; ``missing`` names the
    cells no result fills."""

    name: str
    title: str
    caption: str
    header: tuple[str, ...]
    rows: list[list[str]]
    missing: list[str]


@dataclass(frozen=True)
class _Cell:
    successes: int
    trials: int
    train_seeds: tuple[int, ...]
    # (training seed, successes, trials) of each result pooled here, by seed (None: unknown)
    per_seed: tuple[tuple[int | None, int, int], ...] = ()

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    def seed_rates(self) -> dict[int, float]:
        """Each known training seed's rate (its results pooled)."""
        counts: dict[int, tuple[int, int]] = {}
        for seed, s, n in self.per_seed:
            if seed is not None:
                old = counts.get(seed, (0, 0))
                counts[seed] = (old[0] + s, old[1] + n)
        return {seed: s / n for seed, (s, n) in sorted(counts.items()) if n}

    def text(self) -> str:
        lo, hi = wilson_interval(self.successes, self.trials)
        rates = self.seed_rates()
        if len(rates) > 1:
            mean, std = _mean_std(list(rates.values()))
            per_seed = ", ".join(f"{seed}: {100 * r:.0f}%" for seed, r in rates.items())
            return (f"{100 * mean:.1f} ± {100 * std:.1f}% over seeds ({per_seed}; pooled "
                    f"{self.successes}/{self.trials}, [{100 * lo:.1f}%, {100 * hi:.1f}%])")
        seeds = f"; train seeds {', '.join(map(str, self.train_seeds))}" if self.train_seeds else ""
        return (f"{100 * self.rate:.1f}% ({self.successes}/{self.trials}, "
                f"[{100 * lo:.1f}%, {100 * hi:.1f}%]{seeds})")


def _mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n − 1; 0 for one value)."""
    mean = sum(values) / len(values)
    if len(values) < 2:
        return mean, 0.0
    return mean, (sum((v - mean) ** 2 for v in values) / (len(values) - 1)) ** 0.5


def _cells(results: list[Result]) -> dict[tuple[str, str, str, str], _Cell]:
    """Pooled over training seeds: (task, eval variant, policy, train variant) -> cell."""
    cells: dict[tuple[str, str, str, str], _Cell] = {}
    for r in results:
        key = (r.task, r.variant, r.policy, r.train_variant)
        old = cells.get(key, _Cell(0, 0, ()))
        seeds = old.train_seeds + ((r.train_seed,) if r.train_seed is not None else ())
        cells[key] = _Cell(old.successes + r.successes, old.trials + r.trials,
                           tuple(sorted(set(seeds))),
                           old.per_seed + ((r.train_seed, r.successes, r.trials),))
    return cells


def _average(cells: list[_Cell]) -> str:
    """Mean of per-task rates, with the pooled counts and their Wilson interval; with two or
    more training seeds common to every task, also each seed's mean over the tasks and their
    mean ± std."""
    mean = sum(c.rate for c in cells) / len(cells)
    s, n = sum(c.successes for c in cells), sum(c.trials for c in cells)
    lo, hi = wilson_interval(s, n)
    rates = [c.seed_rates() for c in cells]
    common = sorted(set.intersection(*(set(r) for r in rates))) if rates else []
    if len(common) > 1:
        by_seed = {seed: sum(r[seed] for r in rates) / len(rates) for seed in common}
        m, sd = _mean_std(list(by_seed.values()))
        per_seed = ", ".join(f"{seed}: {100 * v:.1f}%" for seed, v in by_seed.items())
        return (f"{100 * m:.1f} ± {100 * sd:.1f}% over seeds (mean of {len(cells)} tasks per "
                f"seed: {per_seed}; pooled {s}/{n}, [{100 * lo:.1f}%, {100 * hi:.1f}%])")
    seeds = sorted({x for c in cells for x in c.train_seeds})
    seed_text = f"; train seeds {', '.join(map(str, seeds))}" if seeds else ""
    return (f"{100 * mean:.1f}% (mean of {len(cells)} tasks; pooled {s}/{n}, "
            f"[{100 * lo:.1f}%, {100 * hi:.1f}%]{seed_text})")


def _average_over_tasks(cells, variant: str, policy: str, train_variants: tuple[str, ...]
                        ) -> tuple[list[str], dict[str, list[_Cell]]]:
    """Tasks evaluated on ``variant`` for every one of ``train_variants`` of ``policy``, and the
    cells of each train variant on them (the averages compare like with like)."""
    tasks = sorted({k[0] for k in cells if k[1] == variant and k[2] == policy})
    both = [t for t in tasks if all((t, variant, policy, v) in cells for v in train_variants)]
    return both, {v: [cells[(t, variant, policy, v)] for t in both] for v in train_variants}


def paper_tables(results: list[Result]) -> list[PaperTable]:
    """Tables I–III of the paper, from ``results`` only; missing cells are named.

    Runs that differ in their settings (``Result.run``: a recipe's ``runs`` or ``grid``) are
    never pooled. Only runs rolled out on the held-out eval scenes enter the tables (a grid's
    runs on the validation scenes are its choices, tabulated by the grid's own sections). Where
    each backbone has one such run (each backbone's choice of a grid), one set of tables holds
    every backbone at its own run, the caption naming them; where a backbone has several, each
    run gets its own tables, its results beside those of the variants trained once (e.g. base
    beside every run of a CRAFT grid), named "Table I (<run>)"; a table no run fills is given
    once, with what is missing."""
    held_out = {(r.policy, r.run) for r in results if r.run and r.held_out}
    results = [r for r in results if not r.run or (r.policy, r.run) in held_out]
    runs = sorted({run for _, run in held_out})
    if not runs:
        cells = _cells(results)
        return [_table_i(cells), _table_ii(cells), _table_iii(cells)]
    plain = [r for r in results if not r.run]
    per_policy: dict[str, set[str]] = {}
    for policy, run in held_out:
        per_policy.setdefault(policy, set()).add(run)
    if all(len(v) == 1 for v in per_policy.values()):  # one run per backbone: one set
        chosen = {policy: next(iter(v)) for policy, v in sorted(per_policy.items())}
        cells = _with_plain([r for r in results if r.run], plain)
        note = (" Where a backbone's runs of a task differ in their settings, the one reported: "
                + "; ".join(f"{policy} {run}" for policy, run in chosen.items()) + ".")
        return [dataclasses.replace(t, caption=t.caption + note)
                for t in (_table_i(cells), _table_ii(cells), _table_iii(cells))]
    per_run = []
    for run in runs:
        cells = _with_plain([r for r in results if r.run == run], plain)
        per_run.append([dataclasses.replace(t, name=f"{t.name} ({run})") for t in
                        (_table_i(cells), _table_ii(cells), _table_iii(cells))])
    out = []
    for kind in range(3):
        filled = [tables[kind] for tables in per_run if tables[kind].rows]
        out += filled or [dataclasses.replace(per_run[0][kind],
                                              name=per_run[0][kind].name.split(" (")[0])]
    return out


def _with_plain(own: list[Result], plain: list[Result]) -> dict[tuple[str, str, str, str], _Cell]:
    """The cells of a run's results, and of the results trained once (no run) where the run
    has none of their task, eval variant, backbone and train variant."""
    have = {(r.task, r.variant, r.policy, r.train_variant) for r in own}
    return _cells(own + [r for r in plain
                         if (r.task, r.variant, r.policy, r.train_variant) not in have])


def _table_i(cells) -> PaperTable:
    rows, missing = [], []
    for policy, (paper_name, p_without, p_with) in PAPER_TABLE_I.items():
        tasks, by = _average_over_tasks(cells, "nominal", policy, ("base", "craft"))
        if not tasks:
            missing.append(f"{policy}: no task evaluated on nominal with both base and craft")
            continue
        delta = 100 * (sum(c.rate for c in by["craft"]) - sum(c.rate for c in by["base"])) / len(tasks)
        rows.append([f"{policy} ({paper_name}-style)", ", ".join(tasks), _average(by["base"]),
                     _average(by["craft"]), f"{delta:+.1f} pp",
                     f"{p_without:.2f}% → {p_with:.2f}% ({p_with - p_without:+.2f} pp)"])
    factr = sorted({k[2] for k in cells if k[1] == "nominal" and k[3] == "factr"})
    for policy in factr:  # the paper's baseline row: FACTR (ACT, torque, blurred vision)
        tasks, by = _average_over_tasks(cells, "nominal", policy, ("factr",))
        rows.append([f"FACTR ({policy}, the paper's baseline)", ", ".join(tasks),
                     _average(by["factr"]), "—", "—", "bars in its Fig. 4, no number given"])
    return PaperTable(
        "Table I", "average success without and with CRAFT, per backbone",
        "Nominal trials; without CRAFT = train variant base, with CRAFT = craft; the mean over "
        "the tasks evaluated with both. FACTR, where trained, is the mean over its own tasks.",
        ("backbone", "tasks", "without CRAFT", "with CRAFT", "Δ", "paper (real robot)"),
        rows, missing)


def _table_ii(cells) -> PaperTable:
    rows, missing = [], []
    ood = sorted({(k[0], k[1]) for k in cells if k[2] == "flow" and k[1] != "nominal"
                  and on_eval_scenes(k[1])})
    with_both = []
    for task, variant in ood:
        base, craft = cells.get((task, variant, "flow", "base")), cells.get((task, variant, "flow", "craft"))
        for name, cell in (("base", base), ("craft", craft)):
            if cell is None:
                missing.append(f"{task} / {variant}: no flow/{name} result")
        paper = PAPER_TABLE_II.get((task, variant))
        paper_text = (f"{paper[0][0]}/{paper[0][1]} → {paper[1][0]}/{paper[1][1]}"
                      if paper else "—")
        rows.append([task, variant, base.text() if base else "missing",
                     craft.text() if craft else "missing", paper_text])
        if base and craft:
            with_both.append((base, craft))
    if with_both:
        rows.append(["average", f"{len(with_both)} OOD cells", _average([b for b, _ in with_both]),
                     _average([c for _, c in with_both]),
                     f"{PAPER_TABLE_II_AVG[0]}% → {PAPER_TABLE_II_AVG[1]}%"])
    if not ood:
        missing.append("no out-of-distribution results of the flow backbone")
    return PaperTable(
        "Table II", "out-of-distribution success, flow (π0-style) backbone",
        "OOD eval variants; without CRAFT = base, with CRAFT = craft.",
        ("task", "OOD variant", "without CRAFT", "with CRAFT", "paper (real robot)"),
        rows, missing)


def _table_iii(cells) -> PaperTable:
    rows, missing = [], []
    variants = tuple(v for v, _ in ABLATION_ROWS)
    tasks, by = _average_over_tasks(cells, "nominal", "flow", variants)
    if tasks:
        for variant, label in ABLATION_ROWS:
            rows.append([label, variant, ", ".join(tasks), _average(by[variant]),
                         f"{PAPER_TABLE_III[variant]:.1f}%"])
    else:
        present = {k[3] for k in cells if k[1] == "nominal" and k[2] == "flow"}
        missing.append("no task evaluated on nominal with every one of flow/base, flow/vib and "
                       f"flow/craft (present: {', '.join(sorted(present)) or 'none'})")
    return PaperTable(
        "Table III", "ablation: base, +VIB, +VIB & force",
        "Flow backbone, nominal trials; the mean over the tasks evaluated with all three.",
        ("model", "train variant", "tasks", "success", "paper (real robot)"), rows, missing)


# --- pooling for the per-task bars ----------------------------------------------------------
def pooled_counts(results: list[Result]) -> dict[tuple[str, str, str], tuple[int, int]]:
    """(successes, trials) per (task, eval variant, policy/train variant), summed over the
    results that share them (e.g. several training seeds)."""
    pooled: dict[tuple[str, str, str], tuple[int, int]] = {}
    for r in results:
        s, n = pooled.get((r.task, r.variant, r.label), (0, 0))
        pooled[(r.task, r.variant, r.label)] = (s + r.successes, n + r.trials)
    return pooled

