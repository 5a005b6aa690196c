"""Stage ``report``: eval results -> report.md (+ report.html) with success and training plots.

Inputs are eval artifact directories, each with a ``results.json`` (written by ``evaluate``).
Outputs in ``out_dir``: ``report.md``, ``report.html`` (self-contained, figures embedded),
``success.png`` (success rate per train variant with Wilson 95% intervals), ``curriculum.png``
(KL, λ and image reliance over training of every CRAFT run beside base, per task and
backbone), ``training.png``
(loss, task loss, KL and λ over training steps per variant, from each checkpoint's
``metrics.jsonl``), ``summary.json`` and ``cells.json`` (one record per eval result, for programs
that check the numbers: task, eval_variant, policy, train_variant, seed, successes, trials).

The stage is split by concept: :mod:`.loading` (results.json, metrics/reliance logs),
:mod:`.tables` (the paper's Tables I–III and numbers, pooling over training seeds),
:mod:`.figures` (the PNGs), :mod:`.reintegration` (each CRAFT run's end-of-training image
reliance against its base run's: did vision come back?), :mod:`.paired` (a variant against
base trial against trial on the same scenes, with a bootstrap interval), :mod:`.claims` (each
of the paper's claims read from those pairs over every task it covers), :mod:`.reliance`
("force first, vision later" from the reliance curves), :mod:`.diagnosis` (where each task
fails: base beside its training scenes, ``privileged`` and ``privileged-force``) and
:mod:`.text` (markdown and HTML);
this module keeps the stage's config and :func:`run`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.common.errors import BadInput
from stages.common.progress import ProgressFn, no_progress
from stages.common.settings import check, setting
from stages.common.stage import Stage
from stages.report import claims as paper_claims
from stages.report import reliance
from stages.report.curves import (
    ABLATION_HEADER,
    ABLATION_NOTE,
    CHOICE_HEADER,
    CHOICE_NOTE,
    CURVE_HEADER,
    CURVE_NOTE,
    GRID_NOTE,
    Choice,
    Curve,
    Grid,
    ablation_rows,
    beside_reported,
    choices,
    curve_rows,
    grids,
    learning_curves,
    plot_learning_curves,
    with_runs,
)
from stages.report.diagnosis import diagnose
from stages.report.figures import (
    TRAINING_METRIC,
    plot_curriculum,
    plot_reliance,
    plot_success,
    plot_torque,
    plot_training,
)
from stages.report.loading import (
    RELIANCE_KEYS,
    TRAINING_CURVES,
    curriculum_runs,
    load_result,
    named_where_several,
    read_runs,
    training_runs,
)
from stages.report.paired import PAIRED_HEADER, PAIRED_NOTE, paired_comparisons, paired_rows
from stages.report.reintegration import reintegration as reintegration_of
from stages.report.tables import (
    ABLATION_ROWS,
    PAPER_NOTE,
    PAPER_TABLE_I,
    PAPER_TABLE_II,
    PAPER_TABLE_II_AVG,
    PAPER_TABLE_III,
    PaperTable,
    paper_tables,
)
from stages.report.text import html_report, markdown_report

__all__ = [
    "ABLATION_ROWS",
    "PAPER_NOTE",
    "PAPER_TABLE_I",
    "PAPER_TABLE_II",
    "PAPER_TABLE_III",
    "PAPER_TABLE_II_AVG",
    "RELIANCE_KEYS",
    "TRAINING_CURVES",
    "PaperTable",
    "ReportConfig",
    "paper_tables",
    "run",
]


@dataclass(frozen=True)
class ReportConfig:
    """Configuration of ``report``. title: the report's heading."""

    title: str = setting("craft report", "The report's heading.")

    def __post_init__(self) -> None:
        check(self, "report")
        if not self.title.strip() or "\n" in self.title:
            raise BadInput(f"report.title must be a non-empty one-line string, got {self.title!r}")


CELLS_FILE = "cells.json"


