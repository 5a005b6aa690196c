"""The exception hierarchy of craft.

Every error a user can cause is a :class:`BadInput` (the CLI exits 2 with its message on one
line); a stage that breaks for any other reason raises :class:`StageFailed` (exit 1).
Messages name the offending thing and, where there is a finite set, what exists.
"""

from __future__ import annotations

from collections.abc import Iterable


class CraftError(Exception):
    """Base class of every error craft raises on purpose."""

    exit_code = 1


class BadInput(CraftError):
    """Bad user input: an unknown name, a malformed recipe, a missing or truncated file."""

    exit_code = 2


class UnknownName(BadInput):
    """A name (task, variant, policy, key) that does not exist; the message lists what does."""

    def __init__(self, kind: str, name: str, known: Iterable[str]):
        import difflib

        self.kind, self.name, self.known = kind, name, sorted(known)
        close = difflib.get_close_matches(str(name), self.known, n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        super().__init__(f"unknown {kind} {name!r}{hint}; known: {', '.join(self.known)}")


class StageFailed(CraftError):
    """A stage could not produce its artifact."""

    exit_code = 1
