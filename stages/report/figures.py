"""The report's figures: per-task success bars (the paper's Fig. 4), training curves,
modality reliance over training and the torque traces of a success and a failure (Fig. 5).

Each ``_plot_*`` writes one PNG (matplotlib, Agg backend, imported lazily).
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

from stages.common.metrics import wilson_interval
from stages.report.loading import Result, Run, Series, named_where_several
from stages.report.tables import pooled_counts


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


LEGEND_WRAP = 60  # characters a legend line holds: a run's settings wrap rather than widen
LEGEND_CHARS_PER_IN = 12  # characters of a "small" legend line per inch (DejaVu Sans, 8 pt)
LEGEND_HANDLE_CHARS = 6  # the colour patch and the gaps beside it, in characters


TITLE_WRAP = 60  # characters of a half-width panel's title at the small font


def _wrapped(label: str) -> str:
    """A legend entry: a long run name (its settings) on several lines."""
    return textwrap.fill(label, LEGEND_WRAP, break_on_hyphens=False)


def _save(plt: Any, fig: Any, path: Path, rect: tuple | None = None) -> None:
    """Lay out (within ``rect`` of the figure, if given), write the PNG (110 dpi) and free the
    figure."""
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- success, training and reliance figures ---------------------------------------------------
def plot_success(results: list[Result], path: Path) -> None:
    """Bars of the success rate per (policy/train variant), one panel per task, grouped by
    eval variant; a variant keeps its colour across panels.

    Results sharing a bar (several training seeds) are pooled: their trials are summed and
    the Wilson interval is that of the pooled counts. Each run's final policy only: the
    snapshots along a run are the learning curves' (``learning_curves.png``); and where any
    result is on the held-out eval scenes, those only (the diagnostics on the training and
    validation scenes are in the tables and the curves)."""
    plt = _pyplot()
    final = [r for r in results if r.final] or results
    shown = named_where_several([r for r in final if r.held_out] or final)
    pooled = pooled_counts(shown)
    tasks = sorted({task for task, _, _ in pooled})
    labels = sorted({label for _, _, label in pooled})
    colours = _colours(plt, labels)
    cols = min(2, len(tasks))
    rows = -(-len(tasks) // cols)
    texts = [_wrapped(label) for label in labels]
    # as many columns as the figure's width holds of the longest line (a handle's width more)
    widest = max(len(line) for t in texts for line in t.split("\n")) + LEGEND_HANDLE_CHARS
    ncol = max(1, min(len(labels), 4 * cols, int(7.0 * cols * LEGEND_CHARS_PER_IN) // widest))
    lines = sum(max(t.count("\n") + 1 for t in texts[i:i + ncol])
                for i in range(0, len(texts), ncol))
    legend_in = 0.35 + 0.2 * lines  # the legend's height [in], below the panels
    height = 3.2 * rows + legend_in
    fig, axes = plt.subplots(rows, cols, figsize=(7.0 * cols, height), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        groups = sorted({v for t, v, _ in pooled if t == task})
        present = [label for label in labels if any((task, v, label) in pooled for v in groups)]
        width = 0.8 / len(present)
        for j, label in enumerate(present):
            xs, ys, err_lo, err_hi, counts = [], [], [], [], []
            for g, variant in enumerate(groups):
                if (task, variant, label) not in pooled:
                    continue
                s, n = pooled[(task, variant, label)]
                rate = s / n if n else 0.0
                lo, hi = wilson_interval(s, n)
                xs.append(g - 0.4 + width * (j + 0.5))
                ys.append(rate)
                err_lo.append(max(0.0, rate - lo))
                err_hi.append(max(0.0, hi - rate))
                counts.append((s, n, hi))
            ax.bar(xs, ys, width * 0.92, label=label, color=colours[label],
                   yerr=[err_lo, err_hi], capsize=2)
            # a 0% bar has no height: a marker of its colour at the floor says whose it is
            ax.plot(xs, [0.0] * len(xs), "s", color=colours[label], markersize=4, clip_on=False)
            for x, (s, n, hi) in zip(xs, counts):  # the counts, above the whisker
                ax.text(x, hi + 0.02, f"{s}/{n}", ha="center", va="bottom", rotation=90,
                        fontsize="xx-small")
        ax.set_xticks(range(len(groups)), [g.replace(" (", "\n(") for g in groups])
        ax.set_xlim(-0.5, len(groups) - 0.5)
        ax.set_ylim(0.0, 1.18)
        ax.set_yticks([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
        ax.set_title(task, fontsize="medium")
        ax.set_ylabel("success rate")
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[label]) for label in labels]
    shared = " pooled over training seeds" if len(pooled) < len(shown) else ""
    fig.suptitle(f"success rate (Wilson 95% interval){shared}")
    fig.legend(handles, texts, fontsize="small", title="policy/train variant",
               title_fontsize="small", loc="lower center", ncol=ncol)
    _save(plt, fig, path, rect=(0, legend_in / height, 1, 1 - 0.35 / height))


def _colours(plt: Any, labels: list[str]) -> dict[str, Any]:
    """A colour per label, none repeated up to 20: the ten default colours, then tab20's ten
    lighter shades of them."""
    if len(labels) <= 10:
        return {label: f"C{i}" for i, label in enumerate(labels)}
    cmap = plt.get_cmap("tab20")
    order = [*range(0, 20, 2), *range(1, 20, 2)]
    return {label: cmap(order[i % 20]) for i, label in enumerate(labels)}


TRAINING_METRIC = "task_loss"  # the loss every variant shares (without the KL term)


def _smooth(values: Any, window: int) -> Any:
    """A centred moving average (the window shrinks at the ends); ``window`` 1 is the identity."""
    import numpy as np

    if window <= 1 or len(values) < 3:
        return np.asarray(values, dtype=float)
    kernel = np.ones(min(window, len(values)))  # "same" is as long as the longer of the two
    padded = np.convolve(values, kernel, mode="same")
    counts = np.convolve(np.ones(len(values)), kernel, mode="same")
    return padded / counts


def plot_training(runs: dict[str, dict[str, list[dict]]], path: Path) -> None:
    """The task loss over training, one panel per task: per policy/train variant the mean over
    its training seeds (a moving average of ~2% of the run) and, with several seeds, the band
    from their minimum to their maximum."""
    import numpy as np

    plt = _pyplot()
    tasks = sorted(runs)
    cols = 2 if len(tasks) > 1 else 1
    rows = max(1, -(-len(tasks) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    # one colour per policy/variant across the panels
    colours = _colours(plt, sorted({lb for t in tasks for lb in runs[t]}))
    if not tasks:
        axes[0, 0].set_visible(True)
        axes[0, 0].text(0.5, 0.5, "no training metrics", ha="center", va="center",
                        transform=axes[0, 0].transAxes)
    for ax, task in zip(axes.flat, tasks):
        drawn = 0
        for label, seeds in sorted(runs[task].items()):
            curves = [s[TRAINING_METRIC] for s in seeds if s[TRAINING_METRIC][0]]
            if not curves:
                continue
            n = min(len(c[0]) for c in curves)
            steps = np.asarray(curves[0][0][:n])
            window = max(1, n // 50)
            values = np.stack([_smooth(np.asarray(c[1][:n]), window) for c in curves])
            colour = colours[label]
            ax.plot(steps, values.mean(axis=0), color=colour, linewidth=1.4, label=label)
            if len(curves) > 1:
                ax.fill_between(steps, values.min(axis=0), values.max(axis=0), color=colour,
                                alpha=0.2, linewidth=0)
            drawn += 1
        if drawn:
            ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(task, fontsize="medium")
        ax.set_xlabel("step")
        ax.set_ylabel("task loss (moving average)")
        ax.grid(alpha=0.3, which="both")
    fig.suptitle("training: task loss per task (mean over seeds; band: min–max over seeds)",
                 fontsize="medium")
    if colours:  # one legend for every panel, outside the data
        handles = [plt.Line2D([], [], color=c, linewidth=2) for c in colours.values()]
        fig.legend(handles, [_wrapped(x) for x in colours], fontsize="small",
                   title="policy/train variant",
                   title_fontsize="small", loc="center left", bbox_to_anchor=(1.0, 0.5),
                   frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_reliance(runs: list[Run], path: Path) -> bool:
    """How much the actions move when the proprioception (torque for CRAFT) vs the images are
    swapped for another sample's, over training: small multiples, a panel per task (rows) and
    backbone (columns) on shared axes, a colour per train variant (the mean over its seeds, the
    band their range), solid for the proprioception swap and dashed for the images', one
    legend outside the data. False (nothing written) when no checkpoint logged it."""
    import numpy as np

    panels: dict[tuple[str, str], dict[str, list[Series]]] = {}
    for r, series in runs:
        if series.get("reliance/proprio", ([], []))[0]:
            variant = f"{r.train_variant} ({r.run})" if r.run else r.train_variant
            panels.setdefault((r.task, r.policy), {}).setdefault(variant, []).append(series)
    if not panels:
        return False
    tasks = sorted({t for t, _ in panels})
    policies = sorted({p for _, p in panels})
    variants = sorted({v for per in panels.values() for v in per})
    plt = _pyplot()
    colour = _colours(plt, variants)
    fig, axes = plt.subplots(len(tasks), len(policies), sharex=True, sharey=True,
                             figsize=(3.4 * len(policies) + 1.8, 2.3 * len(tasks) + 0.8),
                             squeeze=False)
    for (task, policy), per in panels.items():
        ax = axes[tasks.index(task), policies.index(policy)]
        for variant, seeds in sorted(per.items()):
            for key, style in (("proprio", "-"), ("images", "--")):
                curves = [s[f"reliance/{key}"] for s in seeds if s[f"reliance/{key}"][0]]
                n = min(len(c[0]) for c in curves)
                steps = np.asarray(curves[0][0][:n])
                values = np.asarray([c[1][:n] for c in curves])
                ax.plot(steps, values.mean(0), style, color=colour[variant], linewidth=1.4)
                if len(curves) > 1:
                    ax.fill_between(steps, values.min(0), values.max(0), color=colour[variant],
                                    alpha=0.12, linewidth=0)
    for row, task in enumerate(tasks):
        axes[row, 0].set_ylabel(f"{task}\naction change", fontsize="small")
    for col, policy in enumerate(policies):
        axes[0, col].set_title(policy, fontsize="medium")
        axes[-1, col].set_xlabel("training step")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colour[v], linewidth=2, label=_wrapped(v)) for v in variants]
    handles += [Line2D([], [], color="0.3", linestyle="-", label="swap proprio / torque"),
                Line2D([], [], color="0.3", linestyle="--", label="swap images")]
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(1.0, 0.5),
               fontsize="small", frameon=False)
    fig.suptitle("modality reliance: how far the actions move when one input is\nswapped "
                 "for another sample's (normalised L2; mean over seeds, band: range)",
                 fontsize="small")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return True


def _seed_band(ax: Any, seeds: list[Series], key: str, style: str, colour: Any,
               smooth: int = 1) -> None:
    """One curve per variant: the mean over its seeds of ``key`` (moving average of
    ``smooth`` points), and the range of the seeds as a band."""
    import numpy as np

    curves = [s[key] for s in seeds if s.get(key, ([], []))[0]]
    if not curves:
        return
    n = min(len(c[0]) for c in curves)
    steps = np.asarray(curves[0][0][:n])
    values = np.asarray([_smooth(c[1][:n], smooth) for c in curves])
    ax.plot(steps, values.mean(0), style, color=colour, linewidth=1.4)
    if len(curves) > 1:
        ax.fill_between(steps, values.min(0), values.max(0), color=colour, alpha=0.15,
                        linewidth=0)


CURRICULUM_PANELS = (("kl", "KL of the bottleneck [nats]"),
                     ("lambda", "λ, the KL's weight (log scale)"),
                     ("reliance/images", "image reliance [normalised L2]"))


def plot_curriculum(runs: dict[tuple[str, str], dict[str, list[tuple]]], path: Path) -> bool:
    """The VIB curriculum per (task, backbone), a row each: the KL, λ and the image reliance
    over training, a column each on shared, labelled axes; CRAFT solid, base dashed (its
    image reliance only: base has no bottleneck), the mean over the seeds with their range as
    a band; one legend outside the data. False if there is no CRAFT run."""
    if not runs:
        return False
    plt = _pyplot()
    rows = sorted(runs)
    fig, axes = plt.subplots(len(rows), 3, figsize=(10.5, 1.9 * len(rows) + 1.0),
                             sharex=True, sharey="col", squeeze=False)
    colours = {"craft": "C3", "base": "C0"}
    for row, (task, policy) in enumerate(rows):
        variants = runs[(task, policy)]
        for col, (key, _) in enumerate(CURRICULUM_PANELS):
            ax = axes[row, col]
            for variant, style in (("craft", "-"), ("base", "--")):
                if variant == "base" and key != "reliance/images":
                    continue
                seeds = [series for _, series in variants[variant]]
                _seed_band(ax, seeds, key, style, colours[variant],
                           smooth=25 if key == "kl" else 1)
            ax.grid(alpha=0.3)
        axes[row, 0].set_ylabel(f"{task}\n{policy}", fontsize="small")
    for col, (key, title) in enumerate(CURRICULUM_PANELS):
        axes[0, col].set_title(title, fontsize="small")
        axes[-1, col].set_xlabel("training step")
        if key == "kl":
            axes[0, col].set_yscale("symlog", linthresh=1.0)
        elif key == "lambda":  # exp(-t / T_decay): a straight line, whatever λ(0) is
            axes[0, col].set_yscale("log")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="C3", linestyle="-", label="craft (VIB + torque)"),
               Line2D([], [], color="C0", linestyle="--", label="base (image reliance)")]
    fig.legend(handles=handles, loc="upper center", ncol=2, fontsize="small", frameon=False,
               bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.45 / (1.9 * len(rows) + 1.0)))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


# --- the torque-trace figure (the paper's Fig. 5) ----------------------------------------------
def _trace_path(r: Result, seed: Any) -> Path | None:
    if not isinstance(seed, int):
        return None
    path = r.source.parent / "traces" / f"trial_{seed:06d}.npz"
    return path if path.is_file() else None


def _pick_traces(results: list[Result]) -> tuple[tuple[Result, dict, Path], ...] | None:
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


def plot_torque(results: list[Result], path: Path) -> str | None:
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
        title = f"{outcome}: {r.task}/{r.variant}, {r.label}, seed {rec.get('seed')}"
        axes[0, col].set_title(textwrap.fill(title, TITLE_WRAP, break_on_hyphens=False),
                               fontsize="small")  # a long run name wraps within its panel
        axes[1, col].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize="x-small", ncol=2)
    _save(plt, fig, path)
    return None
