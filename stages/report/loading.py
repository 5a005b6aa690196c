"""Loading of ``report``'s inputs: eval ``results.json`` files and the training logs they name.

:func:`load_result` reads one eval artifact's ``results.json`` into a :class:`Result` (its
checkpoint found by cache key in the cache the results lie in, :func:`_metrics_file`);
:func:`read_runs` reads each checkpoint's ``metrics.jsonl`` (and the ``reliance.jsonl`` beside
it) once into training series, which :func:`load_curves`, :func:`training_runs` and
:func:`curriculum_runs` arrange for the tables and figures. Malformed inputs raise ``BadInput`` naming the file.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.common.errors import BadInput
from stages.common.metrics import wilson_interval

TRAINING_CURVES = (  # metrics.jsonl key -> plot title
    ("loss", "loss"),
    ("task_loss", "task loss"),
    ("kl", "KL"),
    ("lambda", "λ (VIB weight)"),
)


SCENES_SUFFIX = " scenes)"  # "nominal (train scenes)": a result on another seed stream's scenes


def on_eval_scenes(variant: str) -> bool:
    """Whether a Result's variant is on the held-out eval scenes (not a diagnostic's)."""
    return not variant.endswith(SCENES_SUFFIX)


def direction(low: float, high: float, line: float = 0.0) -> str:
    """What an interval [low, high] says of a claim that the value lies above ``line``."""
    return "holds" if low > line else "does not hold" if high < line else "cannot be told"


@dataclass(frozen=True)
class Result:
    source: Path
    task: str
    variant: str  # the eval variant; "<variant> (train scenes)" for ``craft eval --split train``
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
    split: str = "eval"  # the scenes: eval (held out, reported) | valid (choices) | train
    step: int | None = None  # the training step of the policy rolled out (a snapshot's)
    epochs: float | None = None  # passes over the training samples at ``step``
    train_config: dict[str, Any] | None = None  # every training setting, where given
    # the settings that tell this run apart from the others of its task, backbone and
    # variant among the report's results (``curves.run_labels``; set by the report stage)
    run: str = ""
    run_settings: tuple[tuple[str, str], ...] = ()  # the same as (key, value) pairs
    checkpoint_key: str = ""  # the policy's train artifact key, from the eval's manifest

    @property
    def final(self) -> bool:
        """The run's final policy (not a snapshot kept along it)."""
        return self.step is None or self.step == self.steps

    @property
    def held_out(self) -> bool:
        """Rolled out on the held-out eval scenes: a reported figure, not a diagnostic's."""
        return self.split == "eval" and on_eval_scenes(self.variant)

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    @property
    def label(self) -> str:
        """policy/train variant, and the run's settings where runs differ: what the report's
        bars, curves and tables keep apart (and pool over training seeds)."""
        name = f"{self.policy}/{self.train_variant}"
        return f"{name} ({self.run})" if self.run else name


def named_where_several(results: list[Result]) -> list[Result]:
    """The results with their run's name (``Result.run``) dropped where theirs is the only run
    of its task, backbone and variant among them: a figure's legend then names the run each
    task reports by its variant alone, on every task (a grid's choice carries its settings on
    the grid's tasks and none elsewhere; the tables' captions name them)."""
    import dataclasses

    runs: dict[tuple[str, str, str], set[str]] = {}
    for r in results:
        runs.setdefault((r.task, r.policy, r.train_variant), set()).add(r.run)
    return [dataclasses.replace(r, run="")
            if r.run and len(runs[(r.task, r.policy, r.train_variant)]) == 1 else r
            for r in results]


def load_result(source: Path) -> Result:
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
    split = data.get("split", data.get("seed_stream", "eval"))
    if split != "eval":  # the demos' own scenes or the validation range: never a paper cell
        variant = f"{variant} ({split}{SCENES_SUFFIX}"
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
    return Result(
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
        metrics_path=_metrics_file(path, ckpt),
        steps=ckpt.get("steps") if isinstance(ckpt.get("steps"), int) else None,
        train_seed=ckpt.get("seed") if isinstance(ckpt.get("seed"), int) else None,
        split=split if isinstance(split, str) else "eval",
        step=ckpt.get("step") if isinstance(ckpt.get("step"), int) else None,
        epochs=(float(ckpt["epochs"]) if isinstance(ckpt.get("epochs"), (int, float))
                and not isinstance(ckpt.get("epochs"), bool) else None),
        train_config=_train_config(ckpt),
        checkpoint_key=_checkpoint_key(path.parent),
    )


