"""Learning curves and the settings ablation, both on the validation scenes.

A training run is told apart from the others of its task, backbone and variant by the training
settings that differ among them (:func:`run_labels`: e.g. ``action_mode=ee``); its learning
curve is its success on the validation scenes (``craft eval --split valid``) against the epochs
its policy had trained (the final policy and the snapshots kept along the run,
``craft eval --snapshot``). The ablation table puts each run's last point beside the others,
so a reader sees what each setting bought, and the curve says whether more epochs would.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from stages.common.metrics import wilson_interval
from stages.report.loading import Result

# settings that never tell runs apart: replicates, logging, the curve's own bookkeeping
UNLABELLED = ("seed", "checkpoints", "snapshots", "reliance_windows", "t_decay")
CURVE_SPLIT = "valid"


def run_settings(results: Iterable[Result]) -> dict[Path, tuple[tuple[str, str], ...]]:
    """Each result's run: the training settings whose values differ among the results of its
    task, backbone and variant, its base's as ``base.<name>`` (sorted ``(key, value)`` pairs,
    values as written; () where none differ or results.json gives no settings)."""
    results = list(results)
    groups: dict[tuple[str, str, str], list[Result]] = {}
    for r in results:
        groups.setdefault((r.task, r.policy, r.train_variant), []).append(r)
    runs: dict[Path, tuple[tuple[str, str], ...]] = {}
    for members in groups.values():
        configs = [r.train_config or {} for r in members]
        keys = sorted(k for k in {k for c in configs for k in c}
                      if k.removeprefix("base.") not in UNLABELLED)  # base.<k>: its base's
        varying = [k for k in keys if len({repr(c.get(k)) for c in configs}) > 1]
        for r, c in zip(members, configs):
            runs[r.source] = tuple((k, str(c.get(k))) for k in varying)
    return runs


def label_of(settings: tuple[tuple[str, str], ...]) -> str:
    """A run's name: its settings as ``key=value, ...`` ("" for none)."""
    return ", ".join(f"{k}={v}" for k, v in settings)


def run_labels(results: Iterable[Result]) -> dict[Path, str]:
    """Each result's run label (:func:`run_settings`, named by :func:`label_of`)."""
    return {path: label_of(settings) for path, settings in run_settings(results).items()}


def with_runs(results: Iterable[Result]) -> list[Result]:
    """The results with their ``run`` and ``run_settings`` set (:func:`run_settings`), so
    that runs of one task, backbone and variant that differ in their settings are never pooled
    in a bar, a curve or a table: only their training seeds are."""
    import dataclasses

    results = list(results)
    runs = run_settings(results)
    return [dataclasses.replace(r, run=label_of(runs.get(r.source, ())),
                                run_settings=runs.get(r.source, ())) for r in results]


@dataclass(frozen=True)
class Curve:
    """One training run's validation success against epochs."""

    task: str
    policy: str
    train_variant: str
    label: str  # run_labels' settings, "" for the only run
    train_seed: int | None
    points: tuple[tuple[float, int, int], ...]  # (epochs, successes, trials), by epochs
    settings: tuple[tuple[str, str], ...] = ()  # the label's (key, value) pairs

    @property
    def name(self) -> str:
        run = f"{self.policy}/{self.train_variant}"
        return f"{run} ({self.label})" if self.label else run

    @property
    def last(self) -> tuple[float, int, int]:
        return self.points[-1]

    @property
    def best(self) -> tuple[float, int, int]:
        return max(self.points, key=lambda p: (p[1] / max(p[2], 1), -p[0]))


