"""One TOML table of a recipe, read against settings: every error names the source, table and key
(and the file's text and TOML read, naming the file when they cannot be).

A table's keys are fields of settings dataclasses (:func:`stages.common.settings.setting`):
the table's own keys (``tasks``, ``workers``, ...) and the main fields of its stage's config
(``episodes``, ...), each checked by its field's type and bounds; what a key may hold is
written once, on that field.
"""

from __future__ import annotations

import difflib
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stages.common.errors import BadInput
from stages.common.settings import (
    SETTING,
    Invalid,
    Setting,
    check_value,
    fields_of,
    spec_of,
    type_name,
)


class Table:
    """One table of a recipe (``name`` "" is the top level); its keys must be in ``allowed``."""

    def __init__(self, source: str, name: str, data: Any, allowed: list[str]):
        self.source, self.name = source, name
        if not isinstance(data, Mapping):
            raise self.error(f"'{name}' must be a table, got {type_name(data)}")
        self.data = dict(data)
        for key in self.data:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                place = f"in [{name}]" if name else "at the top level"
                raise self.error(f"unknown key '{key}' {place}{hint}; allowed: "
                                 f"{', '.join(sorted(allowed))}")

    def where(self, key: str) -> str:
        return f"'{key}' in [{self.name}]" if self.name else f"'{key}'"

    def error(self, message: str) -> BadInput:
        return BadInput(f"recipe {self.source}: {message}")

    def checked(self, key: str, hint: Any, spec: Setting) -> Any:
        """The value of ``key``, checked against ``hint`` and ``spec``."""
        try:
            return check_value(self.data[key], hint, spec)
        except Invalid as exc:
            sep = "" if str(exc).startswith(":") else " "
            raise self.error(f"{self.where(key)}{sep}{exc}") from None

    def read(self, cls: type, plurals: Mapping[str, str] | None = None,
             main: type | None = None, **defaults: Any) -> dict[str, Any]:
        """The keys of the settings dataclass ``cls`` that the table sets, checked; a key named
        in ``plurals`` (``tasks`` -> ``task``) also takes its singular, a field of ``main``,
        whose checks its items get (both set is an error). ``defaults`` fill the others."""
        out = dict(defaults)
        for name, (f, hint) in fields_of(cls).items():
            if SETTING not in f.metadata:  # not a key (a table's values, options)
                continue
            singular = (plurals or {}).get(name)
            if singular and singular in self.data:
                if name in self.data:
                    raise self.error(f"[{self.name}] sets both '{singular}' and '{name}'; use one")
                sf, shint = fields_of(main)[singular]
                out[name] = (self.checked(singular, shint, spec_of(sf)),)
            elif name in self.data:
                spec = spec_of(fields_of(main)[singular][0]) if singular else spec_of(f)
                out[name] = self.checked(name, hint, spec)
        return out

    def values(self, config: type, keys: tuple[str, ...]) -> dict[str, Any]:
        """The fields ``keys`` of the stage config ``config`` that the table sets, checked (a
        field's key is its setting's ``name`` when it has one: ``rate`` for ``rate_hz``)."""
        out = {}
        for name in keys:
            f, hint = fields_of(config)[name]
            key = spec_of(f).name or name
            if key in self.data:
                out[name] = self.checked(key, hint, spec_of(f))
        return out

    def per_variant(self, key: str, table: Mapping[str, Any], variants: tuple[str, ...],
                    what: str) -> None:
        """BadInput unless every key of the ``variant = [...]`` ``table`` is in ``variants``."""
        for name in table:
            if name not in variants:
                raise self.error(f"{self.where(key)} names '{name}', not in {what} "
                                 f"({', '.join(variants)})")


def keys_of(cls: type, plurals: Mapping[str, str] | None = None) -> list[str]:
    """The recipe keys of a settings dataclass: its fields and the singulars of its plurals."""
    keys = [name for name, (f, _) in fields_of(cls).items() if SETTING in f.metadata]
    return [*keys, *(plurals or {}).values()]


def config_keys(config: type, keys: tuple[str, ...]) -> list[str]:
    """The recipe keys of the fields ``keys`` of a stage config."""
    return [spec_of(fields_of(config)[k][0]).name or k for k in keys]


def read_toml(text: str, source: str) -> dict[str, Any]:
    """TOML text -> its data; BadInput names ``source`` when it is not TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"recipe {source}: not valid TOML: {exc}") from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise BadInput(f"recipe {source}: nested too deeply to be a recipe (arrays or tables "
                       "within each other thousands of levels down)") from None


def read_recipe_file(path: Path) -> str:
    """A recipe file's text; BadInput (exit 2) names the file when it cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BadInput(f"recipe {path}: no such file") from None
    except IsADirectoryError:
        raise BadInput(f"recipe {path}: is a directory, not a TOML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"recipe {path}: cannot read: {exc}") from None
