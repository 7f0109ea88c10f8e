"""One strict loader for every TOML file hybridmech reads: scenarios, training recipes and bench
settings. A table becomes a frozen dataclass; an unknown key, a wrong type or a missing required
key is refused in one line that names it (and lists the valid keys).

Types follow the dataclass's annotations: a nested dataclass is a [table], a tuple is a list
(lists of lists become tuples of tuples), a float takes an integer, a bool takes only true or
false (TOML's true is not the number 1).
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path

from hybridmech.core.errors import UserError


def load_toml(path: str | Path, cls: type, *, section: str | None = None):
    """The TOML file at ``path`` (its ``[section]`` table, when given) as a ``cls``."""
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from None
    where = str(path)
    if section is not None:
        if not isinstance(table.get(section), dict):
            raise UserError(f"{path}: no [{section}] table")
        table, where = table[section], f"{path} [{section}]"
    return from_table(cls, table, where)


def read_toml(path: str | Path) -> dict:
    """The TOML file at ``path`` as plain tables, for callers that pick tables apart first."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from None


def from_table(cls: type, table: dict, where: str):
    """``table`` (from TOML or JSON) as a ``cls``, strictly; ``where`` heads every message."""
    if not isinstance(table, dict):
        raise UserError(f"{where}: must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r}; known keys are {', '.join(fields)}")
    hints = typing.get_type_hints(cls)
    values = {name: _value(hints[name], fields[name], value, where) for name, value in table.items()}
    missing = [
        name for name, f in fields.items() if name not in values and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise UserError(f"{where}: {missing[0]} is required")
    return cls(**values)


def _value(hint, field: dataclasses.Field, value, where: str):
    name = field.name
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union else (hint,)
    for option in options:
        if dataclasses.is_dataclass(option):
            if not isinstance(value, dict):
                raise UserError(f"{where}: [{name}] must be a table")
            return from_table(option, value, f"{where} [{name}]")
    for option in options:
        if _accepts(option, value):
            return _converted(option, value)
    wanted = " or ".join(_type_name(o) for o in options)
    raise UserError(f"{where}: {name} must be a {wanted}, not {value!r}")


def _accepts(option, value) -> bool:
    origin = typing.get_origin(option) or option
    if option is type(None):
        return value is None
    if origin is bool or isinstance(value, bool):
        return origin is bool and isinstance(value, bool)
    if origin is float:
        return isinstance(value, int | float)
    if origin in (tuple, list):
        return isinstance(value, list | tuple)
    if origin is typing.Any:
        return True
    return isinstance(value, origin)


def _converted(option, value):
    origin = typing.get_origin(option) or option
    if origin is float:
        return float(value)
    if origin is tuple:
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    return value


def _type_name(option) -> str:
    origin = typing.get_origin(option) or option
    return {tuple: "list", list: "list", dict: "table", type(None): "none"}.get(origin, getattr(origin, "__name__", str(origin)))