def _checkpoint_key(artifact: Path) -> str:
    """The key of the train artifact an eval artifact rolled out ("" where its manifest does
    not say: a results file outside the cache)."""
    try:
        manifest = json.loads((artifact / "manifest.json").read_text())
        key = manifest["inputs"]["checkpoint"]["key"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return key if isinstance(key, str) else ""


def _train_config(ckpt: dict[str, Any]) -> dict[str, Any] | None:
    """A checkpoint's training settings, with those of its base (``base.<name>``) that the
    fine-tune's own do not repeat: runs that differ only in their base's pretraining."""
    train = ckpt.get("train")
    if not isinstance(train, dict):
        return None
    base = ckpt.get("base_train")
    if not isinstance(base, dict):
        return train
    return {**train, **{f"base.{k}": v for k, v in base.items() if train.get(k, object()) != v}}


def _metrics_file(results: Path, ckpt: dict[str, Any]) -> Path | None:
    """The training log of the checkpoint a results.json names.

    By key (``{"key", "artifact": "train/<key16>", "metrics"}``): in the cache the eval artifact
    lies in (``<cache>/eval/<key16>/results.json``), so a copied cache reads its own copy; a
    directory there of another key is not used. Older results name ``metrics_path`` absolutely:
    the same place in this cache first (``<cache>/train/<key16>/metrics.jsonl``), then the path.
    A checkpoint outside any cache: ``path`` + ``metrics``.
    """
    metrics = ckpt.get("metrics")
    root = results.absolute().parent.parent.parent
    if isinstance(ckpt.get("artifact"), str) and isinstance(metrics, str):
        artifact = root / ckpt["artifact"]
        try:
            key = json.loads((artifact / "manifest.json").read_text()).get("key")
        except (OSError, ValueError, AttributeError):
            key = None
        if key is not None and key != ckpt.get("key"):
            artifact = root / f"{ckpt['artifact']} (key {str(ckpt.get('key'))[:16]})"
        return artifact / metrics
    if isinstance(ckpt.get("path"), str) and isinstance(metrics, str):
        return Path(ckpt["path"]) / metrics
    legacy = ckpt.get("metrics_path")
    if not isinstance(legacy, str):
        return None
    old = Path(legacy)
    moved = root.joinpath(*old.parts[-3:]) if len(old.parts) >= 3 else old
    return moved if moved.is_file() else old


Series = dict[str, tuple[list[float], list[float]]]  # metric -> (steps, values)
Run = tuple[Result, Series]  # a checkpoint's first result and its training series


def read_runs(results: list[Result]) -> tuple[list[Run], list[str]]:
    """Every distinct checkpoint's training series (``TRAINING_CURVES`` from metrics.jsonl and
    the reliance curves beside it), each file read once, in the results' order; and notes on
    what was missing or unreadable. The report's curve tables and figures all read these."""
    runs: list[Run] = []
    notes: list[str] = []
    seen: set[Path] = set()
    for r in results:
        if r.metrics_path is None or r.metrics_path in seen:
            continue
        seen.add(r.metrics_path)
        reliance = _load_reliance(r.metrics_path.with_name("reliance.jsonl"))
        logged = any(steps for steps, _ in reliance.values())
        if not r.metrics_path.is_file():
            notes.append(f"training metrics of {r.label} not found at `{r.metrics_path}`"
                         + ("; its reliance log read alone" if logged else ""))
            if logged:  # a lean bundle's policy keeps the reliance log, not every step's
                runs.append((r, {**{k: ([], []) for k, _ in TRAINING_CURVES}, **reliance}))
            continue
        series, bad = _read_metrics(r.metrics_path)
        if bad:
            notes.append(f"{bad} unreadable line(s) skipped in `{r.metrics_path}`")
        series.update(reliance)
        runs.append((r, series))
    return runs, notes


def load_curves(runs: list[Run]) -> dict[str, Series]:
    """Training curves per checkpoint label: {label: {metric: (steps, values)}}."""
    curves: dict[str, Series] = {}
    for r, series in runs:
        label = r.label if r.train_seed is None else f"{r.label} seed {r.train_seed}"
        while label in curves:  # two checkpoints of one variant: keep both apart
            label += "'"
        curves[label] = series
    return curves


def _read_metrics(path: Path) -> tuple[Series, int]:
    """The ``TRAINING_CURVES`` series of one metrics.jsonl, and how many lines were unreadable."""
    series: Series = {k: ([], []) for k, _ in TRAINING_CURVES}
    bad = 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            bad += 1  # e.g. a line cut by a crash mid-write
            continue
        if not isinstance(rec, dict) or not is_number(rec.get("step")):
            continue
        for key, _ in TRAINING_CURVES:
            if is_number(rec.get(key)):
                series[key][0].append(float(rec["step"]))
                series[key][1].append(float(rec[key]))
    return series, bad


def training_runs(runs: list[Run]) -> dict[str, dict[str, list[Series]]]:
    """The training curves grouped for the report's training figure: {task: {"policy/train
    variant": [one series per training run (seed)]}}."""
    grouped: dict[str, dict[str, list[Series]]] = {}
    for r, series in sorted(runs, key=lambda x: (x[0].task, x[0].label, str(x[0].train_seed))):
        grouped.setdefault(r.task, {}).setdefault(r.label, []).append(series)
    return grouped


def curriculum_runs(runs: list[Run]) -> dict[tuple[str, str], dict[str, list[tuple]]]:
    """For every (task, policy) with a CRAFT checkpoint: {"craft": [(seed, series)], "base":
    [...]}, each series holding KL, λ and the reliance curves of one training run."""
    grouped: dict[tuple[str, str], dict[str, list[tuple]]] = {}
    for r, series in sorted(runs, key=lambda x: (x[0].task, x[0].policy, str(x[0].train_seed))):
        if r.train_variant in ("craft", "base"):
            grouped.setdefault((r.task, r.policy), {"craft": [], "base": []})[
                r.train_variant].append((r.train_seed, series))
    return {k: v for k, v in grouped.items() if v["craft"]}


CHECKPOINT_COLUMNS = (  # train summary.json key -> column of the checkpoints table
    ("final_task_loss", "task loss"),
    ("valid_task_loss", "valid loss"),
    ("open_loop_error_rad", "open-loop error [rad]"),
    ("hold_error_rad", "hold-still error [rad]"),
    ("reliance_proprio", "reliance: proprio"),
    ("reliance_images", "reliance: images"),
)


def load_checkpoints(results: list[Result]) -> list[tuple[str, ...]]:
    """One row per distinct checkpoint: task, policy/variant (seed), steps and the
    ``CHECKPOINT_COLUMNS`` of the ``summary.json`` beside its metrics.jsonl ("—" if absent)."""
    rows, seen = [], set()
    for r in results:
        if r.metrics_path is None or r.metrics_path in seen:
            continue
        seen.add(r.metrics_path)
        try:
            summary = json.loads(r.metrics_path.with_name("summary.json").read_text())
        except (OSError, ValueError):
            summary = {}
        summary = summary if isinstance(summary, dict) else {}
        label = r.label if r.train_seed is None else f"{r.label} seed {r.train_seed}"
        rows.append((r.task, label, "—" if r.steps is None else str(r.steps),
                     *(f"{summary[k]:.4g}" if is_number(summary.get(k)) else "—"
                       for k, _ in CHECKPOINT_COLUMNS)))
    return rows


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
        if isinstance(rec, dict) and is_number(rec.get("step")):
            for key in RELIANCE_KEYS:
                if is_number(rec.get(key)):
                    series[f"reliance/{key}"][0].append(float(rec["step"]))
                    series[f"reliance/{key}"][1].append(float(rec[key]))
    return series


def is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