def learning_curves(results: Iterable[Result]) -> list[Curve]:
    """The curves of every run with results on the validation scenes of the nominal variant,
    sorted by task, backbone, variant, run (``Result.run``: :func:`with_runs`) and training
    seed."""
    runs: dict[tuple, dict[float, tuple[int, int]]] = {}
    settings: dict[str, tuple[tuple[str, str], ...]] = {}  # a run's label -> its settings
    for r in results:
        if r.split != CURVE_SPLIT or r.epochs is None or not r.variant.startswith("nominal"):
            continue
        key = (r.task, r.policy, r.train_variant, r.run, r.train_seed)
        s, n = runs.setdefault(key, {}).get(r.epochs, (0, 0))
        runs[key][r.epochs] = (s + r.successes, n + r.trials)
        settings[r.run] = r.run_settings
    return [Curve(task, policy, variant, label, seed,
                  tuple((e, s, n) for e, (s, n) in sorted(pts.items())), settings[label])
            for (task, policy, variant, label, seed), pts
            in sorted(runs.items(), key=lambda kv: tuple(map(str, kv[0])))]


CURVE_HEADER = ("task", "run", "training seed", "epochs: successes/trials on validation scenes")
ABLATION_HEADER = ("task", "run", "training seed", "epochs", "validation success", "95% CI",
                   "best along the curve")


def curve_rows(curves: list[Curve]) -> list[tuple[str, ...]]:
    return [(c.task, c.name, "—" if c.train_seed is None else str(c.train_seed),
             " · ".join(f"{e:g}: {s}/{n}" for e, s, n in c.points)) for c in curves]


def ablation_rows(curves: list[Curve]) -> list[tuple[str, ...]]:
    """Per task, one row per run: its final validation success (the last point of its curve)
    and the best point along it, so a run stopped too early shows."""
    rows: list[tuple[str, ...]] = []
    for c in curves:
        e, s, n = c.last
        lo, hi = wilson_interval(s, n)
        be, bs, bn = c.best
        rows.append((c.task, c.name, "—" if c.train_seed is None else str(c.train_seed),
                     f"{e:g}", f"{s}/{n} ({100 * s / max(n, 1):.0f}%)",
                     f"[{100 * lo:.0f}%, {100 * hi:.0f}%]",
                     f"{bs}/{bn} at {be:g} epochs"))
    return rows


@dataclass(frozen=True)
class Grid:
    """The runs of one task, backbone and variant that differ in one or two settings (a
    recipe's ``[train] grid``), as a table: a row per value of the first setting, a column
    per value of the second; each cell the final policy's validation success and the sum
    along its curve (training seeds summed)."""

    task: str
    policy: str
    train_variant: str
    keys: tuple[str, ...]  # the one or two settings, rows first
    rows: tuple[str, ...]  # the first setting's values
    columns: tuple[str, ...]  # the second's ("" with one setting)
    cells: dict[tuple[str, str], tuple[int, int, int, int]]  # -> final s, n; curve S, N

    def table(self) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
        corner = " \\ ".join(self.keys)
        header = (corner, *(f"{self.keys[1]}={c}" if c else "validation" for c in self.columns))

        def cell(key: tuple[str, str]) -> str:
            if key not in self.cells:
                return "—"
            s, n, total, trials = self.cells[key]
            return f"{s}/{n} · {total}/{trials}"
        return header, [(f"{self.keys[0]}={r}", *(cell((r, c)) for c in self.columns))
                        for r in self.rows]


def _ordered(values: Iterable[str]) -> tuple[str, ...]:
    """Setting values in their order: numbers by value, the rest as text."""
    def key(v: str) -> tuple[int, float, str]:
        try:
            return (0, float(v), "")
        except ValueError:
            return (1, 0.0, v)
    return tuple(sorted(set(values), key=key))


def grids(curves: list[Curve]) -> list[Grid]:
    """Every (task, backbone, variant) whose two or more runs are named by the same one or two
    settings: the grid of their validation successes."""
    groups: dict[tuple[str, str, str], list[Curve]] = {}
    for c in curves:
        if c.label:
            groups.setdefault((c.task, c.policy, c.train_variant), []).append(c)
    out = []
    for (task, policy, variant), members in groups.items():
        parsed = [dict(c.settings) for c in members]
        keys = tuple(sorted({k for p in parsed for k in p}))
        if len(members) < 2 or len(keys) > 2 or any(tuple(sorted(p)) != keys for p in parsed):
            continue
        cells: dict[tuple[str, str], tuple[int, int, int, int]] = {}
        for c, p in zip(members, parsed):
            at = (p[keys[0]], p[keys[1]] if len(keys) == 2 else "")
            s, n, total, trials = cells.get(at, (0, 0, 0, 0))
            cells[at] = (s + c.last[1], n + c.last[2], total + sum(x[1] for x in c.points),
                         trials + sum(x[2] for x in c.points))
        out.append(Grid(task, policy, variant, keys, _ordered(a for a, _ in cells),
                        _ordered(b for _, b in cells), cells))
    return out


