"""Paired comparisons: a variant against base on the same scenes, with a bootstrap interval.

Every variant of a task is rolled out on the same eval scenes (seeds), so a difference in
success between two variants is measured trial against trial: per training seed s, the
difference d_s = mean over the scenes both rolled out of (success_a − success_b), and
Δ = the mean of d_s over the training seeds both trained. Its 95% interval is a bootstrap
over scenes within seeds (``BOOTSTRAP`` resamples; in each, every seed's scenes are drawn with
replacement, the same draw for both variants — the pairing — and Δ is recomputed), the
percentile interval. A reading says what the interval can: "holds" where it lies above 0,
"does not hold" where below, "cannot be told" where it holds 0.

Only held-out eval scenes (not the diagnostics' train or validation scenes) and final
policies are paired, each run (a recipe's ``runs``/``grid``) with the other variant's run of
the same name, or else with its one unnamed run (base trained once beside a CRAFT grid).
"""

from __future__ import annotations

from dataclasses import dataclass

from stages.report.loading import Result, direction
from stages.report.tables import PAPER_TABLE_I, PAPER_TABLE_II_AVG, PAPER_TABLE_III

BOOTSTRAP = 2000  # resamples of the scenes
BOOTSTRAP_SEED = 0  # the bootstrap's own generator: the same report from the same results
# (a, b): a − b. CRAFT − force: the bottleneck over torque alone (λ = 0), the limit of the
# curriculum's weakest start; the paper has no +force row, so no claim of its stands beside it
COMPARISONS = (("craft", "base"), ("vib", "base"), ("force", "base"), ("craft", "vib"),
               ("craft", "force"), ("craft", "factr"))
# the paper's claim for a comparison on nominal trials, in points, from its Tables I and III
PAPER_CLAIMS = {
    **{("craft", "base", policy): f"{after - before:+.1f} pp ({name}, Table I, 5 tasks)"
       for policy, (name, before, after) in PAPER_TABLE_I.items()},
    **{(a, b, "flow"): f"{PAPER_TABLE_III[a] - PAPER_TABLE_III[b]:+.1f} pp (Table III, 3 tasks)"
       for a, b in (("vib", "base"), ("craft", "vib"))}}
PAPER_OOD_CLAIM = (f"{PAPER_TABLE_II_AVG[1] - PAPER_TABLE_II_AVG[0]:+.2f} pp (π0, Table II: "
                   f"{PAPER_TABLE_II_AVG[0]}% → {PAPER_TABLE_II_AVG[1]}%)")


@dataclass(frozen=True)
class Paired:
    task: str
    eval_variant: str
    policy: str
    a: str  # the train variant compared ...
    b: str  # ... against this one
    run: str
    seeds: tuple[int | None, ...]  # the training seeds both trained
    scenes: int  # scenes both rolled out, summed over the seeds
    rate_a: float
    rate_b: float
    delta: float  # Δ, in [-1, 1]
    low: float
    high: float
    b_policy: str = ""  # b's backbone where it is not a's (FACTR on ACT against CRAFT)

    @property
    def reading(self) -> str:
        return direction(self.low, self.high)

    @property
    def claim(self) -> str:
        if self.eval_variant != "nominal":
            return PAPER_OOD_CLAIM if (self.a, self.b, self.policy) == ("craft", "base", "flow") \
                else "—"
        return PAPER_CLAIMS.get((self.a, self.b, self.policy), "—")


def trial_outcomes(results: list[Result]) -> dict[tuple, dict[int | None, dict[int, float]]]:
    """(task, eval variant, policy, train variant, run) -> training seed -> scene -> success."""
    out: dict[tuple, dict[int | None, dict[int, float]]] = {}
    for r in results:
        if not r.final or not r.held_out:
            continue
        key = (r.task, r.variant, r.policy, r.train_variant, r.run)
        scenes = out.setdefault(key, {}).setdefault(r.train_seed, {})
        for rec in r.records:
            if isinstance(rec.get("seed"), int) and "success" in rec:
                scenes[rec["seed"]] = float(bool(rec["success"]))
    return out


