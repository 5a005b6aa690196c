"""Does vision come back? Each CRAFT run's image reliance at the end of training against base's.

The paper's curriculum compresses the vision-language feature early (λ large) and lets vision
return as λ decays; a CRAFT policy that ends up ignoring the images it was meant to reintegrate
shows as an image reliance far below that of the base policy trained on the same task,
backbone and seed. :func:`reintegration` pairs them (the same seed's base run, else the mean of
that task and backbone's base runs) from the ``summary.json`` and ``config.json`` beside each
checkpoint's metrics, with the λ(0) and T_decay the run used, and :func:`verdict` says in one
sentence how many runs reached half of base's reliance.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.report.loading import Result, is_number

THRESHOLD = 0.5  # a CRAFT run "reintegrates vision" at >= this share of base's image reliance


@dataclass(frozen=True)
class Reintegration:
    task: str
    policy: str
    seed: int | None
    lambda_init: float | None  # λ(0) as used (calibrated or set)
    t_decay: float | None  # T_decay [steps]
    steps: int | None
    craft: float  # image reliance at the end of training
    base: float | None  # the matching base run's (None: no base run of that task and backbone)

    @property
    def ratio(self) -> float | None:
        return None if self.base is None or self.base <= 0 else self.craft / self.base

    @property
    def reintegrated(self) -> bool | None:
        return None if self.ratio is None else self.ratio >= THRESHOLD

    def row(self) -> tuple[str, ...]:
        def num(x: float | None, fmt: str = ".3g") -> str:
            return "—" if x is None else format(x, fmt)

        verdict = {None: "—", True: "yes", False: "no"}[self.reintegrated]
        return (self.task, self.policy, "—" if self.seed is None else str(self.seed),
                num(self.lambda_init), num(self.t_decay, ".0f"), num(self.craft), num(self.base),
                "—" if self.ratio is None else f"{100 * self.ratio:.0f}%", verdict)


HEADER = ("task", "backbone", "seed", "λ(0)", "T_decay [steps]", "image reliance: CRAFT",
          "base", "CRAFT / base", f"≥ {100 * THRESHOLD:.0f}%")


def _read(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _run(r: Result) -> dict[str, Any] | None:
    """The checkpoint's end-of-training figures, or None where its files are missing."""
    if r.metrics_path is None:
        return None
    summary = _read(r.metrics_path.with_name("summary.json"))
    if not is_number(summary.get("reliance_images")):
        return None
    train = _read(r.metrics_path.with_name("config.json")).get("train", {})
    train = train if isinstance(train, dict) else {}
    return {"images": float(summary["reliance_images"]),
            "lambda_init": summary.get("lambda_init") if is_number(summary.get("lambda_init"))
            else None,
            "t_decay": train.get("t_decay") if is_number(train.get("t_decay")) else None,
            "steps": train.get("steps") if isinstance(train.get("steps"), int) else None}


def reintegration(results: list[Result]) -> list[Reintegration]:
    """One entry per distinct CRAFT checkpoint among ``results``, sorted by task, backbone
    and seed."""
    runs: dict[tuple[str, str, str, int | None], dict[str, Any]] = {}
    for r in results:
        if r.train_variant not in ("craft", "base") or r.metrics_path is None:
            continue
        key = (r.train_variant, r.task, r.policy, r.train_seed)
        if key not in runs and (run := _run(r)) is not None:
            runs[key] = run
    out = []
    for (variant, task, policy, seed), run in runs.items():
        if variant != "craft":
            continue
        base = runs.get(("base", task, policy, seed))
        if base is not None:
            base_images = base["images"]
        else:
            others = [v["images"] for (bv, bt, bp, _), v in runs.items()
                      if (bv, bt, bp) == ("base", task, policy)]
            base_images = sum(others) / len(others) if others else None
        out.append(Reintegration(task, policy, seed, run["lambda_init"], run["t_decay"],
                                 run["steps"], run["images"], base_images))
    return sorted(out, key=lambda x: (x.task, x.policy, -1 if x.seed is None else x.seed))


def verdict(entries: list[Reintegration]) -> str:
    """One sentence: how many CRAFT runs reintegrated vision, and with which λ(0) / T_decay the
    others were tried."""
    judged = [e for e in entries if e.reintegrated is not None]
    if not judged:
        return "No CRAFT run has a base run to compare its image reliance with."
    ok = [e for e in judged if e.reintegrated]
    text = (f"{len(ok)} of {len(judged)} CRAFT runs end training with an image reliance of at "
            f"least {100 * THRESHOLD:.0f}% of the matching base run's.")
    failed = [e for e in judged if not e.reintegrated]
    if failed:
        lams = sorted({e.lambda_init for e in failed if e.lambda_init is not None})
        decays = sorted({e.t_decay for e in failed if e.t_decay is not None})
        steps = sorted({e.steps for e in failed if e.steps is not None})
        tried = []
        if lams:
            tried.append("λ(0) " + (f"{lams[0]:.3g}" if len(lams) == 1
                                    else f"{lams[0]:.3g}–{lams[-1]:.3g}"))
        if decays:
            tried.append("T_decay " + ", ".join(f"{d:.0f}" for d in decays) + " steps")
        if steps:
            tried.append("of " + ", ".join(map(str, steps)) + " steps")
        how = f" (tried with {', '.join(tried)})" if tried else ""
        text += (f" In the other {len(failed)} the curriculum did not reintegrate vision"
                 f"{how}.")
    return text
