"""Stage ``report``: eval results -> report.md (+ report.html) with success and training plots.

Inputs are eval artifact directories, each with a ``results.json`` (written by ``evaluate``).
Outputs in ``out_dir``: ``report.md``, ``report.html`` (self-contained, figures embedded),
``success.png`` (success rate per train variant with Wilson 95% intervals), ``training.png``
(loss, task loss, KL and λ over training steps per variant, from each checkpoint's
``metrics.jsonl``) and ``summary.json``.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.errors import BadInput
from stages.metrics import wilson_interval
from stages.progress import ProgressFn, no_progress

TRAINING_CURVES = (  # metrics.jsonl key -> plot title
    ("loss", "loss"),
    ("task_loss", "task loss"),
    ("kl", "KL"),
    ("lambda", "λ (VIB weight)"),
)
PAPER_NOTE = """\
For context, the paper's numbers come from a real Franka robot, not this simulation, and are not
directly comparable (50 teleoperated demos per task; 20 trials for USB, shaft-to-hole and carton,
12 for wipe and plasticine):

- average success over five tasks: RDT 22.66% → 48.32% with CRAFT; π0-base 25.32% → 60.68%;
- out of distribution (π0): USB socket height/visual 1/10 → 4/10, different carton 10/20 → 15/20,
  whiteboard angle 2/10 → 6/10, plasticine colour 2/20 → 12/20 (average 22.5% → 58.75%);
- ablation (π0, USB + wipe + plasticine, 10 trials each): base 20.0%, +VIB 46.7%,
  +VIB & force (CRAFT) 56.7%."""


@dataclass(frozen=True)
class ReportConfig:
    """Configuration of ``report``. title: the report's heading."""

    title: str = "craft report"

    def __post_init__(self) -> None:
        if not isinstance(self.title, str) or not self.title.strip() or "\n" in self.title:
            raise BadInput(f"report.title must be a non-empty one-line string, got {self.title!r}")


