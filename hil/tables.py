"""Typed TOML tables: every key checked, every value typed, errors that name the key.

Shared by the controller's configuration and the plant's scenario files.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

from hil.errors import UserError


class ConfigError(UserError, ValueError):
    """A bad configuration file or value; the message names the key. Also a
    ValueError, as the frozen configuration dataclasses raise it."""


class Bound(NamedTuple):
    """The values a safety-relevant key may take, and why (for the docs and
    the reviewer): a value outside is a :class:`ConfigError` at load time."""

    lo: float
    hi: float
    why: str
    integer: bool = False


def check_bounds(obj, bounds: dict[str, Bound], table: str) -> None:
    """Check every bounded field of ``obj`` (a number or a tuple of numbers)."""
    for name, bound in bounds.items():
        value = getattr(obj, name)
        for v in value if isinstance(value, tuple) else (value,):
            kind = "an integer" if bound.integer else "a number"
            if isinstance(v, bool) or not isinstance(v, int if bound.integer else (int, float)):
                raise ConfigError(f"{table}.{name} must be {kind} in {bound.lo:g}..{bound.hi:g}, got {value!r}")
            if not bound.lo <= v <= bound.hi:  # also False for NaN
                raise ConfigError(f"{table}.{name} must be in {bound.lo:g}..{bound.hi:g} ({bound.why}), got {value!r}")


T = TypeVar("T")


def load_toml(path: Path, parse: Callable[[dict], T]) -> T:
    """Read a TOML file and ``parse`` it; every error names the file."""
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a file") from None
    except UnicodeDecodeError as err:  # tomllib decodes the bytes as UTF-8, which TOML requires
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}), TOML files must be") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    except OSError as err:  # permission denied, an I/O error, ...
        raise ConfigError(f"{path}: cannot read it: {err.strerror or err}") from None
    try:
        return parse(doc)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def check_keys(table: dict, allowed, path: str) -> None:
    for key in table:
        if key not in allowed:
            where = f"{path}.{key}" if path else key
            raise ConfigError(f"unknown key {where!r} (allowed: {', '.join(sorted(allowed))})")


def typed(value, kind, where: str):
    """Convert a TOML value to ``kind`` (float, int, bool, str, or a tuple of ints or floats)."""
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if kind == "ints":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise ConfigError(f"{where} must be a list of integers, got {value!r}")
        return tuple(value)
    if kind == "floats":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise ConfigError(f"{where} must be a list of numbers, got {value!r}")
        return tuple(float(v) for v in value)
    raise AssertionError(kind)


def build(cls, table: dict, path: str, kinds: dict[str, Any], base=None):
    """A frozen dataclass from a TOML table: keys checked, values typed, the
    dataclass's own validation turned into a ConfigError naming the table."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path} must be a table")
    check_keys(table, kinds, path)
    values = {k: typed(v, kinds[k], f"{path}.{k}") for k, v in table.items()}
    try:
        return dataclasses.replace(base, **values) if base is not None else cls(**values)
    except ConfigError:
        raise
    except (ValueError, UserError) as err:
        raise ConfigError(f"[{path}] {err}") from err


_KIND_OF = {"float": float, "int": int, "bool": bool, "str": str}


def kinds_of(cls, skip=()) -> dict[str, Any]:
    """The TOML kind of every field of the dataclass ``cls`` (but ``skip``),
    from its annotation: the one declaration of a table's keys."""
    kinds = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        annotation = f.type if isinstance(f.type, str) else f.type.__name__
        if annotation in _KIND_OF:
            kinds[f.name] = _KIND_OF[annotation]
        elif annotation.startswith("tuple[float"):
            kinds[f.name] = "floats"
        elif annotation.startswith("tuple[int"):
            kinds[f.name] = "ints"
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no TOML kind for {annotation}")
    return kinds


def toml_value(value) -> str:
    """A number, flag, string or tuple as TOML writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def changed_keys(obj, base, kinds) -> dict[str, Any]:
    """The keys of ``kinds`` whose value in ``obj`` differs from ``base``'s."""
    return {k: getattr(obj, k) for k in kinds if getattr(obj, k) != getattr(base, k)}
