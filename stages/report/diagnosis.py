"""Where does a task fail? Base's nominal success beside the runs that locate a failure.

A policy can fail for want of perception (it does not see where the object is), of fitting
(it does not reproduce its own demonstrations) or of acting (it knows where to go and still
cannot do it). The runs that tell these apart are, per task and backbone:

- ``base`` on held-out scenes (the paper's cell) and, where given, on the demonstrations' own
  scenes (``craft eval --split train``): a failure on both is a failure to fit, not to
  generalise;
- ``privileged``: the same fine-tune with the object's true pose as input. Success there and
  not in base puts the failure in perception;
- ``privileged-force``: the pose and the joint torque. Success beyond ``privileged`` is what
  force adds once perception is solved.

:func:`diagnose` pools each of them over its training seeds (nominal trials only), gives the
median of every numeric trial metric (e.g. off_axis_m, peak_force_n) for base and
``privileged``, and states the first rule of :func:`_verdict` that holds. The oracles (the
demonstrations' own actions through the same executor) are a benchmark, not a report input.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

from stages.report.loading import Result, is_number

FLOOR = 0.2  # a rate at or above this is "off the floor"
MARGIN = 0.2  # a diagnostic run "does better" by at least this much
NOMINAL = "nominal"
TRAIN_SCENES = f"{NOMINAL} (train scenes)"
COLUMNS = (  # (train variant, eval variant) -> the column's name
    (("base", NOMINAL), "base"),
    (("base", TRAIN_SCENES), "base on its training scenes"),
    (("privileged", NOMINAL), "privileged (true object pose)"),
    (("privileged-force", NOMINAL), "privileged + torque"),
)
_SKIPPED_METRICS = {"seed", "success", "time_s", "time_to_success_s"}


@dataclass(frozen=True)
class Diagnosis:
    task: str
    policy: str
    cells: dict[str, tuple[int, int]]  # column -> (successes, trials), pooled over seeds
    metrics: dict[str, tuple[float, float | None]]  # metric -> (base median, privileged's)
    verdict: str

    def rate(self, column: str) -> float | None:
        k, n = self.cells.get(column, (0, 0))
        return k / n if n else None

    def row(self) -> tuple[str, ...]:
        def cell(column: str) -> str:
            if column not in self.cells:
                return "—"
            k, n = self.cells[column]
            return f"{k}/{n} ({100 * k / n:.0f}%)" if n else "—"

        metrics = "; ".join(f"{name} {base:.3g}" + ("" if priv is None else f" → {priv:.3g}")
                            for name, (base, priv) in self.metrics.items())
        return (self.task, self.policy, *(cell(name) for _, name in COLUMNS),
                metrics or "—", self.verdict)


HEADER = ("task", "backbone", *(name for _, name in COLUMNS),
          "trial medians: base → privileged", "what it says")


def _pooled(results: list[Result]) -> tuple[int, int]:
    return sum(r.successes for r in results), sum(r.trials for r in results)


def _medians(results: list[Result]) -> dict[str, float]:
    values: dict[str, list[float]] = {}
    for r in results:
        for record in r.records:
            for name, value in record.items():
                if name not in _SKIPPED_METRICS and is_number(value):
                    values.setdefault(name, []).append(float(value))
    return {name: statistics.median(v) for name, v in sorted(values.items()) if v}


def diagnose(results: list[Result]) -> list[Diagnosis]:
    """One entry per (task, backbone) with a nominal base result, sorted."""
    groups: dict[tuple[str, str], dict[str, list[Result]]] = {}
    for r in results:
        for (train_variant, eval_variant), column in COLUMNS:
            if (r.train_variant, r.variant) == (train_variant, eval_variant):
                groups.setdefault((r.task, r.policy), {}).setdefault(column, []).append(r)
    out = []
    base_column = COLUMNS[0][1]
    for (task, policy), columns in sorted(groups.items()):
        if base_column not in columns:
            continue
        cells = {name: _pooled(rs) for name, rs in columns.items()}
        base = _medians(columns[base_column])
        privileged = _medians(columns.get(COLUMNS[2][1], []))
        metrics = {name: (value, privileged.get(name)) for name, value in base.items()}
        entry = Diagnosis(task, policy, cells, metrics, "")
        out.append(Diagnosis(task, policy, cells, metrics, _verdict(entry)))
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _verdict(d: Diagnosis) -> str:
    """The first rule that holds, in this order: base off the floor (and then what the runs
    that do better by ``MARGIN`` say of the shortfall); base fits its training
    scenes (off the floor there, and by ``MARGIN`` above held-out ones) but not held-out ones;
    privileged does better (perception); privileged + torque
    does better (force); privileged fails too (not perception alone); base fails its own
    training scenes (fitting); no diagnostic run."""
    base, train = d.rate("base"), d.rate(COLUMNS[1][1])
    privileged, with_force = d.rate(COLUMNS[2][1]), d.rate(COLUMNS[3][1])
    assert base is not None
    if base >= FLOOR:  # what still stands between base and the diagnostics that do better
        text = f"off the floor: base succeeds in {_pct(base)} of held-out scenes"
        if privileged is not None and privileged >= base + MARGIN:
            text += (f"; the shortfall is perception: given the object's true pose the same "
                     f"fine-tune succeeds in {_pct(privileged)}")
        if with_force is not None and with_force >= max(base, privileged or 0.0) + MARGIN:
            text += f"; the pose and torque give {_pct(with_force)}"
        if train is not None and train >= base + MARGIN:
            text += f"; on its own training scenes {_pct(train)} (it generalises less than it fits)"
        return text
    if train is not None and train >= max(FLOOR, base + MARGIN):
        return (f"generalisation: base succeeds in {_pct(train)} of its own training scenes "
                f"but {_pct(base)} of held-out ones")
    if privileged is not None and privileged >= base + MARGIN:
        text = (f"perception: given the object's true pose the same fine-tune succeeds in "
                f"{_pct(privileged)} (base {_pct(base)}); the camera features do not locate "
                f"the object well enough")
        if with_force is not None and with_force >= privileged + MARGIN:
            text += f"; torque beside the pose lifts it to {_pct(with_force)}"
        if train is not None:
            text += f"; on its own training scenes base succeeds in {_pct(train)}"
        return text
    if with_force is not None and with_force >= base + MARGIN:
        alone = "no run" if privileged is None else _pct(privileged)
        return (f"force: the pose alone gives {alone}, the pose and torque "
                f"{_pct(with_force)} (base {_pct(base)})")
    if privileged is not None:
        text = (f"not perception alone: even given the object's true pose the fine-tune "
                f"succeeds in {_pct(privileged)}"
                + ("" if with_force is None else f" ({_pct(with_force)} with torque)")
                + "; what fails is turning it into actions precise enough")
        closer = [f"{name} {b:.3g} → {q:.3g}" for name, (b, q) in d.metrics.items()
                  if q is not None and b > 0 and 0 <= q <= b / 2]
        if closer:
            text += (f" (perception is part of it: with the true pose the medians fall, "
                     f"{', '.join(closer)})")
        if train is not None:
            text += (f"; base fails on its own training scenes too ({_pct(train)}): a failure "
                     f"to fit, not to generalise")
        return text
    if train is not None:
        return (f"a failure to fit: base succeeds in {_pct(train)} of its own training scenes; "
                f"no privileged run says whether perception is the cause")
    return "no diagnostic run (privileged, train scenes) to locate the failure"
