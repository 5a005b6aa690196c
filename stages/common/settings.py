"""One source for every setting: a config dataclass's field declares its default, bounds and help.

``x: int = setting(50, "Demonstrations to record.", low=1, high=10_000)`` is the whole
declaration of a setting. :func:`check` (called by each config's ``__post_init__``) checks every
field against its type and bounds and puts numbers into one canonical form (so ``20`` and
``20.0`` give one cache key); the recipe's table checks (:mod:`craft_cli.recipe`) and the CLI's
options (:mod:`craft_cli.options`) are generated from the same fields, so no default or bound
is written twice. A message names what is wrong in the words a recipe uses: "must be an
integer >= 1, got 0".
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any

from stages.common.errors import BadInput

SETTING = "craft.setting"  # the field metadata key
MAX_SEED = 2**32 - 1  # every seed of craft (collect, train, eval) is an unsigned 32-bit number


class Invalid(Exception):
    """A value that breaks its setting's checks; the message says what it must be.
    ``original``: the BadInput of a ``choices`` callable (an UnknownName, say)."""

    def __init__(self, message: str, original: BadInput | None = None):
        super().__init__(message)
        self.original = original


@dataclass(frozen=True)
class Setting:
    """The checks and the help of one field. ``low``/``high`` are inclusive bounds, ``above``/
    ``below`` exclusive ones; ``choices`` the allowed values (or a callable that raises
    ``BadInput`` naming the known ones); ``name`` the recipe key and CLI option when it is not
    the field's name; ``unit`` goes into the help; ``aliases`` more option names on the
    command line (never in a recipe)."""

    help: str = ""
    low: float | None = None
    high: float | None = None
    above: float | None = None
    below: float | None = None
    choices: tuple[Any, ...] | Callable[[Any], Any] | None = None
    unit: str = ""
    name: str = ""
    aliases: tuple[str, ...] = ()

    def bounds(self) -> str:
        """The bounds in words: ">= 1", "in [1, 100]", "in (0, 500]", "" when none."""
        lo = (f"[{_num(self.low)}" if self.low is not None else
              f"({_num(self.above)}" if self.above is not None else None)
        hi = (f"{_num(self.high)}]" if self.high is not None else
              f"{_num(self.below)})" if self.below is not None else None)
        if lo and hi:
            return f"in {lo}, {hi}"
        if lo:
            return (">= " if lo[0] == "[" else "> ") + lo[1:]
        if hi:
            return ("<= " if hi[-1] == "]" else "< ") + hi[:-1]
        return ""


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def setting(default: Any, help: str = "", **checks: Any) -> Any:
    """A dataclass field with its default, help and checks (the keywords of :class:`Setting`)."""
    spec = Setting(help=help, **checks)
    if isinstance(default, Mapping):  # a fresh table for every instance
        return dataclasses.field(default_factory=lambda: dict(default), metadata={SETTING: spec})
    return dataclasses.field(default=default, metadata={SETTING: spec})


def override(cls: type, name: str, default: Any) -> Any:
    """The setting ``name`` of the dataclass ``cls`` with another default (for a subclass)."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return dataclasses.field(default=default, metadata=f.metadata)


def spec_of(f: dataclasses.Field) -> Setting:
    return f.metadata.get(SETTING) or Setting()


@cache
def fields_of(cls: type) -> dict[str, tuple[dataclasses.Field, Any]]:
    """Every field of a settings dataclass: name -> (field, resolved type)."""
    hints = typing.get_type_hints(cls)
    return {f.name: (f, hints[f.name]) for f in dataclasses.fields(cls)}


def default(cls: type, name: str) -> Any:
    """The default of the field ``name`` of the dataclass ``cls``."""
    f = fields_of(cls)[name][0]
    if f.default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


# --- values -----------------------------------------------------------------------------------
# TOML's names for the Python types (bool before int: a bool is an int)
_NAMES = ((bool, "boolean"), (numbers.Integral, "integer"), (numbers.Real, "float"),
          (str, "string"), (list, "array"), (tuple, "array"), (Mapping, "table"))


def type_name(value: Any) -> str:
    """What ``value`` is, in TOML's words: "integer 3", "an array of string, integer"."""
    name = next((n for kind, n in _NAMES if isinstance(value, kind)), type(value).__name__)
    if name == "array":
        return "an array of " + (", ".join(sorted({type_name(x).split(" ")[0] for x in value}))
                                 or "nothing")
    return name if name == "table" else f"{name} {value!r}"


def _parts(hint: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return (args[0] if len(args) == 1 else hint), len(args) < len(typing.get_args(hint))
    return hint, False


def describe(hint: Any) -> str:
    """The type in words: "an integer", "an array of strings", "a table of integer arrays"."""
    hint, _ = _parts(hint)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        return {int: "an array of integers", str: "an array of strings"}.get(args[0], "an array")
    if origin in (dict, Mapping, typing.get_origin(Mapping[str, int])):
        inner = typing.get_args(args[1])[0] if typing.get_args(args[1]) else args[1]
        return {int: "a table of integer arrays", str: "a table of string arrays"}.get(
            inner, "a table")
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, getattr(hint, "__name__", str(hint)))