@dataclass(frozen=True)
class Choice:
    """What a grid chose for one backbone and variant over every task it ran on: the cell with
    the most validation successes summed along the curves of every task (ties: the final
    policies' successes, then the order of the values), beside the next best."""

    policy: str
    train_variant: str
    keys: tuple[str, ...]
    tasks: tuple[str, ...]
    ranked: list[tuple[tuple[str, str], tuple[int, int, int, int]]]  # best first

    def row(self) -> tuple[str, ...]:
        def name(at: tuple[str, str]) -> str:
            return ", ".join(f"{k}={v}" for k, v in zip(self.keys, at))

        def score(v: tuple[int, int, int, int]) -> str:
            return f"{v[2]}/{v[3]} · {v[0]}/{v[1]}"
        (best, v), *rest = self.ranked
        runner = f"{name(rest[0][0])}: {score(rest[0][1])}" if rest else "—"
        return (f"{self.policy}/{self.train_variant}", ", ".join(self.tasks), name(best),
                score(v), runner)


CHOICE_HEADER = ("backbone/variant", "tasks", "chosen", "along the curves · final", "next best")


def _summed(cells: Iterable[tuple[int, int, int, int]]) -> tuple[int, int, int, int]:
    s = n = total = trials = 0
    for a, b, c, d in cells:
        s, n, total, trials = s + a, n + b, total + c, trials + d
    return s, n, total, trials


def choices(found: list[Grid]) -> list[Choice]:
    """Per backbone, variant and settings, the grid's choice over the tasks it ran on (only
    the cells every one of those tasks ran)."""
    groups: dict[tuple[str, str, tuple[str, ...]], list[Grid]] = {}
    for g in found:
        groups.setdefault((g.policy, g.train_variant, g.keys), []).append(g)
    out = []
    for (policy, variant, keys), members in groups.items():
        common = set.intersection(*(set(g.cells) for g in members))
        order = [(r, c) for r in _ordered(r for r, _ in common) for c in
                 _ordered(c for _, c in common) if (r, c) in common]
        summed = {at: _summed(g.cells[at] for g in members) for at in order}
        ranked = sorted(summed.items(), key=lambda kv: (-kv[1][2] / max(kv[1][3], 1),
                                                        -kv[1][0] / max(kv[1][1], 1)))
        if ranked:
            out.append(Choice(policy, variant, keys, tuple(sorted(g.task for g in members)),
                              ranked))
    return out


CHOICE_NOTE = ("What each grid chose, over every task it ran on: the settings with the most "
               "validation successes summed along the learning curves (successes/trials along "
               "the curves · of the final policies; ties go to the final policies). A recipe "
               "takes the choice into its [train] options_per_variant under "
               "\"<backbone>/<variant>\" (recipes/protocol.toml); the reported eval scenes "
               "never enter it.")


GRID_NOTE = ("The runs of a recipe's grid of settings on the validation scenes: each cell is "
             "the final policy's successes/trials · the successes/trials summed over every "
             "point of its learning curve (training seeds summed); a setting is chosen here, "
             "never on the reported eval scenes.")


CURVE_NOTE = ("Success on the validation scenes (eval seeds from 5000: every setting is chosen "
              "on these, none on the reported eval scenes) against the epochs the policy had "
              "trained: the final policy and the snapshots kept along each run. A run is named "
              "by the training settings that differ among the runs of its task, backbone and "
              "variant.")
