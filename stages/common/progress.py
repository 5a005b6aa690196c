"""Progress reporting without a UI dependency: stages call ``progress(done, total, description)``."""

from __future__ import annotations

from collections.abc import Callable

ProgressFn = Callable[[int, int, str], None]


def no_progress(done: int, total: int, description: str) -> None:
    """The default progress callback: ignore."""
