"""What the ``craft`` commands share: the common options, error handling and stage helpers.

:func:`guard` turns a CraftError into one ``error: ...`` line and its exit code (0 ok, 1 stage
failure, 2 bad input); :func:`run_stage` builds a stage's config and runs it through the cache;
:func:`emit` prints the summary (or JSON) and the artifact path as the last line;
:func:`options_from` makes a command's options from a stage config's settings. Nothing heavy
is imported here (rich, the stages' machinery: inside the functions).
"""

from __future__ import annotations

import functools
import inspect
import json
import logging
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from craft_cli import plans
from craft_cli.cache.artifacts import (  # noqa: F401  (resolve_artifact: the commands')
    DEFAULT_CACHE_DIR,
    resolve_artifact,
)
from craft_cli.cache.resume import work_note
from craft_cli.cache.store import Cache, Outcome
from stages.common.errors import BadInput, CraftError, UnknownName
from stages.common.settings import SETTING, default, fields_of, spec_of

# --------------------------------------------------------------------------------------------
# common options


def flag(*decls: str, **kwargs: Any) -> Any:
    """``typer.Option`` for a boolean flag: no ``<bool>`` placeholder in the help."""
    return typer.Option(*decls, metavar="", **kwargs)


RestartOpt = Annotated[bool, flag(
    "--restart", help="Discard the partial work an interrupted run of the same command left "
                      "(it resumes from it by default). Not in the cache key.")]
CacheDirOpt = Annotated[Path | None, typer.Option(
    "--cache-dir", envvar="CRAFT_CACHE_DIR", show_default=False,
    help="Stage cache directory (default: .craft/ in the working dir).")]
JsonOpt = Annotated[bool, flag("--json", help="Print one machine-readable JSON object.")]
VerboseOpt = Annotated[bool, flag("-v", "--verbose", help="More output; tracebacks on errors.")]
VerifyInputsOpt = Annotated[bool, flag(
    "--verify-inputs", help="Re-hash every file of the input artifacts before a stage reads "
    "them (sizes, added files and files touched since they were cached are always checked).")]


@dataclass
class Options:
    cache_dir: Path | None = None
    json: bool = False
    verbose: bool = False

    @property
    def cache_root(self) -> Path:
        return self.cache_dir if self.cache_dir is not None else Path(DEFAULT_CACHE_DIR)


def merge_options(ctx: typer.Context, cache_dir: Path | None, json_: bool, verbose: bool) -> Options:
    """Merge a command's common options with those given before the command (``craft -v run``)."""
    root = ctx.find_root()
    base = root.obj if isinstance(root.obj, Options) else Options()
    merged = Options(cache_dir if cache_dir is not None else base.cache_dir,
                     json_ or base.json, verbose or base.verbose)
    root.obj = merged
    if merged.verbose:

        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    return merged


F = TypeVar("F", bound=Callable[..., Any])


def _panel(cls: type, name: str) -> str | None:
    """The help group of the field ``name``: the ``PANEL`` of the class that declares it."""
    owner = next((c for c in cls.__mro__ if name in vars(c).get("__annotations__", {})), cls)
    return vars(owner).get("PANEL")


def options_from(cls: type, *names: str, into: str) -> Callable[[F], F]:
    """Give a Typer command one ``--option`` per field ``names`` of the settings dataclass
    ``cls`` (every setting of it when none are named): the field's type, default and help, its
    bounds in the help (the config checks them); grouped in ``--help`` under the ``PANEL`` of
    the config class that declares the field (e.g. "Optimisation", stages.policy.config). The
    command gets the values as one dict parameter ``into`` (field name -> value)."""
    fields = fields_of(cls)
    names = names or tuple(n for n, (f, _) in fields.items() if SETTING in f.metadata)
    prefix = f"{into}__"

    def decorate(fn: F) -> F:
        signature = inspect.signature(fn, eval_str=True)
        params = [p for p in signature.parameters.values() if p.name != into]
        added = []
        for name in names:
            f, hint = fields[name]
            spec = spec_of(f)
            flag = "--" + (spec.name or name).replace("_", "-")
            if hint is bool:
                flag += f"/--no-{flag[2:]}"
            words = [spec.help.rstrip(".") + (f" [{spec.unit}]" if spec.unit else "")]
            if spec.bounds():
                words.append(f"({spec.bounds()})")
            if isinstance(spec.choices, tuple):
                words.append(f"(one of: {', '.join(map(str, spec.choices))})")
            option = typer.Option(flag, *spec.aliases, help=" ".join(words) + ".",
                                  show_default=default(cls, name) is not None,
                                  metavar="" if hint is bool else None,  # a flag: no <bool>
                                  rich_help_panel=_panel(cls, name))
            added.append(inspect.Parameter(prefix + name, inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                           default=default(cls, name),
                                           annotation=Annotated[hint, option]))
        at = next((i for i, p in enumerate(params) if p.default is not p.empty), len(params))
        params = params[:at] + added + params[at:]

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            values = {k[len(prefix):]: kwargs.pop(k) for k in list(kwargs) if k.startswith(prefix)}
            return fn(*args, **{into: values}, **kwargs)

        wrapper.__signature__ = signature.replace(parameters=params)  # type: ignore[attr-defined]
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper  # type: ignore[return-value]

    return decorate


