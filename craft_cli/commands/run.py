"""The commands that end a chain: ``craft report`` (eval artifacts -> tables and plots) and
``craft run`` (a whole recipe through the cache, or ``--dry-run``: every stage's key and
hit/miss). Like the stage commands in :mod:`craft_cli.commands.stages`, each prints its
artifact's path as the last line of stdout and imports the heavy modules inside.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from craft_cli import pipeline, plans, recipe_suite
from craft_cli.cache.files import KEY_PREFIX_LEN, busy_seconds
from craft_cli.commands.common import (
    CacheDirOpt,
    JsonOpt,
    Options,
    VerboseOpt,
    VerifyInputsOpt,
    emit,
    flag,
    guard,
    merge_options,
    open_cache,
    options_from,
    resolve_artifact,
    run_stage,
)
from stages.common.errors import BadInput
from stages.report import ReportConfig

if TYPE_CHECKING:
    from craft_cli.estimate import Estimate


@guard
@options_from(ReportConfig, "title", into="settings")
def report(
    ctx: typer.Context,
    results: Annotated[list[str], typer.Argument(metavar="RESULTS...", show_default=False,
                                                 help="Eval artifacts (directories or key prefixes).")],
    settings: dict[str, Any],
    out: Annotated[Path | None, typer.Option(
        show_default=False, help="Also copy the report's files into this directory.")] = None,
    verify_inputs: VerifyInputsOpt = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Write a Markdown report and PNG plots: success per variant with Wilson intervals,
    training curves. Prints the report artifact's path."""
    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    paths = [resolve_artifact(cache, r, "eval", "RESULTS") for r in results]
    outcome = run_stage(opts, "report", settings, {"results": paths}, "report", verify_inputs)
    extra = {}
    if out is not None:
        _export(outcome.path, out)
        extra["exported"] = str(out.absolute())
        print(f"copied the report to {out}", file=sys.stderr)
    emit(opts, outcome, extra)


def step_name(step_id: str) -> str:
    """A step's id as a file name: "train shaft_in_hole flow/base seed 0 run frozen" ->
    "train-shaft_in_hole-flow-base-s0-frozen"; "... @ nominal (valid scenes) at step 1600" ->
    "...--nominal-valid-scenes-at-step-1600"."""
    text = step_id.replace(" @ ", " -- ").replace(" seed ", " s").replace(" run ", " ")
    text = re.sub(r"[()]", "", text.replace("/", "-").replace(" s ", " "))
    return re.sub(r"-{3,}", "--", re.sub(r"\s+", "-", text.strip()))