ABLATION_NOTE = ("Each run's last point on the validation scenes beside the other runs of its "
                 "task: what each setting bought. 'best along the curve' says whether the run "
                 "peaked earlier.")


LEGEND_INSIDE = 40  # a run name longer than this puts the legends under the panels
LEGEND_WRAP = 68  # characters a legend line holds under a panel (fontsize 7, 5.2 in wide)


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def beside_reported(task: str, policy: str, variant: str, run: str,
                    reported: set[tuple[str, str, str, str]]) -> bool:
    """Whether the run is not in ``reported`` but another of its task, backbone and variant is
    (the figures of training draw only the runs the tables report where there are such)."""
    key = (task, policy, variant)
    return (*key, run) not in reported and any(k[:3] == key for k in reported)


def plot_learning_curves(curves: list[Curve], path: Path,
                         reported: set[tuple[str, str, str, str]] | None = None) -> bool:
    """One panel per task and backbone: each run's validation success [%] against epochs, with
    the Wilson 95% band; False (nothing written) when there is no curve with two points or
    more. reported: the (task, backbone, variant, run) of the runs rolled out on the held-out
    scenes; where some runs of a task, backbone and variant are and others are not (a grid's
    choice beside its other cells), the others are drawn thin and grey, one legend entry for
    them all, so the runs the tables report stand out."""
    curves = [c for c in curves if len(c.points) >= 2]
    if not curves:
        return False
    import textwrap

    from stages.report.figures import _pyplot, _save

    plt = _pyplot()
    panels = sorted({(c.task, c.policy) for c in curves},
                    key=lambda p: (p[0], p[1] != "flow", p[1]))
    reported = reported or set()

    def aside(c: Curve) -> bool:  # a grid's other cell beside its reported choice
        return beside_reported(c.task, c.policy, c.train_variant, c.label, reported)

    def label(c: Curve) -> str:
        seed = "" if c.train_seed is None else f", seed {c.train_seed}"
        return textwrap.fill(c.name + seed, LEGEND_WRAP)

    shown = [c for c in curves if not aside(c)]
    # long run names (a recipe's runs, named by their settings) go under the panel, wrapped,
    # where they cover no curve and are read whole; the figure grows by their lines
    below = any(len(c.name) > LEGEND_INSIDE for c in shown)
    lines = max(sum(label(c).count("\n") + 1 for c in shown if (c.task, c.policy) == p) + 1
                for p in panels)
    legend_in = 0.15 * lines + 0.3 if below else 0.0
    cols = min(3, len({p for _, p in panels}) if len(panels) > 3 else len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, (3.8 + legend_in) * rows),
                             squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (task, policy) in zip(axes.flat, panels):
        grey = False
        for c in (c for c in curves if (c.task, c.policy) == (task, policy) and aside(c)):
            ax.plot([e for e, _, _ in c.points], [100 * s / max(n, 1) for _, s, n in c.points],
                    color="0.7", linewidth=0.8, zorder=1,
                    label=None if grey else "the grid's other cells")
            grey = True
        for i, c in enumerate(c for c in shown if (c.task, c.policy) == (task, policy)):
            x = [e for e, _, _ in c.points]
            y = [100 * s / max(n, 1) for _, s, n in c.points]
            band = [wilson_interval(s, n) for _, s, n in c.points]
            # runs that score alike lie on one another (several at 0%): each its own marker,
            # drawn smaller than the one before, so every run stays visible where they meet
            (line,) = ax.plot(x, y, marker=MARKERS[i % len(MARKERS)], zorder=2,
                              markersize=max(3.0, 9.0 - 1.5 * i), label=label(c))
            ax.fill_between(x, [100 * lo for lo, _ in band], [100 * hi for _, hi in band],
                            color=line.get_color(), alpha=0.12, linewidth=0)
        ax.set_title(f"{task}, {policy}")
        ax.set_xlabel("epochs of the training demos")
        ax.set_ylabel("validation success [%]")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        if below:
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.16), frameon=False)
        else:
            ax.legend(fontsize=7, loc="best")
    _save(plt, fig, path)
    return True