def guard(fn: F) -> F:
    """Turn a CraftError into one ``error: ...`` line on stderr and its exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from craft_cli.console import error_line

        ctx = kwargs.get("ctx")
        try:
            return fn(*args, **kwargs)
        except CraftError as exc:
            if _verbose(ctx, kwargs):

                traceback.print_exc(file=sys.stderr)
            error_line(str(exc))
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            error_line("interrupted (partial work stays in the cache's .work/ and resumes)")
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except Exception as exc:
            if type(exc).__module__.startswith(("click", "typer")):
                raise
            if _verbose(ctx, kwargs):

                traceback.print_exc(file=sys.stderr)
                error_line(f"internal error: {type(exc).__name__}: {exc}")
            else:
                error_line(f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)")
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]


def _verbose(ctx: Any, kwargs: dict[str, Any]) -> bool:
    if kwargs.get("verbose"):
        return True
    root = ctx.find_root() if ctx is not None else None
    return bool(root is not None and isinstance(root.obj, Options) and root.obj.verbose)


# --------------------------------------------------------------------------------------------
# helpers shared by the stage commands


def open_cache(opts: Options) -> Cache:
    """The cache of ``--cache-dir``; BadInput (before any work) when that path is a file."""
    if opts.cache_root.exists() and not opts.cache_root.is_dir():
        raise BadInput(f"--cache-dir {opts.cache_root}: is a file, not a directory")
    return Cache(opts.cache_root)




def run_stage(opts: Options, stage: str, values: dict[str, Any], inputs: dict[str, Any],
               label: str, verify_inputs: bool = False, restart: bool = False,
               **runtime: Any) -> Outcome:
    """Build the config of ``stage`` from ``values`` and run it through the cache
    (``verify_inputs``: re-hash the inputs first, :meth:`craft_cli.cache.store.Cache.run`): a
    run that finds its key's partial work resumes from it and says so (``restart``: discards
    it first)."""
    from craft_cli.console import StageConsole

    impl = plans.load_stage(stage)
    config = plans.make_config(impl, values)
    cache = open_cache(opts)
    with StageConsole() as ui:
        cache.log = ui.note
        outcome = cache.run(stage, impl.run, config, inputs, progress=ui.progress(label),
                            schema_version=impl.schema_version, verify_inputs=verify_inputs,
                            live_logs=impl.logs(runtime), resumes=impl.resumes,
                            restart=restart, reuse=impl.reuse,
                            work_note=functools.partial(work_note, impl, config=config),
                            **runtime)
        ui.finished(label, outcome)
    return outcome


def emit(opts: Options, outcome: Outcome, extra: dict[str, Any] | None = None) -> None:
    """The stage command's stdout: summary (or JSON), then the artifact path as the last line."""
    summary = outcome.summary
    if opts.json:
        typer.echo(json.dumps({**summary, **(extra or {}), "artifact": str(outcome.path)},
                              default=str))
        return
    for key, value in summary.items():
        if isinstance(value, (str, int, float, bool)) or value is None:
            text = f"{value:.4g}" if isinstance(value, float) else str(value)
            if isinstance(value, str) and value and (outcome.path / value).is_file():
                text = str(outcome.path / value)  # summaries name files relative to the artifact
            typer.echo(f"{key}: {text}")
    typer.echo(str(outcome.path))


def registry_task(name: str) -> Any:
    """The registry's task ``name`` (UnknownName lists those that exist)."""

    registry = plans.load_tasks()
    if name not in registry:
        raise UnknownName("task", name, registry)
    return registry[name]


def check_task_variant(task: Any, variant: str) -> None:
    known = tuple(getattr(task, "variants", ()) or ())
    if known and variant not in known:
        raise BadInput(f"unknown variant {variant!r} of task {getattr(task, 'name', '?')}; "
                       f"known: {', '.join(known)}")