def cells(results) -> list[dict[str, Any]]:
    """One record per eval result: ``{task, eval_variant, policy, train_variant, seed,
    successes, trials}`` (seed: the checkpoint's training seed; eval_variant "<v> (train
    scenes)" for a rollout on the demonstrations' scenes, "<v> (valid scenes)" on the
    validation range), and where they are known ``run`` (the settings that tell the run
    apart, :func:`~stages.report.curves.run_labels`), ``step`` and ``epochs``, ``checkpoint``
    (the key prefix of the policy's train artifact: ``craft eval <it> --seed <first_seed>``
    rolls the cell out again) and ``first_seed`` (the first scene's seed)."""
    out = []
    for r in results:
        cell = {"task": r.task, "eval_variant": r.variant, "policy": r.policy,
                "train_variant": r.train_variant, "seed": r.train_seed,
                "successes": r.successes, "trials": r.trials}
        if r.run:
            cell["run"] = r.run
        if r.step is not None:
            cell.update(step=r.step, epochs=r.epochs)
        if r.checkpoint_key:
            cell["checkpoint"] = r.checkpoint_key[:16]
        if r.seeds and isinstance(r.seeds[0], int):
            cell["first_seed"] = r.seeds[0]
        out.append(cell)
    return out


def fit_sections(curves: list[Curve], figure: bool, found: list[Grid],
                 chosen: list[Choice]) -> list[tuple]:
    """The learning curves', the ablation's and the grids' sections: (title, text, header,
    rows[, the figure's file])."""
    if not curves:
        return []
    return [("Learning curves (validation scenes)", CURVE_NOTE, CURVE_HEADER, curve_rows(curves),
             "learning_curves.png" if figure else None),
            ("What each setting bought (validation scenes)", ABLATION_NOTE, ABLATION_HEADER,
             ablation_rows(curves)),
            *((f"The grid: {g.task}, {g.policy}/{g.train_variant} (validation scenes)",
               GRID_NOTE, *g.table()) for g in found),
            *((("What the grid chose (validation scenes)", CHOICE_NOTE, CHOICE_HEADER,
                [c.row() for c in chosen]),) if chosen else ())]