def link_steps(root: Path, steps: list, outcomes: list) -> Path:
    """``root/<step name>`` -> each step's artifact (absolute), replacing older links; other
    files there are left alone. Returns ``root``."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        for step, outcome in zip(steps, outcomes, strict=True):
            link = root / step_name(step.id)
            if link.is_symlink():
                link.unlink()
            elif link.exists():
                continue  # a person's own file: never replaced
            link.symlink_to(outcome.path.absolute(), target_is_directory=True)
    except OSError as exc:
        raise BadInput(f"--links {root.parent}: cannot link the artifacts there: {exc}") from None
    return root


def _export(artifact: Path, out: Path) -> None:

    try:
        shutil.copytree(artifact, out, dirs_exist_ok=True)
    except OSError as exc:
        raise BadInput(f"--out {out}: cannot copy the report there: {exc}") from None


# --------------------------------------------------------------------------------------------
# craft run


@guard
def run(
    ctx: typer.Context,
    recipe: Annotated[Path, typer.Argument(metavar="RECIPE.toml", show_default=False,
                                           help="A recipe file (see recipes/quickstart.toml).")],
    dry_run: Annotated[bool, flag(
        "--dry-run", help="Show each stage's key and hit/miss (with the reason); run nothing.")] = False,
    out: Annotated[Path | None, typer.Option(
        show_default=False, help="Also copy the report's files into this directory.")] = None,
    links: Annotated[Path, typer.Option(
        help="Name every artifact of the run by its step: DIR/<recipe>/<step> links to it in "
             "the cache (e.g. runs/fit/train-shaft_in_hole-flow-base-s0-frozen).")] = Path("runs"),
    no_links: Annotated[bool, flag("--no-links", help="Make no links.")] = False,
    only: Annotated[list[str] | None, typer.Option(
        "--only", show_default=False, metavar="PATTERN",
        help="Run only the steps this names (a shell glob over step ids, or a part of one: "
             "--only diffusion, --only 'eval *(train scenes)'; repeatable) and the steps they "
             "need upstream; the report only if named. --dry-run shows the selection.")] = None,
    jobs: Annotated[int, typer.Option(
        "--jobs", "-j", min=1, max=256,
        help="Steps built at once, each in a process of its own, a step starting once what "
             "it reads is built (as make -j; runtime only: the same artifacts). Each keeps its "
             "threads and workers: [train] workers = N gives trainings one thread each, "
             "--workers eval=1 one process an evaluation.")] = 1,
    workers: Annotated[list[str] | None, typer.Option(
        "--workers", show_default=False, metavar="[STAGE=]N",
        help="Worker processes of collect and eval in place of the recipe's (runtime only: "
             "the same keys and artifacts): N for both, or STAGE=N (repeatable): --workers "
             "eval=1 rolls the trials out in the step's own process.")] = None,
    verify_inputs: VerifyInputsOpt = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Run the whole chain of a recipe, every stage through the cache.

    collect (per task) -> convert -> train (per policy x variant x seed) -> eval (per checkpoint x
    eval variant) -> report. A second run of the same recipe is all cache hits; changing one
    field re-runs exactly the stages downstream of it. Every artifact is reachable by a name:
    runs/<recipe>/<step> links to it (--links, --no-links). Prints the report's path last.
    """

    opts = merge_options(ctx, cache_dir, json_, verbose)
    loaded = recipe_suite.load(recipe)
    plan = recipe_suite.plan(loaded)
    if workers:
        plan = plans.with_workers(plan, parse_workers(workers))
    planned = len(plan.steps)
    if only:
        plan = plans.select(plan, only)
        if out is not None and plan.final.stage != "report":
            raise BadInput("--out copies the report, and --only leaves the report out: add "
                           "--only report, or drop --out")
    cache = open_cache(opts)
    if dry_run:
        _print_dry_run(opts, plan, pipeline.status(plan, cache), planned)
        return
    from craft_cli.console import StageConsole
    from craft_cli.estimate import estimate

    def left() -> Any:  # what each build may cost; asked only by a run that builds
        return estimate(pipeline.status(plan, cache, why=False))

    with StageConsole() as ui:
        cache.log = ui.note
        outcomes = pipeline.execute(plan, cache, _ConsoleReporter(ui, left),
                                    verify_inputs=verify_inputs, jobs=jobs)
    final = outcomes[-1]
    by_key = {(o.stage, o.key) for o in outcomes}
    visited = [s for s in plan.steps if (s.stage, s.key) in by_key]  # the steps it needed
    steps = [{"id": s.id, "stage": s.stage, "key": o.key, "hit": o.hit, "artifact": str(o.path)}
             for s, o in zip(visited, outcomes)]
    built = sum(not o.hit for o in outcomes)
    skipped = len(plan.steps) - len(outcomes)
    print(f"{len(outcomes)} stages: {built} built, {len(outcomes) - built} cached"
          + (f"; {skipped} not needed (what reads them is cached)" if skipped else ""),
          file=sys.stderr)
    if not no_links:
        named = link_steps(links / loaded.name, visited, outcomes)
        print(f"named them in {named}/ (a link per step)", file=sys.stderr)
    extra: dict[str, Any] = {"steps": steps} if opts.json else {}
    if out is not None:
        _export(final.path, out)
        extra["exported"] = str(out.absolute())
        print(f"copied the report to {out}", file=sys.stderr)
    emit(opts, final, extra or None)


def parse_workers(values: list[str]) -> dict[str, int]:
    """``--workers`` values (``N`` or ``STAGE=N``) -> stage -> N (``"*"`` for a bare N)."""
    out: dict[str, int] = {}
    for value in values:
        stage, _, count = value.rpartition("=")
        try:
            out[stage.strip() or "*"] = int(count)
        except ValueError:
            raise BadInput(f"--workers {value!r}: give N or STAGE=N (e.g. --workers eval=1), "
                           "N a whole number") from None
    return out


class _ConsoleReporter(pipeline.Reporter):
    """The console's lines; a built step's says how far the run is ("(3 of 12)") and, where
    ``left`` (it gives a craft_cli.estimate.Estimate, asked once the run is known to build)
    costed the steps still to build, their CPU time ("~2 h 10 min of CPU left", "+ 4
    uncosted" for those with nothing cached alike). A run with nothing to build asks nothing:
    its cached steps are not looked up for it."""

    def __init__(self, ui: Any, left: Callable[[], Estimate] | None = None):
        self.ui = ui
        self.builds = 0
        self.built = 0
        self._estimate = left
        self.left: dict[str, float] = {}
        self.uncosted: set[str] = set()

    def planned(self, builds: int) -> None:
        self.builds = builds
        if builds and self._estimate is not None:
            estimate = self._estimate()
            self.left, self.uncosted = dict(estimate.per_step), estimate.uncosted

    def progress(self, step: Any) -> Any:
        return self.ui.progress(step.id)

    def done(self, step: Any, outcome: Any) -> None:
        from craft_cli.console import duration

        if not outcome.hit:
            self.built += 1
        self.left.pop(step.id, None)
        self.uncosted.discard(step.id)
        tally = f"{self.built} of {self.builds}" if not outcome.hit and self.builds else ""
        if tally and self.built < self.builds and self.left:
            tally += f", ~{duration(sum(self.left.values()))} of CPU left" + (
                f" + {len(self.uncosted)} uncosted" if self.uncosted else "")
        self.ui.finished(step.id, outcome, tally)


