"""The report's text: ``report.md`` and the self-contained ``report.html``."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path
from typing import Any

from stages.report.diagnosis import HEADER as DIAGNOSIS_HEADER
from stages.report.diagnosis import diagnose
from stages.report.loading import CHECKPOINT_COLUMNS, Result, is_number, load_checkpoints
from stages.report.reintegration import HEADER as REINTEGRATION_HEADER
from stages.report.reintegration import Reintegration, reintegration, verdict
from stages.report.tables import PAPER_NOTE, PaperTable

_HEADER = ("task", "eval variant", "policy", "train variant", "training seed", "policy at",
           "successes/trials", "rate", "Wilson 95% CI")


def _rows(results: list[Result]) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    """The success table's header and rows: one per result, with its training seed and the
    policy's point along its run (the final policy, or a snapshot's step and epochs), and a
    run column where runs differ in their settings."""
    runs = any(r.run for r in results)
    header = (*_HEADER[:4], "run", *_HEADER[4:]) if runs else _HEADER
    rows = []
    for r in results:
        at = "final" if r.final else f"step {r.step}"
        at += f" ({r.epochs:.1f} epochs)" if r.epochs is not None else ""
        rows.append((
            r.task, r.variant, r.policy, r.train_variant,
            *((r.run or "–",) if runs else ()),
            "–" if r.train_seed is None else str(r.train_seed), at,
            f"{r.successes}/{r.trials}", f"{100 * r.rate:.1f}%",
            f"[{100 * r.wilson95[0]:.1f}%, {100 * r.wilson95[1]:.1f}%]",
        ))
    return header, rows


def _trial_stats(r: Result) -> str:
    """Mean time and peak force over the trials, where the records carry them."""
    parts = []
    for key, unit in (("time_s", "s"), ("peak_force_n", "N")):
        values = [float(t[key]) for t in r.records if is_number(t.get(key))]
        if values:
            parts.append(f"mean {key} {sum(values) / len(values):.2f} {unit}")
    return ", ".join(parts)


_NOT_METRICS = ("seed", "success", "time_s")  # trial-record fields that are not task metrics


def _progress(results: list[Result]) -> list[tuple[str, tuple[str, ...], list[tuple[str, ...]]]]:
    """Per task: (task, header, rows) with the mean ± std over the trials of every numeric
    metric the trial records carry (depth, coverage, tilt, peak force, time to success...),
    one row per result. They show how far the failing trials got, which a rate cannot."""
    tasks: dict[str, list[Result]] = {}
    for r in results:
        tasks.setdefault(r.task, []).append(r)
    out = []
    for task, rs in tasks.items():
        keys = [k for k in dict.fromkeys(k for r in rs for t in r.records for k in t)
                if k not in _NOT_METRICS
                and any(is_number(t.get(k)) for r in rs for t in r.records)]
        if not keys:
            continue
        rows = []
        for r in rs:
            cells = []
            for k in keys:
                values = [float(t[k]) for t in r.records if is_number(t.get(k))]
                if not values:
                    cells.append("—")
                    continue
                mean = sum(values) / len(values)
                std = (sum((v - mean) ** 2 for v in values) / len(values)) ** 0.5
                n = f" (n={len(values)})" if len(values) != len(r.records) else ""
                cells.append(f"{mean:.4g} ± {std:.2g}{n}")
            rows.append((r.variant, r.policy, r.train_variant, *cells))
        out.append((task, ("eval variant", "policy", "train variant", *keys), rows))
    return out


def _seed_text(seeds: tuple[Any, ...]) -> str:
    """Seeds as compact ranges: ``1000–1019, 1030``."""
    if not seeds:
        return "—"
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        return ", ".join(str(s) for s in seeds)
    ordered = sorted(set(seeds))
    spans, start, prev = [], ordered[0], ordered[0]
    for s in [*ordered[1:], None]:
        if s is not None and s == prev + 1:
            prev = s
            continue
        spans.append(str(start) if start == prev else f"{start}–{prev}")
        if s is not None:
            start = prev = s
    return ", ".join(spans)


def _details(results: list[Result]) -> list[str]:
    lines = []
    for r in results:
        extra = _trial_stats(r)
        steps = f", {r.steps} training steps" if r.steps is not None else ""
        if r.train_seed is not None:
            steps += f", training seed {r.train_seed}"
        lines.append(
            f"- {r.task} / {r.variant} / {r.label}{steps}: seeds {_seed_text(r.seeds)}"
            + (f"; {extra}" if extra else "")
            + f" (`{_where(r.source)}`)"
        )
    return lines


def _where(source: Path) -> str:
    """A results.json by its place in the cache (``eval/<key16>/results.json``), so a copied
    cache reports the same; a file outside a cache by its path."""
    if len(source.parts) >= 3 and source.parent.parent.name == "eval":
        return "/".join(source.parts[-3:])
    return str(source)


def _md_table(header: tuple[str, ...] | list[str], rows: list[list[str]] | list[tuple[str, ...]]
              ) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|",
            *("| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows)]


_CHECKPOINT_HEADER = ("task", "checkpoint", "steps", *(c for _, c in CHECKPOINT_COLUMNS))
_CHECKPOINT_NOTE = ("Open loop on the validation demos: the largest joint error of the first 8 "
                    "predicted targets, against the demonstrator's; holding the last command "
                    "(sending it again) is the baseline to beat. Reliance: how much the actions move when "
                    "that input is swapped for another window's.")


def _section_md(title: str, text: str, header: tuple[str, ...], rows: list,
                image: str | None = None) -> list[str]:
    """A markdown section of a paragraph and a table (and a figure, ``image``: its file name);
    nothing without rows."""
    if not rows:
        return []
    figure = [f"![{title}]({image})", ""] if image else []
    return [f"## {title}", "", text, "", *_md_table(header, rows), "", *figure]


def _checkpoints_md(results: list[Result]) -> list[str]:
    return _section_md("Checkpoints", _CHECKPOINT_NOTE, _CHECKPOINT_HEADER,
                       load_checkpoints(results))


def _progress_md(results: list[Result]) -> list[str]:
    tables = _progress(results)
    if not tables:
        return []
    lines = ["## Task progress (mean ± std over the trials of each result)", "",
             ("Every numeric quantity the trial records carry; time_to_success_s over the "
             "successful trials only (n)."), ""]
    for task, header, rows in tables:
        lines += [f"**{task}**", "", *_md_table(header, rows), ""]
    return lines


def _reintegration_md(entries: list[Reintegration]) -> list[str]:
    return _section_md("Does vision come back? (each CRAFT run's image reliance against "
                       "base's)", verdict(entries) if entries else "", REINTEGRATION_HEADER,
                       [e.row() for e in entries])


_DIAGNOSIS_NOTE = ("Base's nominal success (pooled over its training seeds) beside the runs "
                   "that locate a failure: base on its own training scenes (a failure to fit), "
                   "`privileged` with the object's true pose (perception), `privileged-force` "
                   "with the pose and torque (force).")


def _diagnosis_md(results: list[Result]) -> list[str]:
    return _section_md("Where does each task fail?", _DIAGNOSIS_NOTE, DIAGNOSIS_HEADER,
                       [d.row() for d in diagnose(results)])


def markdown_report(title: str, results: list[Result], notes: list[str], reliance: bool = False,
              tables: list[PaperTable] | None = None, torque: bool = False,
              curriculum: bool = False, sections: list | None = None,
              lead: list | None = None) -> str:
    """The report in Markdown; ``sections``: extra (title, text, header, rows) sections after
    the training's (the learning curves and the ablation); ``lead``: those right after the
    paper's tables (what answers its claims)."""
    fit = [line for section in sections or [] for line in _section_md(*section)]
    first = [line for section in lead or [] for line in _section_md(*section)]
    paper: list[str] = []
    for t in tables or []:
        paper += [f"## {t.name}: {t.title}", "", t.caption, ""]
        paper += [*_md_table(t.header, t.rows), ""] if t.rows else []
        paper += [f"- missing: {m}" for m in t.missing] + ([""] if t.missing else [])
    paper += first
    if torque:
        paper += ["## Torque traces: a success and a failure (the paper's Fig. 5)", "",
                  "![torque traces](torque.png)", ""]
    header, rows = _rows(results)
    table = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows),
    ]
    parts = [
        f"# {title}",
        "",
        "Simulated results (MuJoCo); the paper's columns are its real-robot numbers, for context.",
        "Rates: successes/trials with the Wilson 95% interval; averages are the mean of the",
        "per-task rates, with the pooled counts beside them.",
        "",
        *paper,
        "## Success rates (every result; per-task bars as the paper's Fig. 4)",
        "",
        *table,
        "",
        "![success rate per variant](success.png)",
        "",
        *_progress_md(results),
        "## Trials",
        "",
        *_details(results),
        "",
        "## Training",
        "",
        *_checkpoints_md(results),
        "![training curves](training.png)",
        "",
        *(["How much the predicted actions change when the torque/proprioception input (solid)",
           "or the images (dashed) are swapped for another sample's, over training:", "",
           "![modality reliance](reliance.png)", ""] if reliance else []),
        *([("The VIB curriculum of every CRAFT run (solid) beside the matching base runs "
            "(dashed): KL and λ over training, and how much the actions depend on the images:"),
           "", "![the VIB curriculum](curriculum.png)", ""] if curriculum else []),
        *fit,
        *_reintegration_md(reintegration(results)),
        *_diagnosis_md(results),
        *(f"- note: {n}" for n in notes),
        *([""] if notes else []),
        "## Paper context",
        "",
        PAPER_NOTE,
        "",
    ]
    return "\n".join(parts)