def run(
    config: ReportConfig,
    inputs: dict[str, Any],
    out_dir: Path,
    progress: ProgressFn | None = None,
) -> Path:
    """Write the report of ``inputs["results"]`` (eval artifact dirs) into ``out_dir``.

    Returns the path of ``report.md``. Raises ``BadInput`` naming the file when a
    ``results.json`` is missing or malformed.
    """
    progress = progress or no_progress
    sources = inputs.get("results")
    if isinstance(sources, (str, Path)):
        sources = [sources]
    if not sources:
        raise BadInput("report needs at least one eval results artifact (inputs['results'])")
    results = with_runs(load_result(Path(p)) for p in sources)  # runs told apart, not pooled
    results.sort(key=lambda r: (r.task, r.variant, r.policy, r.train_variant, r.run,
                                -1 if r.train_seed is None else r.train_seed,
                                r.step or 0, str(r.source)))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    progress(0, 3, "report: results")

    runs, notes = read_runs(results)  # every checkpoint's metrics.jsonl, read once
    # the runs the tables report (on the held-out scenes): the training figures draw those,
    # not a grid's other cells beside its choice
    reported = {(r.task, r.policy, r.train_variant, r.run) for r in results if r.held_out}
    drawn = [(r, s) for r, s in runs
             if not beside_reported(r.task, r.policy, r.train_variant, r.run, reported)]
    drawn = list(zip(named_where_several([r for r, _ in drawn]), [s for _, s in drawn]))
    progress(1, 3, "report: figures")
    success_png, training_png = out_dir / "success.png", out_dir / "training.png"
    plot_success(results, success_png)
    plot_training(training_runs([(r, s) for r, s in drawn if s[TRAINING_METRIC][0]]),
                  training_png)  # the runs whose per-step log is here
    reliance_png = out_dir / "reliance.png"
    figures = [success_png, training_png]
    if plot_reliance(drawn, reliance_png):
        figures.append(reliance_png)
    curriculum_png = out_dir / "curriculum.png"
    if plot_curriculum(curriculum_runs(drawn), curriculum_png):
        figures.append(curriculum_png)
    torque_png = out_dir / "torque.png"
    torque_note = plot_torque(results, torque_png)
    if torque_note is None:
        figures.append(torque_png)
    else:
        notes.append(torque_note)
    tables = paper_tables(results)
    curves = learning_curves(results)
    curves_png = out_dir / "learning_curves.png"
    if plot_learning_curves(curves, curves_png, reported):
        figures.append(curves_png)
    pairs = paired_comparisons(results)
    found = grids(curves)
    chosen = choices(found)
    sections = fit_sections(curves, curves_png in figures, found, chosen)
    # what answers the paper comes first, right after its tables: each claim read, the paired
    # comparisons per task, force first and vision later
    read = paper_claims.paper_claims(results)
    force_pairs, claims = reliance.section(runs)
    lead: list[tuple[str, str, tuple[str, ...], list[tuple[str, ...]]]] = [
        ("The paper's claims, read (held-out scenes)", paper_claims.NOTE,
         paper_claims.HEADER, paper_claims.claim_rows(read))] if read else []
    if pairs:
        lead.append(("Paired comparisons (held-out scenes)", PAIRED_NOTE, PAIRED_HEADER,
                     paired_rows(pairs)))
    if force_pairs:
        lead += [("Force first, vision later (the reliance curves)", reliance.NOTE,
                  reliance.READING_HEADER, [c.row() for c in claims]),
                 ("Force first, vision later: each CRAFT run beside base's", reliance.PAIRS_NOTE,
                  reliance.HEADER, [p.row() for p in force_pairs])]
    progress(2, 3, "report: markdown")

    md_path, html_path = out_dir / "report.md", out_dir / "report.html"
    md_path.write_text(markdown_report(config.title, results, notes, reliance_png in figures, tables,
                                 torque_png in figures, curriculum_png in figures, sections, lead))
    html_path.write_text(html_report(config.title, results, notes, figures, tables, sections,
                                     lead))
    summary = {
        # relative to the artifact directory: the work dir is renamed when it is published
        "report": md_path.name,
        "html": html_path.name,
        "figures": [f.name for f in figures],
        "tables": {t.name: {"rows": t.rows, "missing": t.missing} for t in tables},
        "paired": [{**dataclasses.asdict(p), "reading": p.reading, "claim": p.claim}
                   for p in pairs],
        "claims": [{**dataclasses.asdict(c), "reading": c.reading, "paper_size": c.paper_size}
                   for c in read],
        "grids": [{"task": g.task, "policy": g.policy, "train_variant": g.train_variant,
                   "settings": list(g.keys), "cells": [
                       {"values": [r, c][:len(g.keys)], "final": list(v[:2]),
                        "curve": list(v[2:])} for (r, c), v in g.cells.items()]}
                  for g in found],
        "force_first_vision_later": {
            "pairs": [{**dataclasses.asdict(p), "force_first": p.force_first,
                       "vision_later": p.vision_later} for p in force_pairs],
            "readings": [dataclasses.asdict(c) for c in claims] if force_pairs else []},
        "grid_choices": [{"policy": c.policy, "train_variant": c.train_variant,
                          "settings": list(c.keys), "tasks": list(c.tasks),
                          "chosen": list(c.ranked[0][0][:len(c.keys)]),
                          "final": list(c.ranked[0][1][:2]), "curve": list(c.ranked[0][1][2:])}
                         for c in chosen],
        "learning_curves": [{"task": c.task, "policy": c.policy, "train_variant": c.train_variant,
                             "run": c.label, "seed": c.train_seed,
                             "points": [list(p) for p in c.points]} for c in curves],
        "rows": [
            {
                "task": r.task,
                "variant": r.variant,
                "policy": r.policy,
                "train_variant": r.train_variant,
                "successes": r.successes,
                "trials": r.trials,
                "success_rate": r.rate,
                "wilson95": list(r.wilson95),
            }
            for r in results
        ],
        # each CRAFT run's end-of-training image reliance against its base run's
        "reintegration": [{**dataclasses.asdict(e), "ratio": e.ratio,
                           "reintegrated": e.reintegrated} for e in reintegration_of(results)],
        # per task and backbone: base's nominal success beside privileged, privileged-force
        "diagnosis": [{"task": d.task, "policy": d.policy,
                       "cells": {k: list(v) for k, v in d.cells.items()},
                       "metrics": {k: list(v) for k, v in d.metrics.items()},
                       "verdict": d.verdict} for d in diagnose(results)],
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out_dir / CELLS_FILE).write_text(json.dumps(cells(results), indent=1) + "\n")
    progress(3, 3, "report")
    return md_path


STAGE = Stage("report", ReportConfig, run, inputs=("results",))
