"""Force first, vision later: the paper's reading of its reliance curves, measured.

The paper says its curriculum makes the policy "learn to use force first and vision later".
Each training run logs its modality reliance along training (``reliance.jsonl``: how far the
actions move when the proprioception, torque for CRAFT, or the images are swapped for another
sample's). Each CRAFT run is paired with the base run of the same task, backbone and training
seed (:func:`pairs`), and two figures are read from the pair:

- **force first**: over the steps up to the CRAFT run's T_decay (while λ is large), the share
  of its reliance that is the proprioception's, proprio / (proprio + images) averaged over
  those points, minus base's share over the same steps: above 0, CRAFT leans on force more
  than base does while vision is compressed (where the reliance is first logged after
  T_decay, the window ends at that first point, the earliest there is: the pair's "early
  window" says where);
- **vision later**: at the last logged point, CRAFT's image reliance over base's (vision
  came back where it is at least ``THRESHOLD`` of base's, as :mod:`.reintegration` says).

Over the pairs, the mean of each with a 95% bootstrap interval over the pairs
(:func:`readings`): force first holds where the interval lies above 0 and does not where it
lies below; vision later holds where it lies above ``THRESHOLD`` and does not where it lies
below; otherwise neither can be told, and the claim holds where both hold. Only runs rolled out
on the reported eval scenes are read (a grid's runs on validation scenes are choices).
"""

from __future__ import annotations

from dataclasses import dataclass

from stages.report.loading import Result, Run, Series, direction, is_number
from stages.report.reintegration import THRESHOLD

BOOTSTRAP = 2000  # resamples of the pairs
BOOTSTRAP_SEED = 0  # the same report from the same results


@dataclass(frozen=True)
class Pair:
    task: str
    policy: str
    seed: int | None
    window: float  # [steps] the early window's end: the CRAFT run's T_decay
    share_craft: float  # proprio / (proprio + images), mean over the early window
    share_base: float
    images_end: float  # image reliance at the last logged point
    images_end_base: float

    @property
    def force_first(self) -> float:
        return self.share_craft - self.share_base

    @property
    def vision_later(self) -> float:
        return self.images_end / self.images_end_base if self.images_end_base > 0 else 0.0

    def row(self) -> tuple[str, ...]:
        return (self.task, self.policy, "—" if self.seed is None else str(self.seed),
                f"{self.window:.0f}", f"{100 * self.share_craft:.0f}%",
                f"{100 * self.share_base:.0f}%", f"{100 * self.force_first:+.0f} pts",
                f"{100 * self.vision_later:.0f}%")


HEADER = ("task", "backbone", "seed", "early window [steps]", "proprio share early: CRAFT",
          "base", "CRAFT − base", "image reliance at the end: CRAFT / base")


@dataclass(frozen=True)
class Reading:
    name: str  # "force first" | "vision later" | "force first, vision later"
    estimate: float | None
    low: float | None
    high: float | None
    reading: str  # holds | does not hold | cannot be told

    def row(self) -> tuple[str, ...]:
        if self.estimate is None or self.low is None or self.high is None:
            return self.name, "—", "—", self.reading
        if self.name == "force first":
            return (self.name, f"{100 * self.estimate:+.1f} pts",
                    f"[{100 * self.low:+.1f}, {100 * self.high:+.1f}]", self.reading)
        return (self.name, f"{100 * self.estimate:.0f}% of base's",
                f"[{100 * self.low:.0f}%, {100 * self.high:.0f}%]", self.reading)


READING_HEADER = ("claim", "mean over the pairs", "95% bootstrap interval", "reading")


def _window_end(r: Result, series: Series) -> float:
    """The early window: the run's T_decay [steps] as its results record it (else a third of
    its logged steps)."""
    t_decay = (r.train_config or {}).get("t_decay")
    if isinstance(t_decay, (int, float)) and is_number(t_decay) and t_decay > 0:
        return float(t_decay)
    steps = series.get("reliance/proprio", ([], []))[0]
    return max(steps) / 3 if steps else 0.0