def _html_table(header: tuple[str, ...] | list[str], rows) -> str:
    """One escaped HTML table (the HTML twin of :func:`_md_table`)."""
    esc = html.escape

    def cell(c: object) -> str:  # long run names (a+b+c) may wrap after a '+' (not a sign's)
        return re.sub(r"\+(?=[A-Za-z_])", "+<wbr>", esc(str(c)))
    return ("<table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>"
            + "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in row) + "</tr>"
                      for row in rows) + "</table>")


def html_report(title: str, results: list[Result], notes: list[str], figures: list[Path],
          tables: list[PaperTable] | None = None, sections: list | None = None,
          lead: list | None = None) -> str:
    esc = html.escape
    paper = ""
    for t in tables or []:
        paper += f"<h2>{esc(t.name)}: {esc(t.title)}</h2><p>{esc(t.caption)}</p>"
        if t.rows:
            paper += _html_table(t.header, t.rows)
        if t.missing:
            paper += "<ul>" + "".join(f"<li>missing: {esc(m)}</li>" for m in t.missing) + "</ul>"
    for name, text, header, rows, *_ in lead or []:
        paper += f"<h2>{esc(name)}</h2><p>{esc(text)}</p>" + _html_table(header, rows)
    imgs = "".join(
        f'<p><img alt="{esc(p.stem)}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"></p>'
        for p in figures
    )
    details = "".join(f"<li>{esc(line[2:])}</li>" for line in _details(results))
    extra = "".join(f"<h3>{esc(task)}</h3>{_html_table(header, rows)}"
                    for task, header, rows in _progress(results))
    if extra:
        extra = "<h2>Task progress (mean ± std over the trials)</h2>" + extra
    ckpt_rows = load_checkpoints(results)
    if ckpt_rows:
        extra += (f"<h2>Checkpoints</h2><p>{esc(_CHECKPOINT_NOTE)}</p>"
                  + _html_table(_CHECKPOINT_HEADER, ckpt_rows))
    for name, text, header, rows, *_ in sections or []:
        extra += f"<h2>{esc(name)}</h2><p>{esc(text)}</p>" + _html_table(header, rows)
    entries = reintegration(results)
    if entries:
        extra += ("<h2>Does vision come back?</h2>"
                  f"<p>{esc(verdict(entries))}</p>"
                  + _html_table(REINTEGRATION_HEADER, [e.row() for e in entries]))
    diagnoses = diagnose(results)
    if diagnoses:
        extra += (f"<h2>Where does each task fail?</h2><p>{esc(_DIAGNOSIS_NOTE)}</p>"
                  + _html_table(DIAGNOSIS_HEADER, [d.row() for d in diagnoses]))
    note_items = "".join(f"<li>{esc(n)}</li>" for n in notes)
    paper_note = "<br>".join(esc(line) for line in PAPER_NOTE.splitlines())
    return (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>{esc(title)}</title><style>"
        "body{font-family:sans-serif;max-width:80em;margin:2em auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.3em .6em}"
        "img{max-width:100%}</style></head><body>"
        f"<h1>{esc(title)}</h1>{paper}<h2>Success rates</h2>{_html_table(*_rows(results))}"
        f"{imgs}{extra}<h2>Trials</h2><ul>{details}</ul>"
        + (f"<h2>Notes</h2><ul>{note_items}</ul>" if notes else "")
        + f"<h2>Paper context</h2><p>{paper_note}</p></body></html>\n"
    )
