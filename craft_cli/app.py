"""The ``craft`` command line (docs/cli.md, generated from it by ``craft_cli.reference``, is its contract).

Each stage command builds its stage's config, runs it through the cache and prints the artifact
path as the last line of stdout (``--json``: the stage's summary.json plus ``"artifact"``).
Exit codes: 0 ok, 1 stage failure, 2 bad input. Everything heavy (torch, mujoco, the stage
modules, rich) is imported inside the command functions, so ``craft --help`` stays fast.

This module holds the Typer app, its root options and the registration of the commands; the
commands live in :mod:`craft_cli.commands.stages` (collect ... eval),
:mod:`craft_cli.commands.run` (report, run),
:mod:`craft_cli.commands.utility` (cache ls/verify/gc, tasks) and
:mod:`craft_cli.commands.export` (export lerobot), the helpers they share in
:mod:`craft_cli.commands.common`.
"""

from __future__ import annotations

import os
import sys
from typing import Annotated

import typer

from craft_cli import __version__
from craft_cli.commands.common import CacheDirOpt, JsonOpt, Options, VerboseOpt, flag
from craft_cli.commands.export import export_lerobot, export_policy
from craft_cli.commands.run import report, run
from craft_cli.commands.stages import collect, convert, evaluate, pretrain, train
from craft_cli.commands.utility import (
    cache_gc,
    cache_ls,
    cache_pack,
    cache_unpack,
    cache_verify,
    score,
    tasks,
    view,
)
from stages.common.errors import CraftError

app = typer.Typer(
    name="craft",
    help="CRAFT in simulation: collect teleop demos, convert, train force-aware VLA policies, "
         "evaluate and report, every stage cached by content.\n\n"
         "Quick start: craft run recipes/quickstart.toml",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)
cache_app = typer.Typer(help="Inspect and maintain the stage cache (ls, verify, gc, pack, unpack).",
                        no_args_is_help=True, rich_markup_mode="markdown")
app.add_typer(cache_app, name="cache")
export_app = typer.Typer(help="Write a dataset in another project's format (lerobot), or copy a "
                         "policy out of the cache (policy).",
                         no_args_is_help=True, rich_markup_mode="markdown")
app.add_typer(export_app, name="export")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"craft {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    cache_dir: CacheDirOpt = None,
    json_: JsonOpt = False,
    verbose: VerboseOpt = False,
    version: Annotated[bool, flag("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    ctx.obj = Options(cache_dir, json_, verbose)


# --------------------------------------------------------------------------------------------
# registration; the order here is the order of `craft --help`

# stage commands (craft_cli.commands.stages, craft_cli.commands.run)
app.command()(collect)
app.command()(convert)
app.command()(train)
app.command()(pretrain)
app.command("eval")(evaluate)
app.command()(report)
app.command()(run)

# utility commands (craft_cli.commands.utility)
cache_app.command("ls")(cache_ls)
cache_app.command("verify")(cache_verify)
cache_app.command("gc")(cache_gc)
cache_app.command("pack")(cache_pack)
cache_app.command("unpack")(cache_unpack)
app.command()(tasks)
app.command()(score)
app.command()(view)
export_app.command("lerobot")(export_lerobot)
export_app.command("policy")(export_policy)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point (``craft``).

    A usage error (an unknown option, a value of the wrong type) is one ``error: ...`` line on
    stderr and exit 2, like every other bad input; with ``-v`` the command's help comes first.
    """
    # Offscreen rendering on headless machines (EGL); set before anything imports mujoco.
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the language model ships in a package
    # torch's OpenMP threads spin while waiting; on a shared 2-core machine that costs 5-50x
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = sys.argv[1:] if argv is None else list(argv)
    command = typer.main.get_command(app)
    try:
        code = command.main(args=args, prog_name="craft", standalone_mode=False)
    except typer.Abort:
        sys.exit(1)
    except typer.TyperException as exc:  # typer's (vendored click's) usage errors
        ctx = getattr(exc, "ctx", None)
        code = int(getattr(exc, "exit_code", 2))
        if type(exc).__name__ == "NoArgsIsHelpError":  # `craft`, `craft cache`: the help
            _help(ctx)
            sys.exit(code)
        from craft_cli.console import error_line

        if _verbose(args):
            _help(ctx)
        where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        error_line(" ".join(f"{exc.format_message()}{where}".split()))
        sys.exit(code)
    except CraftError as exc:  # raised outside a command (should not happen): same contract
        from craft_cli.console import error_line

        error_line(str(exc))
        sys.exit(exc.exit_code)
    sys.exit(code if isinstance(code, int) else 0)


def _help(ctx) -> None:
    text = ctx.get_help() if ctx is not None else ""  # rich help prints itself, returns ""
    if text:
        typer.echo(text)


def _verbose(args: list[str]) -> bool:
    head = args[: args.index("--")] if "--" in args else args
    return "-v" in head or "--verbose" in head


if __name__ == "__main__":
    main()
