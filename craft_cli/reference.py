"""The command-line reference (docs/cli.md), generated from the app itself.

    python -m craft_cli.reference > docs/cli.md      (tests/test_cli_reference.py checks it)

Every command and subcommand of ``craft``, in the app's order: its usage, its help, and a table
of its arguments and options (grouped as ``--help`` groups them), each with its type, default
and help, read from the click command Typer builds: what ``craft <command> --help`` shows.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from typing import Any

import typer.main


def _context(command: Any) -> Any:
    return command.context_class(command)  # typer's own click (vendored): by duck typing


def _commands(group: Any, prefix: str) -> Iterator[tuple[str, Any]]:
    ctx = _context(group)
    for name in group.list_commands(ctx):
        command = group.get_command(ctx, name)
        if command is None or command.hidden:
            continue
        path = f"{prefix} {name}"
        if hasattr(command, "list_commands"):  # a group: its subcommands
            yield from _commands(command, path)
        else:
            yield path, command


def _cell(text: object) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _type_name(param: Any) -> str:
    """The value's type as the help names it: the annotation's, Optional unwrapped."""
    annotation = param.type_descriptor.annotation
    args = [a for a in getattr(annotation, "__args__", ()) if a is not type(None)]
    if args:  # X | None, list[X]
        annotation = args[0]
    return getattr(annotation, "__name__", str(annotation)).lower()


def _is_argument(param: Any) -> bool:
    return param.param_type_name == "argument"


def _default(param: Any) -> str:
    value = param.default
    if value is None or getattr(param, "is_flag", False) and value is False:
        return ""
    if isinstance(value, (list, tuple)):
        return ", ".join(map(str, value))
    return f"`{value}`" if value != "" else '`""`'


def _param_row(param: Any) -> str:
    if _is_argument(param):
        names = f"`{(param.metavar or param.name or '').upper()}`"
    else:
        names = ", ".join(f"`{o}`" for o in [*param.opts, *param.secondary_opts])
    kind = "" if getattr(param, "is_flag", False) else _type_name(param)
    help_text = getattr(param, "help", None) or ""
    return f"| {names} | {_cell(kind)} | {_cell(_default(param))} | {_cell(help_text)} |"


def reference() -> str:
    """docs/cli.md, as Markdown."""
    from craft_cli.app import app

    root = typer.main.get_command(app)
    intro = ("Generated from the app by `python -m craft_cli.reference > docs/cli.md` (a test "
             "checks that it is current); `craft <command> --help` shows the same.")
    lines = ["# The `craft` command line", "", intro, ""]
    commands = list(_commands(root, "craft"))
    lines += [f"- [`{path}`](#{path.replace(' ', '-')})" for path, _ in commands] + [""]
    for path, command in commands:
        usage = " ".join(command.collect_usage_pieces(_context(command)))
        lines += [f"## {path}", "", "```", f"{path} {usage}", "```", ""]
        if command.help:
            lines += [command.help.strip(), ""]
        groups: dict[str, list[Any]] = {}
        for param in command.params:
            if param.name == "help":
                continue
            panel = getattr(param, "rich_help_panel", None)
            default_panel = "Arguments" if _is_argument(param) else "Options"
            groups.setdefault(panel or default_panel, []).append(param)
        for panel, params in groups.items():
            lines += [f"**{panel}**", "", "| name | type | default | help |", "|---|---|---|---|",
                      *(_param_row(p) for p in params), ""]
    return "\n".join(lines).rstrip("\n") + "\n"


if __name__ == "__main__":
    sys.stdout.write(reference())