def paired_comparisons(results: list[Result]) -> list[Paired]:
    """Every comparison of :data:`COMPARISONS` the results hold both sides of, per task, eval
    variant, backbone and run, sorted by them."""
    import numpy as np

    outcomes = trial_outcomes(results)
    rows = []
    for (task, variant, policy, train_variant, run), by_seed in sorted(
            outcomes.items(), key=lambda kv: tuple(map(str, kv[0]))):
        for a, b in COMPARISONS:
            if train_variant != a:
                continue
            found = seed_pairs(outcomes, (task, variant, policy, a, run), b)
            if found is None:
                continue
            b_policy, seeds, pairs = found
            low, high = bootstrap([pairs])
            rows.append(Paired(
                task, variant, policy, a, b, run, seeds, sum(len(x) for x, _ in pairs),
                float(np.mean([x.mean() for x, _ in pairs])),
                float(np.mean([y.mean() for _, y in pairs])),
                float(np.mean([(x - y).mean() for x, y in pairs])), low, high,
                b_policy if b_policy != policy else ""))
    return rows


def seed_pairs(outcomes: dict, key: tuple, b: str) -> tuple[str, tuple, list] | None:
    """Train variant ``b`` against the run ``key`` = (task, eval variant, policy, train
    variant, run) of :func:`trial_outcomes`: (b's backbone, the training seeds both trained, per
    seed the (a's, b's) success arrays over the scenes both rolled out), or None where ``b``
    has no run to pair with. b's run is the one of the same name, else its one unnamed run
    (base beside a CRAFT grid), on another backbone where it is trained on one only (FACTR's
    ACT)."""
    import numpy as np

    task, variant, policy, _, run = key
    by_seed = outcomes[key]
    b_policy = policy if any(k[:4] == (task, variant, policy, b) for k in outcomes) \
        else _only_backbone(outcomes, task, variant, b)
    other = (outcomes.get((task, variant, b_policy, b, run))
             or outcomes.get((task, variant, b_policy, b, "")))
    if other is None:
        return None
    seeds = tuple(sorted((s for s in by_seed if s in other), key=str))
    pairs = []
    for s in seeds:
        scenes = sorted(set(by_seed[s]) & set(other[s]))
        if scenes:
            pairs.append((np.array([by_seed[s][x] for x in scenes]),
                          np.array([other[s][x] for x in scenes])))
    return (b_policy, seeds, pairs) if pairs else None


def bootstrap(cells: list[list[tuple]]) -> tuple[float, float]:
    """The 95% percentile interval of Δ = the mean over ``cells`` (tasks) of the mean over
    each cell's seeds of the mean paired difference, every seed's scenes resampled with
    replacement (the same draw for both sides), :data:`BOOTSTRAP` times."""
    import numpy as np

    rng = np.random.default_rng(BOOTSTRAP_SEED)
    draws = np.zeros(BOOTSTRAP)
    for pairs in cells:
        cell = np.zeros(BOOTSTRAP)
        for xa, xb in pairs:
            idx = rng.integers(0, len(xa), size=(BOOTSTRAP, len(xa)))
            cell += (xa[idx] - xb[idx]).mean(axis=1)
        draws += cell / len(pairs)
    draws /= len(cells)
    low, high = np.percentile(draws, [2.5, 97.5])
    return float(low), float(high)


def _only_backbone(outcomes: dict, task: str, variant: str, b: str) -> str:
    """The one backbone ``b`` is trained on for ``task`` ("" when none or several)."""
    backbones = {k[2] for k in outcomes if (k[0], k[1], k[3]) == (task, variant, b)}
    return backbones.pop() if len(backbones) == 1 else ""


PAIRED_HEADER = ("task", "eval variant", "backbone", "comparison", "training seeds",
                 "scenes × seeds", "success", "Δ", "95% CI (bootstrap)", "reading",
                 "the paper's claim")
PAIRED_NOTE = ("Each comparison trial against trial on the same held-out scenes: Δ is the mean "
               "over training seeds of the per-seed difference in success over the scenes both "
               "variants rolled out; its 95% interval a bootstrap over scenes within seeds "
               f"({BOOTSTRAP} resamples, the same draw for both sides). The reading: holds "
               "(interval above 0), does not hold (below), cannot be told (it holds 0). The "
               "paper's claims are real-robot averages over its tasks, for context.")


def paired_rows(rows: list[Paired]) -> list[tuple[str, ...]]:
    def pp(x: float) -> str:
        return f"{100 * x:+.1f} pp"

    return [(p.task, p.eval_variant, p.policy,
             f"{p.a} − {p.b}" + (f" on {p.b_policy}" if p.b_policy else "")
             + (f" ({p.run})" if p.run else ""),
             ", ".join("—" if s is None else str(s) for s in p.seeds), str(p.scenes),
             f"{100 * p.rate_a:.0f}% vs {100 * p.rate_b:.0f}%", pp(p.delta),
             f"[{pp(p.low)}, {pp(p.high)}]", p.reading, p.claim) for p in rows]
