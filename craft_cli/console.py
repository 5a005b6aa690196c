"""Terminal output: progress bars and notes on stderr, so stdout's last line stays the artifact path.

Rich is imported when a :class:`StageConsole` is entered, never at ``craft --help``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, Self

from craft_cli.cache.files import KEY_PREFIX_LEN
from craft_cli.cache.store import Outcome

ProgressFn = Callable[[int, int, str], None]


def error_line(message: str) -> None:
    """The one line a failed command prints (stderr)."""
    text = " ".join(str(message).split()) or "failed"
    print(f"error: {text}", file=sys.stderr, flush=True)


PLAIN_EVERY_S = 30.0  # [s] on a stderr that is not a terminal: one progress line this often


class StageConsole:
    """Progress bars for stage runs on stderr; a note line per finished stage.

    Use as a context manager; :meth:`progress` gives the callback a stage calls as
    ``progress(done, total, description)`` (``total`` 0: unknown). A bar appears on the first
    call, so a cache hit shows none. On a stderr that is not a terminal (a batch job's log) the
    bars become plain lines, ``  working  LABEL: DESCRIPTION  DONE/TOTAL``: the first, then at
    most one every ``plain_every_s``, and the last.
    """

    def __init__(self, quiet: bool = False, plain_every_s: float = PLAIN_EVERY_S):
        self.quiet = quiet
        self.plain_every_s = plain_every_s
        self._progress: Any = None
        self._tasks: dict[str, Any] = {}
        self._started: dict[str, float] = {}
        self._plain_at: dict[str, float] = {}  # label -> when its last plain line was printed

    def __enter__(self) -> Self:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.console = Console(stderr=True, highlight=False)
        self._progress = Progress(
            SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TimeElapsedColumn(), TimeRemainingColumn(), console=self.console,
            disable=self.quiet or not self.console.is_terminal, transient=False)
        self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._progress.stop()

    def note(self, message: str) -> None:
        if not self.quiet:
            self.console.print(message, markup=False, highlight=False, soft_wrap=True)

    def progress(self, label: str) -> ProgressFn:
        self._started[label] = time.perf_counter()

        def update(done: int, total: int, description: str = "") -> None:
            text = f"{label}: {description}" if description else label
            if not self.console.is_terminal:
                self._plain(label, text, done, total)
                return
            if label not in self._tasks:
                self._tasks[label] = self._progress.add_task(text, total=total or None)
            self._progress.update(self._tasks[label], completed=done, total=total or None,
                                  description=text)

        return update

    def _plain(self, label: str, text: str, done: int, total: int) -> None:
        now = time.perf_counter()
        last = self._plain_at.get(label)
        final = total > 0 and done >= total
        if last is None or final or now - last >= self.plain_every_s:
            self._plain_at[label] = now
            self.note(f"  working  {text}  {done}/{total or '?'}")

    def finished(self, label: str, outcome: Outcome, tally: str = "") -> None:
        """A step's line: cached, or built and in how long (``tally``: how far the run is,
        e.g. "3 of 12", in parentheses after it)."""
        self._plain_at.pop(label, None)
        task = self._tasks.pop(label, None)
        if task is not None:
            self._progress.remove_task(task)
        where = f"{outcome.stage}/{outcome.key[:KEY_PREFIX_LEN]}"
        if outcome.hit:
            self.note(f"  cached  {label}  [{where}]")
        else:
            wall = time.perf_counter() - self._started.get(label, time.perf_counter())
            self.note(f"  built   {label}  [{where}] in {duration(wall)}"
                      + (f" ({tally})" if tally else ""))


def duration(seconds: float) -> str:
    """``12.3 s``, ``4 min 26 s``, ``2 h 05 min``."""
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes} min {secs:02d} s" if minutes < 60 else f"{minutes // 60} h {minutes % 60:02d} min"


def human_size(n: int) -> str:
    size = float(n)
    for unit in ("B", "KB", "MB", "GB"):
        if size < 1024 or unit == "GB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GB"


def stdout_table(columns: list[str], rows: list[list[str]], title: str | None = None) -> None:
    """A rich table on stdout (width follows the terminal; no wrapping of pipes' output)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(*columns, title=title, box=None, pad_edge=False, header_style="bold")
    for row in rows:
        table.add_row(*row)
    console = Console(highlight=False, soft_wrap=False,
                      width=None if sys.stdout.isatty() else 200)
    console.print(table)
