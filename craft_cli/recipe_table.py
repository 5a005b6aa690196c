"""Validation of one TOML table against a schema: every error names the source, table and key.

A schema maps each allowed key to ``(type, minimum or None)``; the types are the keys of
``TYPES``. :mod:`craft_cli.recipe` holds the recipe's schema and builds its specs from
validated tables.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Mapping
from typing import Any

from stages.common.errors import BadInput

# --------------------------------------------------------------------------------------------
# value types: (description for messages, check)


# TOML's names for the Python types tomllib returns (bool before int: a bool is an int)
_TOML_NAMES = ((bool, "boolean"), (int, "integer"), (float, "float"), (str, "string"),
               (list, "array"), (dict, "table"))


def _toml_type(value: Any) -> str:
    return next((name for kind, name in _TOML_NAMES if isinstance(value, kind)),
                type(value).__name__)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


TYPES: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "int": ("an integer", _is_int),
    "number": ("a number", lambda v: _is_int(v) or isinstance(v, float)),
    "str": ("a string", lambda v: isinstance(v, str)),
    "strs": ("an array of strings", lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v)),
    "ints": ("an array of integers", lambda v: isinstance(v, list) and all(_is_int(x) for x in v)),
    "table": ("a table", lambda v: isinstance(v, dict)),
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "table_ints": ("a table of integer arrays (variant = [seeds])",
                   lambda v: isinstance(v, dict) and all(
                       isinstance(x, list) and all(_is_int(i) for i in x) for x in v.values())),
    "table_strs": ("a table of string arrays (eval variant = [policies])",
                   lambda v: isinstance(v, dict) and all(
                       isinstance(x, list) and all(isinstance(i, str) for i in x)
                       for x in v.values())),
}

# table -> key -> (type, minimum or None); "" is the top level.
class Table:
    """One validated TOML table; every error names the recipe, the table and the key."""

    def __init__(self, source: str, name: str, data: Mapping[str, Any],
                 schema: Mapping[str, tuple[str, float | None]]):
        self.source, self.name, self.data = source, name, data
        for key in data:
            if key not in schema:
                self._unknown(key, sorted(schema))
        for key, value in data.items():
            kind, minimum = schema[key]
            label, ok = TYPES[kind]
            if not ok(value):
                got = _toml_type(value)
                if isinstance(value, list) and got == "array":
                    got = "an array of " + ", ".join(sorted({_toml_type(x) for x in value}) or ["nothing"])
                else:
                    got = f"{got} {value!r}" if not isinstance(value, dict) else got
                raise self.error(f"{self.where(key)} must be {label}, got {got}")
            if kind in ("table_ints", "table_strs"):
                for sub, items in value.items():
                    if not items:
                        raise self.error(f"{self.where(key)}: '{sub}' must not be empty")
                    dupes = sorted({str(x) for x in items if items.count(x) > 1})
                    if dupes:
                        raise self.error(f"{self.where(key)}: '{sub}' lists "
                                         f"{', '.join(dupes)} more than once")
                    if kind == "table_ints" and any(x < 0 for x in items):
                        raise self.error(f"{self.where(key)}: '{sub}' must hold integers >= 0, "
                                         f"got {items!r}")
            if kind in ("strs", "ints"):
                if not value:
                    raise self.error(f"{self.where(key)} must not be empty")
                dupes = sorted({str(x) for x in value if value.count(x) > 1})
                if dupes:
                    raise self.error(f"{self.where(key)} lists {', '.join(dupes)} more than once")
            if kind == "ints" and any(x < 0 for x in value):
                raise self.error(f"{self.where(key)} must hold integers >= 0, got {value!r}")
            if kind == "number" and value <= 0:
                raise self.error(f"{self.where(key)} must be > 0, got {value!r}")
            if minimum is not None and value < minimum:
                raise self.error(f"{self.where(key)} must be >= {minimum:g}, got {value!r}")

    def where(self, key: str) -> str:
        return f"'{key}' in [{self.name}]" if self.name else f"'{key}'"

    def error(self, message: str) -> BadInput:
        return BadInput(f"recipe {self.source}: {message}")

    def _unknown(self, key: str, allowed: list[str]) -> None:
        close = difflib.get_close_matches(key, allowed, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        place = f"in [{self.name}]" if self.name else "at the top level"
        raise self.error(f"unknown key '{key}' {place}{hint}; allowed: {', '.join(allowed)}")

    def get(self, key: str, default: Any = None) -> Any:
        return self.data.get(key, default)

    def one_or_many(self, singular: str, plural: str, default: tuple | None) -> tuple | None:
        """The value of ``singular`` (as a 1-tuple) or ``plural``; both set is an error."""
        if singular in self.data and plural in self.data:
            raise self.error(f"[{self.name}] sets both '{singular}' and '{plural}'; use one")
        if singular in self.data:
            return (self.data[singular],)
        if plural in self.data:
            return tuple(self.data[plural])
        return default

    def per_variant(self, key: str, variants: tuple[str, ...], what: str) -> dict[str, tuple]:
        """A ``variant = [...]`` table whose keys must be among ``variants``."""
        table = self.data.get(key, {})
        for name in table:
            if name not in variants:
                raise self.error(f"{self.where(key)} names '{name}', not in {what} "
                                 f"({', '.join(variants)})")
        return {name: tuple(items) for name, items in table.items()}

    def options(self) -> dict[str, Any]:
        return dict(self.data.get("options", {}))