def _parts(statuses: list[Any]) -> dict[str, dict[str, Any]]:
    """A suite's recipes (a step's part; a shared step counts for the first that plans it):
    each one's stages, how many would run, and the stage time of its cached ones per stage."""
    parts: dict[str, dict[str, Any]] = {}
    for s in statuses:
        if not s.step.part:
            continue
        p = parts.setdefault(s.step.part, {"stages": 0, "would_run": 0, "built_wall_s": {}})
        p["stages"] += 1
        p["would_run"] += s.runs
        if s.wall_s is not None:  # a hit, or a record a bundle kept
            p["built_wall_s"][s.step.stage] = p["built_wall_s"].get(s.step.stage, 0.0) + s.wall_s
    return parts


def _estimate_line(left: Any, misses: int) -> str:
    """The dry run's line on what the stages that would run will cost (craft_cli.estimate)."""
    from craft_cli.console import duration

    if not left.per_step:
        return (f"the {misses} that would run: no cached stage is like any of them, so no "
                "estimate of their cost")
    parts = ", ".join(f"{stage} {left.steps[stage]} ~{duration(s)}"
                      for stage, s in left.cpu_s.items())
    apart = "" if not left.unknown else (
        f"; {len(left.uncosted)} with none cached alike, not counted ("
        + ", ".join(f"{stage} {len(ids)}" for stage, ids in left.unknown.items()) + ")")
    return (f"the {misses} that would run: about {duration(left.total_s)} of CPU time at the "
            f"rates of the cached stages like them ({parts}){apart}; an estimate, not a "
            "measurement (craft_cli/estimate.py)")


def _print_dry_run(opts: Options, plan: Any, statuses: list[Any], planned: int) -> None:
    from craft_cli.console import duration, stdout_table
    from craft_cli.estimate import estimate

    final = statuses[-1]
    left = estimate(statuses)
    built: dict[str, list[float]] = {}  # stage -> the build times of its cached steps
    for s in statuses:
        if s.wall_s is not None:
            built.setdefault(s.step.stage, []).append(s.wall_s)
    total = sum(sum(v) for v in built.values())
    busy = busy_seconds(s.span for s in statuses if s.span is not None)
    if opts.json:
        typer.echo(json.dumps({"dry_run": True, "recipe": plan.recipe.source,
                               "skipped": list(getattr(plan, "skipped", [])),
                               "steps": [{"id": s.step.id, "stage": s.step.stage, "key": s.step.key,
                                          "hit": s.hit, "runs": s.runs, "reason": s.reason,
                                          "artifact": str(s.path),
                                          "wall_s": s.wall_s, "cpu_s": s.cpu_s,
                                          "span": list(s.span) if s.span else None,
                                          "estimate_s": left.per_step.get(s.step.id),
                                          **({"part": s.step.part} if s.step.part else {})}
                                         for s in statuses],
                               "built_wall_s": {stage: sum(v) for stage, v in built.items()},
                               "built_busy_s": busy, "planned": planned,
                               "parts": _parts(statuses), "estimate": left.as_json(),
                               "artifact": str(final.path)}))
        return
    rows = [[s.step.stage, s.step.id, s.step.key[:KEY_PREFIX_LEN],
             "hit" if s.hit else "miss" if s.runs else "skip",
             duration(s.wall_s) if s.wall_s is not None else "", s.reason] for s in statuses]
    stdout_table(["stage", "step", "key", "status", "built in", "reason"], rows)
    for skipped in getattr(plan, "skipped", []):
        typer.echo(f"skipped: {skipped}")
    misses = sum(s.runs for s in statuses)
    for part, p in _parts(statuses).items():
        cost = ", ".join(f"{stage} {duration(t)}" for stage, t in p["built_wall_s"].items())
        typer.echo(f"  {part}: {p['stages']} stages, {p['would_run']} would run"
                   + (f"; the cached ones took {duration(sum(p['built_wall_s'].values()))} "
                      f"({cost})" if cost else ""))
    if planned != len(statuses):
        typer.echo(f"--only: {len(statuses)} of the recipe's {planned} stages (with what they "
                   f"need upstream)")
    typer.echo(f"{misses} of {len(statuses)} stages would run")
    if built:
        parts = ", ".join(f"{stage} {len(v)} in {duration(sum(v))}" for stage, v in built.items())
        cpu = [s.cpu_s for s in statuses if s.wall_s is not None and s.cpu_s is not None]
        count = sum(len(v) for v in built.values())
        cpu_note = "" if not cpu else f"; {duration(sum(cpu))} of CPU time" + (
            f" ({len(cpu)} of them recorded it)" if len(cpu) < count else "")
        typer.echo(f"the cached ones took {duration(total)} of stage time (summed: {parts}) "
                   f"and {duration(busy)} of wall time (their builds' intervals merged)"
                   f"{cpu_note}")
    if misses:
        typer.echo(_estimate_line(left, misses))
    typer.echo(str(final.path))
