"""Options with declared bounds, and the typed TOML loader of frozen records.

A record's field is declared with :func:`option` (its default and bounds);
:func:`check_options`, called from the record's ``__post_init__``, checks every
bound and names the key on failure. :func:`record_from_mapping` builds a
record from a parsed TOML table, rejecting unknown keys and wrong types.
Used by :mod:`pipeline.config` (``whip.toml``) and :mod:`pipeline.boards`
(``board.toml``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import field
from typing import Any, get_args, get_origin

from pipeline.errors import PipelineError


class ConfigError(PipelineError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


def option(
    default: Any = dataclasses.MISSING,
    *,
    default_factory: Any = dataclasses.MISSING,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    choices: Callable[[], Mapping[str, Any]] | tuple[str, ...] | None = None,
    increasing: bool = False,
    unique: bool = False,
) -> Any:
    """A dataclass field with its bounds, checked by :func:`check_options` when the record is built.

    Parameters
    ----------
    low, high : float, optional
        Bounds of the value (of each item, for a tuple).
    low_open, high_open : bool
        Exclude the bound itself.
    choices : tuple of str, or a callable returning a registry
        The allowed values (a registry's keys).
    increasing : bool
        A tuple's items must increase strictly.
    unique : bool
        A tuple's items must be distinct.
    """
    metadata = {
        "low": low,
        "high": high,
        "low_open": low_open,
        "high_open": high_open,
        "choices": choices,
        "increasing": increasing,
        "unique": unique,
    }
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def choices_of(metadata: Mapping[str, Any]) -> tuple[str, ...] | None:
    """The allowed values an option declares, or None."""
    choices = metadata.get("choices")
    if choices is None:
        return None
    return tuple(choices()) if callable(choices) else tuple(choices)


def describe_bounds(metadata: Mapping[str, Any], *, integer: bool) -> str:
    """What an option accepts, in words, e.g. "a number > 0" or "an integer in [1, 199]"."""
    noun = "an integer" if integer else "a finite number"
    low, high = metadata.get("low"), metadata.get("high")
    if low is not None and high is not None:
        left = "(" if metadata["low_open"] else "["
        right = ")" if metadata["high_open"] else "]"
        return f"{noun} in {left}{low:g}, {high:g}{right}"
    if low is not None:
        return f"{noun} {'>' if metadata['low_open'] else '>='} {low:g}"
    if high is not None:
        return f"{noun} {'<' if metadata['high_open'] else '<='} {high:g}"
    return noun


def _within(value: float, metadata: Mapping[str, Any]) -> bool:
    if isinstance(value, float) and not math.isfinite(value):
        return False
    low, high = metadata.get("low"), metadata.get("high")
    if low is not None and (value <= low if metadata["low_open"] else value < low):
        return False
    return not (high is not None and (value >= high if metadata["high_open"] else value > high))


def check_options(record: Any, section: str) -> None:
    """Check every declared bound of a record's fields; raise naming ``section.key`` on the first failure.

    Raises
    ------
    ConfigError
        ``"<section>.<key>: expected <what it accepts>, got <value>"``.
    """
    for item in dataclasses.fields(record):
        metadata = item.metadata
        if not metadata:
            continue
        value = getattr(record, item.name)
        if value is None:
            continue
        key = f"{section}.{item.name}" if section else item.name
        choices = choices_of(metadata)
        items = value if isinstance(value, tuple) else (value,)
        if choices is not None and any(v not in choices for v in items):
            each = " each" if isinstance(value, tuple) else ""
            raise ConfigError(
                f"{key}: expected{each} one of {', '.join(repr(c) for c in choices)}, got {_show(value)}"
            )
        numeric = [v for v in items if isinstance(v, int | float) and not isinstance(v, bool)]
        integer = all(isinstance(v, int) for v in numeric)
        bad = [v for v in numeric if not _within(v, metadata)]
        if bad:
            what = describe_bounds(metadata, integer=integer)
            each = " each" if isinstance(value, tuple) else ""
            raise ConfigError(f"{key}: expected{each} {what}, got {_show(value)}")
        if metadata["increasing"] and any(b <= a for a, b in itertools.pairwise(items)):
            raise ConfigError(f"{key}: expected increasing values, got {_show(value)}")
        if metadata["unique"] and len(set(items)) != len(items):
            raise ConfigError(f"{key}: expected distinct values, got {_show(value)}")


def _show(value: Any) -> str:
    return repr(list(value)) if isinstance(value, tuple) else repr(value)


def require(condition: bool, key: str, message: str) -> None:
    """A check across options: raise ``ConfigError("<key>: <message>")`` unless ``condition``."""
    if not condition:
        raise ConfigError(f"{key}: {message}")


# ---------------------------------------------------------------- loading


def _type_matches(value: Any, annotation: Any) -> bool:
    origin = get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_type_matches(value, arg) for arg in get_args(annotation))
    if origin is tuple and get_args(annotation)[-1] is Ellipsis:
        item = get_args(annotation)[0]
        return isinstance(value, list | tuple) and all(_type_matches(v, item) for v in value)
    if origin is tuple:
        items = get_args(annotation)
        return (
            isinstance(value, list | tuple)
            and len(value) == len(items)
            and all(_type_matches(v, a) for v, a in zip(value, items, strict=True))
        )
    if annotation is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is type(None):
        return value is None
    if isinstance(annotation, type):
        return isinstance(value, annotation)
    raise TypeError(f"unsupported annotation {annotation!r}")  # a programming error


def _type_name(annotation: Any) -> str:
    origin = get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(annotation) if a is not type(None))
    if origin is tuple and get_args(annotation)[-1] is Ellipsis:
        return f"a list of {_type_name(get_args(annotation)[0])}"
    if origin is tuple:
        return f"a list of {len(get_args(annotation))} {_type_name(get_args(annotation)[0])}"
    names = {float: "number", int: "integer", bool: "boolean (true or false)", str: "string"}
    return names.get(annotation, getattr(annotation, "__name__", str(annotation)))


def record_from_mapping(cls: type, mapping: Any, section: str) -> Any:
    """Build the frozen record ``cls`` from a parsed TOML table, checking names, types and bounds.

    Parameters
    ----------
    cls : dataclass type
        Its fields' annotations say the accepted types; nested dataclasses are sub-tables.
    mapping : dict
        The parsed table; missing keys take their defaults.
    section : str
        Dotted name of the table, used in error messages.

    Raises
    ------
    ConfigError
        On an unknown key, a value of the wrong type, or out of range; the message names the key.
    """
    if not isinstance(mapping, dict):
        raise ConfigError(f"{section}: expected a table, got {type(mapping).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {item.name: item for item in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        prefix = f"{section}." if section else ""
        raise ConfigError(f"{prefix}{unknown[0]}: unknown key; valid keys are {', '.join(sorted(fields))}")
    values = {}
    for name, value in mapping.items():
        annotation = hints[name]
        key = f"{section}.{name}" if section else name
        if dataclasses.is_dataclass(annotation):
            values[name] = record_from_mapping(annotation, value, key)  # type: ignore[arg-type]
            continue
        if not _type_matches(value, annotation):
            choices = choices_of(fields[name].metadata)
            expected = f"one of {', '.join(repr(c) for c in choices)}" if choices else _type_name(annotation)
            raise ConfigError(f"{key}: expected {expected}, got {value!r} ({type(value).__name__})")
        values[name] = _coerce(value, annotation)
    return cls(**values)


def _coerce(value: Any, annotation: Any) -> Any:
    """TOML integers where floats are meant become floats; TOML arrays become tuples."""
    origin = get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        matching = [a for a in get_args(annotation) if a is not type(None) and _type_matches(value, a)]
        return _coerce(value, matching[0]) if matching else value
    if annotation is float:
        return float(value)
    if origin is tuple and get_args(annotation)[-1] is Ellipsis:
        return tuple(_coerce(v, get_args(annotation)[0]) for v in value)
    if origin is tuple:
        return tuple(_coerce(v, a) for v, a in zip(value, get_args(annotation), strict=True))
    return value