def _scalar(value: Any, hint: Any, spec: Setting) -> Any:
    """``value`` checked as one ``hint`` (bool, int, float or str), in its canonical form."""
    given = value
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        value = int(value) if ok else value
    elif hint is float:
        ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
              and math.isfinite(value))
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    else:
        ok = True
    bounds = spec.bounds() + (f" {spec.unit}" if spec.unit and spec.bounds() else "")
    if not ok:
        raise Invalid(f"must be {describe(hint)}{' ' + bounds if bounds else ''}, "
                      f"got {type_name(given)}")
    if hint in (int, float) and not (
        (spec.low is None or value >= spec.low) and (spec.high is None or value <= spec.high)
        and (spec.above is None or value > spec.above)
        and (spec.below is None or value < spec.below)
    ):
        raise Invalid(f"must be {bounds}, got {given!r}")
    if isinstance(spec.choices, tuple) and value not in spec.choices:
        raise Invalid(f"must be one of {', '.join(map(str, spec.choices))}, got {given!r}")
    if callable(spec.choices):
        try:
            spec.choices(value)
        except BadInput as exc:
            raise Invalid(f": {exc}", exc) from None
    return value


def _items(value: Any, inner: Any, spec: Setting, what: str) -> tuple[Any, ...]:
    if not isinstance(value, (list, tuple)) or not all(
            _is_a(x, inner) for x in value):
        raise Invalid(f"must be {what}, got {type_name(value)}")
    if not value:
        raise Invalid("must not be empty")
    dupes = sorted({str(x) for x in value if list(value).count(x) > 1})
    if dupes:
        raise Invalid(f"lists {', '.join(dupes)} more than once")
    try:
        return tuple(_scalar(x, inner, spec) for x in value)
    except Invalid as exc:
        if callable(spec.choices):
            raise
        if isinstance(spec.choices, tuple):
            raise Invalid(f"must hold only {', '.join(map(str, spec.choices))}, got "
                          f"{list(value)!r}") from None
        plural = {int: "integers", float: "numbers", str: "strings"}.get(inner, "values")
        raise Invalid(f"must hold {plural} {spec.bounds()}, got {list(value)!r}"
                      if spec.bounds() else str(exc)) from None


def _is_a(x: Any, hint: Any) -> bool:
    try:
        _scalar(x, hint, Setting())
    except Invalid:
        return False
    return True


def check_value(value: Any, hint: Any, spec: Setting) -> Any:
    """``value`` checked against the type ``hint`` and ``spec``, in its canonical form;
    Invalid saying what it must be ("must be an integer >= 1, got 0")."""
    hint, optional = _parts(hint)
    if value is None:
        if optional:
            return None
        raise Invalid(f"must be {describe(hint)}, got nothing")
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        return _items(value, args[0], spec, describe(hint))
    if origin in (dict, Mapping, typing.get_origin(Mapping[str, int])):
        if not isinstance(value, Mapping):
            raise Invalid(f"must be {describe(hint)}, got {type_name(value)}")
        if not typing.get_args(args[1]):  # a free-form table
            return dict(value)
        inner = typing.get_args(args[1])[0]
        out = {}
        for key, items in value.items():
            try:
                out[key] = _items(items, inner, spec, describe(hint))
            except Invalid as exc:
                if str(exc).startswith(("must not", "lists")):
                    raise Invalid(f": '{key}' {exc}") from None
                raise
        return out
    return _scalar(value, hint, spec)


def check(config: Any, where: str) -> None:
    """Check every field of the frozen dataclass ``config`` and store its canonical value;
    BadInput "<where>.<field> must be ...". For a config's ``__post_init__``."""
    cls: type = type(config)
    for name, (f, hint) in fields_of(cls).items():
        try:
            value = check_value(getattr(config, name), hint, spec_of(f))
        except Invalid as exc:
            if exc.original is not None:  # the name check's own error, as it is
                raise exc.original from None
            sep = "" if str(exc).startswith(":") else " "
            raise BadInput(f"{where}.{name}{sep}{exc}") from None
        object.__setattr__(config, name, value)


def check_seed(field: str, seed: int, count: int = 1) -> None:
    """BadInput unless the seeds ``seed`` .. ``seed + count - 1`` are all <= MAX_SEED."""
    if seed + max(count, 1) - 1 > MAX_SEED:
        span = f"{seed} + {count - 1}" if count > 1 else str(seed)
        raise BadInput(f"{field}: seeds must be <= {MAX_SEED} (2^32 - 1), got {span}")