def _share(series: Series, until: float) -> float | None:
    steps, proprio = series.get("reliance/proprio", ([], []))
    _, images = series.get("reliance/images", ([], []))
    shares = [p / (p + i) for s, p, i in zip(steps, proprio, images) if s <= until and p + i > 0]
    return sum(shares) / len(shares) if shares else None


def _last_images(series: Series) -> float | None:
    values = series.get("reliance/images", ([], []))[1]
    return float(values[-1]) if values else None


def pairs(runs: list[Run]) -> list[Pair]:
    """Each CRAFT run rolled out on eval scenes, against base's of its task, backbone and
    seed; sorted by task, backbone and seed."""
    reported = [(r, s) for r, s in runs if r.split == "eval"]
    base = {(r.task, r.policy, r.train_seed): s for r, s in reported
            if r.train_variant == "base" and not r.run}
    out = []
    seen: set[tuple[str, str, int | None, str]] = set()
    for r, series in reported:
        key = (r.task, r.policy, r.train_seed)
        if r.train_variant != "craft" or key not in base or (*key, r.run) in seen:
            continue
        seen.add((*key, r.run))
        logged = series.get("reliance/proprio", ([], []))[0]
        until = max(_window_end(r, series), min(logged, default=0.0))
        share, share_b = _share(series, until), _share(base[key], until)
        end, end_b = _last_images(series), _last_images(base[key])
        if share is None or share_b is None or end is None or end_b is None:
            continue
        out.append(Pair(r.task, r.policy, r.train_seed, until, share, share_b, end, end_b))
    return sorted(out, key=lambda p: (p.task, p.policy, -1 if p.seed is None else p.seed))


def _interval(values: list[float]) -> tuple[float, float, float]:
    import numpy as np  # the report's arithmetic; the CLI imports this module without it

    x = np.asarray(values, float)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = x[rng.integers(0, len(x), size=(BOOTSTRAP, len(x)))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(x.mean()), float(low), float(high)


def readings(found: list[Pair]) -> list[Reading]:
    """Force first, vision later, and the claim: each with its interval over the pairs."""
    if not found:
        return [Reading(name, None, None, None, "cannot be told (no CRAFT run paired with a "
                        "base run of its seed)") for name in
                ("force first", "vision later", "force first, vision later")]
    first = _interval([p.force_first for p in found])
    later = _interval([p.vision_later for p in found])
    a = Reading("force first", *first, direction(first[1], first[2]))
    b = Reading("vision later", *later, direction(later[1], later[2], THRESHOLD))
    both = ("holds" if a.reading == b.reading == "holds" else
            "does not hold" if "does not hold" in (a.reading, b.reading) else "cannot be told")
    return [a, b, Reading("force first, vision later", None, None, None, both)]


NOTE = ("The paper's \"force first, vision later\", read from the reliance curves: each CRAFT "
        "run beside the base run of its task, backbone and seed. Force first: the share of the "
        "reliance that is the proprioception's (torque for CRAFT), proprio / (proprio + "
        "images), over the steps up to T_decay (or the first logged point, where that comes "
        "later), CRAFT's minus base's (holds above 0). Vision "
        f"later: CRAFT's image reliance at the end over base's (holds above {THRESHOLD:.0%}). "
        f"Intervals: {BOOTSTRAP} bootstrap resamples of the pairs; the claim holds where both "
        "do. Runs on the reported eval scenes only.")


PAIRS_NOTE = ("Each pair's two figures: the proprioception's share of the reliance over the "
              "early window (up to the CRAFT run's T_decay, or its first logged point where that "
              "comes later: the window's end is given), and the image reliance at the end "
              "of training over base's.")


def section(runs: list[Run]) -> tuple[list[Pair], list[Reading]]:
    found = pairs(runs)
    return found, readings(found)