@dataclass(frozen=True)
class _Result:
    source: Path
    task: str
    variant: str  # the eval variant
    policy: str
    train_variant: str
    trials: int
    successes: int
    wilson95: tuple[float, float]
    seeds: tuple[Any, ...]
    records: tuple[dict[str, Any], ...]
    metrics_path: Path | None
    steps: int | None
    train_seed: int | None  # the checkpoint's training seed, where results.json gives it

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    @property
    def label(self) -> str:
        return f"{self.policy}/{self.train_variant}"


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
    results = [_load_result(Path(p)) for p in sources]
    results.sort(key=lambda r: (r.task, r.variant, r.policy, r.train_variant, str(r.source)))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    progress(0, 3, "report: results")

    curves, notes = _load_curves(results)
    progress(1, 3, "report: figures")
    success_png, training_png = out_dir / "success.png", out_dir / "training.png"
    _plot_success(results, success_png)
    _plot_training(curves, training_png)
    reliance_png = out_dir / "reliance.png"
    figures = [success_png, training_png]
    if _plot_reliance(curves, reliance_png):
        figures.append(reliance_png)
    torque_png = out_dir / "torque.png"
    torque_note = _plot_torque(results, torque_png)
    if torque_note is None:
        figures.append(torque_png)
    else:
        notes.append(torque_note)
    tables = paper_tables(results)
    progress(2, 3, "report: markdown")

    md_path, html_path = out_dir / "report.md", out_dir / "report.html"
    md_path.write_text(_markdown(config.title, results, notes, reliance_png in figures, tables,
                                 torque_png in figures))
    html_path.write_text(_html(config.title, results, notes, figures, tables))
    summary = {
        # relative to the artifact directory: the work dir is renamed when it is published
        "report": md_path.name,
        "html": html_path.name,
        "figures": [f.name for f in figures],
        "tables": {t.name: {"rows": t.rows, "missing": t.missing} for t in tables},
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
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    progress(3, 3, "report")
    return md_path


# --- loading ----------------------------------------------------------------------------------
def _load_result(source: Path) -> _Result:
    path = source if source.name == "results.json" else source / "results.json"
    if not path.is_file():
        raise BadInput(f"{path}: no such results file (expected an eval artifact directory)")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise BadInput(f"{path}: not valid JSON ({' '.join(str(e).split())})") from None
    if not isinstance(data, dict):
        raise BadInput(f"{path}: expected a JSON object")

    def need(key: str, kind: type | tuple[type, ...]) -> Any:
        if key not in data:
            raise BadInput(f"{path}: missing key '{key}'")
        value = data[key]
        if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
            raise BadInput(f"{path}: '{key}' has type {type(value).__name__}")
        return value

    task, variant = need("task", str), need("variant", str)
    policy, train_variant = need("policy", str), need("train_variant", str)
    trials, successes = need("trials", int), need("successes", int)
    if trials < 0 or not 0 <= successes <= trials:
        raise BadInput(f"{path}: successes = {successes} with trials = {trials}")
    wilson = data.get("wilson95")
    if wilson is None:
        wilson = wilson_interval(successes, trials)
    elif (
        not isinstance(wilson, list)
        or len(wilson) != 2
        or not all(isinstance(x, (int, float)) and 0 <= x <= 1 for x in wilson)
    ):
        raise BadInput(f"{path}: 'wilson95' must be [lo, hi] in [0, 1], got {wilson!r}")
    seeds = data.get("seeds", [])
    records = data.get("trial_records", [])
    if not isinstance(seeds, list) or not isinstance(records, list):
        raise BadInput(f"{path}: 'seeds' and 'trial_records' must be lists")
    if not all(isinstance(r, dict) for r in records):
        raise BadInput(f"{path}: 'trial_records' must be a list of objects")
    ckpt = data.get("checkpoint") or {}
    if not isinstance(ckpt, dict):
        raise BadInput(f"{path}: 'checkpoint' must be an object")
    metrics_path = ckpt.get("metrics_path")
    return _Result(
        source=path,
        task=task,
        variant=variant,
        policy=policy,
        train_variant=train_variant,
        trials=trials,
        successes=successes,
        wilson95=(float(wilson[0]), float(wilson[1])),
        seeds=tuple(seeds),
        records=tuple(records),
        metrics_path=Path(metrics_path) if isinstance(metrics_path, str) else None,
        steps=ckpt.get("steps") if isinstance(ckpt.get("steps"), int) else None,
        train_seed=ckpt.get("seed") if isinstance(ckpt.get("seed"), int) else None,
    )


def _load_curves(
    results: list[_Result],
) -> tuple[dict[str, dict[str, tuple[list[float], list[float]]]], list[str]]:
    """Training curves per checkpoint label: {label: {metric: (steps, values)}}, and notes."""
    curves: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    notes: list[str] = []
    seen: set[Path] = set()
    for r in results:
        if r.metrics_path is None or r.metrics_path in seen:
            continue
        seen.add(r.metrics_path)
        if not r.metrics_path.is_file():
            notes.append(f"training metrics of {r.label} not found at `{r.metrics_path}`")
            continue
        series: dict[str, tuple[list[float], list[float]]] = {
            k: ([], []) for k, _ in TRAINING_CURVES
        }
        bad = 0
        for line in r.metrics_path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except ValueError:
                bad += 1  # e.g. a line cut by a crash mid-write
                continue
            if not isinstance(rec, dict) or not _is_number(rec.get("step")):
                continue
            for key, _ in TRAINING_CURVES:
                if _is_number(rec.get(key)):
                    series[key][0].append(float(rec["step"]))
                    series[key][1].append(float(rec[key]))
        if bad:
            notes.append(f"{bad} unreadable line(s) skipped in `{r.metrics_path}`")
        label = r.label if r.train_seed is None else f"{r.label} seed {r.train_seed}"
        while label in curves:  # two checkpoints of one variant: keep both apart
            label += "'"
        series.update(_load_reliance(r.metrics_path.with_name("reliance.jsonl")))
        curves[label] = series
    return curves, notes


RELIANCE_KEYS = ("proprio", "images")


def _load_reliance(path: Path) -> dict[str, tuple[list[float], list[float]]]:
    """``reliance/<input>`` series from the train artifact's reliance.jsonl (may be absent)."""
    series: dict[str, tuple[list[float], list[float]]] = {
        f"reliance/{k}": ([], []) for k in RELIANCE_KEYS}
    if not path.is_file():
        return series
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and _is_number(rec.get("step")):
            for key in RELIANCE_KEYS:
                if _is_number(rec.get(key)):
                    series[f"reliance/{key}"][0].append(float(rec["step"]))
                    series[f"reliance/{key}"][1].append(float(rec[key]))
    return series


def _plot_reliance(
    curves: dict[str, dict[str, tuple[list[float], list[float]]]], path: Path
) -> bool:
    """How much the actions move when torque/proprio vs images are swapped, over training.

    Returns False (and writes nothing) when no checkpoint logged the diagnostic.
    """
    drawn = {label: s for label, s in curves.items() if s.get("reliance/proprio", ([], []))[0]}
    if not drawn:
        return False
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    for i, (label, series) in enumerate(drawn.items()):
        colour = f"C{i}"
        for key, style in (("proprio", "-"), ("images", "--")):
            steps, values = series[f"reliance/{key}"]
            ax.plot(steps, values, style, color=colour, marker="o", markersize=3,
                    label=f"{label}: swap {'proprio/torque' if key == 'proprio' else 'images'}")
    ax.set_xlabel("step")
    ax.set_ylabel("action change (normalised L2)")
    ax.set_title("modality reliance: what the actions depend on")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# --- figures ----------------------------------------------------------------------------------
def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pooled(results: list[_Result]) -> dict[tuple[str, str, str], tuple[int, int]]:
    """(successes, trials) per (task, eval variant, policy/train variant), summed over the
    results that share them (e.g. several training seeds)."""
    pooled: dict[tuple[str, str, str], tuple[int, int]] = {}
    for r in results:
        s, n = pooled.get((r.task, r.variant, r.label), (0, 0))
        pooled[(r.task, r.variant, r.label)] = (s + r.successes, n + r.trials)
    return pooled


def _plot_success(results: list[_Result], path: Path) -> None:
    """Bars of the success rate per (policy/train variant), grouped by (task, eval variant).

    Results sharing a bar (several training seeds) are pooled: their trials are summed and
    the Wilson interval is that of the pooled counts."""
    plt = _pyplot()
    pooled = _pooled(results)
    groups = sorted({(task, variant) for task, variant, _ in pooled})
    labels = sorted({label for _, _, label in pooled})
    width = 0.8 / len(labels)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 + 1.4 * len(groups) * len(labels) ** 0.5), 3.6))
    for j, label in enumerate(labels):
        xs, ys, err_lo, err_hi = [], [], [], []
        for g, (task, variant) in enumerate(groups):
            if (task, variant, label) not in pooled:
                continue
            s, n = pooled[(task, variant, label)]
            rate = s / n if n else 0.0
            lo, hi = wilson_interval(s, n)
            xs.append(g - 0.4 + width * (j + 0.5))
            ys.append(rate)
            err_lo.append(max(0.0, rate - lo))
            err_hi.append(max(0.0, hi - rate))
        ax.bar(xs, ys, width * 0.92, label=label, yerr=[err_lo, err_hi], capsize=3)
    ax.set_xticks(range(len(groups)), [f"{t}\n{v}" for t, v in groups])
    ax.set_ylim(0.0, 1.05)
    ax.set_ylabel("success rate")
    shared = " pooled over training seeds" if len(pooled) < len(results) else ""
    ax.set_title(f"success rate (Wilson 95% interval){shared}")
    ax.legend(fontsize="small", title="policy/train variant", title_fontsize="small")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_training(
    curves: dict[str, dict[str, tuple[list[float], list[float]]]], path: Path
) -> None:
    """2x2 panels of the training metrics over steps, one line per checkpoint."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(9.0, 6.0), sharex=True)
    for ax, (key, title) in zip(axes.flat, TRAINING_CURVES):
        drawn = False
        for label, series in curves.items():
            steps, values = series[key]
            if steps:
                ax.plot(steps, values, label=label, linewidth=1.2)
                drawn = True
        if not drawn:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("step")
    if any(any(s[0] for s in series.values()) for series in curves.values()):
        axes[0, 0].legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- text -------------------------------------------------------------------------------------
_HEADER = (
    "task",
    "eval variant",
    "policy",
    "train variant",
    "successes/trials",
    "rate",
    "Wilson 95% CI",
)


def _rows(results: list[_Result]) -> list[tuple[str, ...]]:
    return [
        (
            r.task,
            r.variant,
            r.policy,
            r.train_variant,
            f"{r.successes}/{r.trials}",
            f"{100 * r.rate:.1f}%",
            f"[{100 * r.wilson95[0]:.1f}%, {100 * r.wilson95[1]:.1f}%]",
        )
        for r in results
    ]


def _trial_stats(r: _Result) -> str:
    """Mean time and peak force over the trials, where the records carry them."""
    parts = []
    for key, unit in (("time_s", "s"), ("peak_force_n", "N")):
        values = [float(t[key]) for t in r.records if _is_number(t.get(key))]
        if values:
            parts.append(f"mean {key} {sum(values) / len(values):.2f} {unit}")
    return ", ".join(parts)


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


def _details(results: list[_Result]) -> list[str]:
    lines = []
    for r in results:
        extra = _trial_stats(r)
        steps = f", {r.steps} training steps" if r.steps is not None else ""
        if r.train_seed is not None:
            steps += f", training seed {r.train_seed}"
        lines.append(
            f"- {r.task} / {r.variant} / {r.label}{steps}: seeds {_seed_text(r.seeds)}"
            + (f"; {extra}" if extra else "")
            + f" (`{r.source}`)"
        )
    return lines


def _md_table(header: tuple[str, ...] | list[str], rows: list[list[str]] | list[tuple[str, ...]]
              ) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|",
            *("| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows)]


def _markdown(title: str, results: list[_Result], notes: list[str], reliance: bool = False,
              tables: list[PaperTable] | None = None, torque: bool = False) -> str:
    paper: list[str] = []
    for t in tables or []:
        paper += [f"## {t.name}: {t.title}", "", t.caption, ""]
        paper += [*_md_table(t.header, t.rows), ""] if t.rows else []
        paper += [f"- missing: {m}" for m in t.missing] + ([""] if t.missing else [])
    if torque:
        paper += ["## Torque traces: a success and a failure (the paper's Fig. 5)", "",
                  "![torque traces](torque.png)", ""]
    rows = _rows(results)
    table = [
        "| " + " | ".join(_HEADER) + " |",
        "|" + "|".join("---" for _ in _HEADER) + "|",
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
        "## Trials",
        "",
        *_details(results),
        "",
        "## Training",
        "",
        "![training curves](training.png)",
        "",
        *(["How much the predicted actions change when the torque/proprioception input (solid)",
           "or the images (dashed) are swapped for another sample's, over training:", "",
           "![modality reliance](reliance.png)", ""] if reliance else []),
        *(f"- note: {n}" for n in notes),
        *([""] if notes else []),
        "## Paper context",
        "",
        PAPER_NOTE,
        "",
    ]
    return "\n".join(parts)


def _html(title: str, results: list[_Result], notes: list[str], figures: list[Path],
          tables: list[PaperTable] | None = None) -> str:
    esc = html.escape
    paper = ""
    for t in tables or []:
        paper += f"<h2>{esc(t.name)}: {esc(t.title)}</h2><p>{esc(t.caption)}</p>"
        if t.rows:
            paper += ("<table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in t.header) + "</tr>"
                      + "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>"
                                for row in t.rows) + "</table>")
        if t.missing:
            paper += "<ul>" + "".join(f"<li>missing: {esc(m)}</li>" for m in t.missing) + "</ul>"
    head = "".join(f"<th>{esc(h)}</th>" for h in _HEADER)
    body = "".join(
        "<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>" for row in _rows(results)
    )
    imgs = "".join(
        f'<p><img alt="{esc(p.stem)}" src="data:image/png;base64,'
        f'{base64.b64encode(p.read_bytes()).decode()}"></p>'
        for p in figures
    )
    details = "".join(f"<li>{esc(line[2:])}</li>" for line in _details(results))
    note_items = "".join(f"<li>{esc(n)}</li>" for n in notes)
    paper_note = "<br>".join(esc(line) for line in PAPER_NOTE.splitlines())
    return (
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>{esc(title)}</title><style>"
        "body{font-family:sans-serif;max-width:60em;margin:2em auto}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.3em .6em}"
        "img{max-width:100%}</style></head><body>"
        f"<h1>{esc(title)}</h1>{paper}<h2>Success rates</h2><table><tr>{head}</tr>{body}</table>"
        f"{imgs}<h2>Trials</h2><ul>{details}</ul>"
        + (f"<h2>Notes</h2><ul>{note_items}</ul>" if notes else "")
        + f"<h2>Paper context</h2><p>{paper_note}</p></body></html>\n"
    )


# --- the paper's tables -----------------------------------------------------------------------
# The paper's real-robot numbers (DESIGN.md), in percent.
PAPER_TABLE_I = {"flow": ("π0", 25.32, 60.68), "diffusion": ("RDT", 22.66, 48.32)}
PAPER_TABLE_II = {  # (task, eval variant) -> (without, with) as (successes, trials)
    ("usb_insertion", "ood-task"): ((1, 10), (4, 10)),
    ("flip_carton", "ood-object"): ((10, 20), (15, 20)),
    ("wipe_whiteboard", "ood-task"): ((2, 10), (6, 10)),
    ("roll_plasticine", "ood-object"): ((2, 20), (12, 20)),
}
PAPER_TABLE_II_AVG = (22.5, 58.75)
PAPER_TABLE_III = {"base": 20.0, "vib": 46.7, "craft": 56.7}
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

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    def text(self) -> str:
        lo, hi = wilson_interval(self.successes, self.trials)
        seeds = f"; train seeds {', '.join(map(str, self.train_seeds))}" if self.train_seeds else ""
        return (f"{100 * self.rate:.1f}% ({self.successes}/{self.trials}, "
                f"[{100 * lo:.1f}%, {100 * hi:.1f}%]{seeds})")


def _cells(results: list[_Result]) -> dict[tuple[str, str, str, str], _Cell]:
    """Pooled over training seeds: (task, eval variant, policy, train variant) -> cell."""
    cells: dict[tuple[str, str, str, str], _Cell] = {}
    for r in results:
        key = (r.task, r.variant, r.policy, r.train_variant)
        old = cells.get(key, _Cell(0, 0, ()))
        seeds = old.train_seeds + ((r.train_seed,) if r.train_seed is not None else ())
        cells[key] = _Cell(old.successes + r.successes, old.trials + r.trials,
                           tuple(sorted(set(seeds))))
    return cells


def _average(cells: list[_Cell]) -> str:
    """Mean of per-task rates, with the pooled counts and their Wilson interval."""
    mean = sum(c.rate for c in cells) / len(cells)
    s, n = sum(c.successes for c in cells), sum(c.trials for c in cells)
    lo, hi = wilson_interval(s, n)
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


def paper_tables(results: list[_Result]) -> list[PaperTable]:
    """Tables I–III of the paper, from ``results`` only; missing cells are named."""
    cells = _cells(results)
    return [_table_i(cells), _table_ii(cells), _table_iii(cells)]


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
    return PaperTable(
        "Table I", "average success without and with CRAFT, per backbone",
        "Nominal trials; without CRAFT = train variant base, with CRAFT = craft; the mean over "
        "the tasks evaluated with both.",
        ("backbone", "tasks", "without CRAFT", "with CRAFT", "Δ", "paper (real robot)"),
        rows, missing)


def _table_ii(cells) -> PaperTable:
    rows, missing = [], []
    ood = sorted({(k[0], k[1]) for k in cells if k[1] != "nominal" and k[2] == "flow"})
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


# --- the torque-trace figure (the paper's Fig. 5) ----------------------------------------------
def _trace_path(r: _Result, seed: Any) -> Path | None:
    if not isinstance(seed, int):
        return None
    path = r.source.parent / "traces" / f"trial_{seed:06d}.npz"
    return path if path.is_file() else None


def _pick_traces(results: list[_Result]) -> tuple[tuple[_Result, dict, Path], ...] | None:
    """(result, record, trace) of a success and a failure: from one result where one has both
    (CRAFT first), else from two results of one task."""
    order = sorted(results, key=lambda r: (r.train_variant != "craft", r.variant != "nominal"))
    found: dict[str, dict[bool, tuple]] = {}
    for r in order:
        mine: dict[bool, tuple] = {}
        for rec in r.records:
            ok = bool(rec.get("success"))
            if ok not in mine and (path := _trace_path(r, rec.get("seed"))) is not None:
                mine[ok] = (r, rec, path)
        if len(mine) == 2:
            return mine[True], mine[False]
        for ok, item in mine.items():
            found.setdefault(r.task, {}).setdefault(ok, item)
    for pair in found.values():
        if len(pair) == 2:
            return pair[True], pair[False]
    return None


def _plot_torque(results: list[_Result], path: Path) -> str | None:
    """Torque traces of a success and a failure; None when drawn, else why not."""
    import numpy as np

    picked = _pick_traces(results)
    if picked is None:
        return "no torque-trace figure: the results hold no traced success and failure of one task"
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10.0, 5.5), sharex="col")
    for col, (r, rec, trace) in enumerate(picked):
        data = np.load(trace)
        t = data["t"]
        for row, (key, label) in enumerate((("tau_ext", "τ_ext [N·m]"), ("tau", "τ applied [N·m]"))):
            ax = axes[row, col]
            for j in range(data[key].shape[1] if data[key].ndim == 2 else 0):
                ax.plot(t, data[key][:, j], linewidth=1.0, label=f"joint {j + 1}")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        outcome = "success" if rec.get("success") else "failure"
        axes[0, col].set_title(f"{outcome}: {r.task}/{r.variant}, {r.label}, seed {rec.get('seed')}",
                               fontsize="small")
        axes[1, col].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize="x-small", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None
