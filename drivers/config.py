"""TOML configuration → frozen, validated dataclasses.

Every configurable number in OralScan lives in a frozen dataclass whose fields carry their
allowed range and a one-line meaning in ``field(metadata=...)``. :func:`from_dict` builds such a
dataclass (recursively, for nested sections) from a plain mapping, and :func:`load_toml` from a
TOML file. Anything that does not fit — an unknown key, a wrong type, a value outside its range,
a non-finite float, a tuple of the wrong length — raises :class:`ConfigError` whose message names
the dotted key, the offending value and what is allowed, e.g.::

    ConfigError: safety.tcp_speed_max = 3.0 is out of range: allowed 0.001 <= value <= 0.25 (m/s)

Usage::

    @dataclass(frozen=True)
    class IkConfig:
        damping: float = param(0.01, lo=0.0, hi=1.0, doc="DLS damping lambda (paper: 0.01)")

    cfg = load_toml(IkConfig, "ik.toml", section="ik")
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")

__all__ = ["ConfigError", "param", "from_dict", "read_toml", "merge_tables", "load_toml", "to_dict", "describe"]


class ConfigError(ValueError):
    """A configuration value or file is invalid. The message names the key and the rule."""


def param(
    default: Any = dataclasses.MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    length: int | None = None,
    choices: tuple[Any, ...] | None = None,
    unit: str = "",
    doc: str = "",
    default_factory: Any = dataclasses.MISSING,
) -> Any:
    """A dataclass field with validation metadata.

    Args:
        default: default value (immutable: numbers, strings, tuples, frozen dataclasses).
        lo, hi: inclusive bounds for numbers, or for every element of a numeric tuple.
        lo_open, hi_open: make the corresponding bound exclusive.
        length: required tuple length.
        choices: allowed values (strings, enums).
        unit: unit shown in error messages (e.g. "m/s").
        doc: what the field means; shown by :func:`describe`.
        default_factory: for nested dataclass defaults.
    """
    meta = dict(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, length=length,
                choices=choices, unit=unit, doc=doc)
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "" if lo is None else f"{lo} {'<' if meta.get('lo_open') else '<='} "
    right = "" if hi is None else f" {'<' if meta.get('hi_open') else '<='} {hi}"
    unit = f" ({meta['unit']})" if meta.get("unit") else ""
    return f"allowed {left}value{right}{unit}"


def _check_number(key: str, value: Any, meta: Mapping[str, Any], want_int: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {value!r} must be a {'integer' if want_int else 'number'}")
    if want_int and not isinstance(value, int):
        if float(value).is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{key} = {value!r} must be an integer")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer beyond the float range
        raise ConfigError(f"{key} = {str(value)[:20]}... is out of range: {_range_text(meta)}") from None
    if not finite:
        raise ConfigError(f"{key} = {value!r} must be finite")
    lo, hi = meta.get("lo"), meta.get("hi")
    bad_lo = lo is not None and (value <= lo if meta.get("lo_open") else value < lo)
    bad_hi = hi is not None and (value >= hi if meta.get("hi_open") else value > hi)
    if bad_lo or bad_hi:
        raise ConfigError(f"{key} = {value!r} is out of range: {_range_text(meta)}")
    return value if want_int else float(value)


def _convert(key: str, tp: Any, value: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} must be a table (section), got {value!r}")
        return from_dict(tp, value, prefix=key)
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            if type(None) in typing.get_args(tp):
                return None
            raise ConfigError(f"{key} must not be empty")
        return _convert(key, args[0], value, meta)
    if tp is float or tp is int:
        return _check_number(key, value, meta, want_int=tp is int)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r} must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r} must be a string")
        choices = meta.get("choices")
        if choices is not None and value not in choices:
            raise ConfigError(f"{key} = {value!r} is not allowed: choose one of {list(choices)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r} must be an array")
        args = typing.get_args(tp)
        length = meta.get("length")
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        else:
            elem_types = list(args)
            length = len(args) if length is None else length
        if length is not None and len(value) != length:
            raise ConfigError(f"{key} has {len(value)} elements, expected {length}")
        return tuple(_convert(f"{key}[{i}]", et, v, meta) for i, (et, v) in enumerate(zip(elem_types, value)))
    if isinstance(tp, type) and issubclass(tp, __import__("enum").Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{key} = {value!r} is not allowed: choose one of {[e.value for e in tp]}") from None
    raise ConfigError(f"{key}: unsupported field type {tp!r}")


def from_dict(cls: type[T], data: Mapping[str, Any], prefix: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``, validating every field.

    Missing keys take their defaults; unknown keys are an error (a typo must never be ignored).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix or 'config'} must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown key(s) {', '.join(where + k for k in unknown)}; "
                          f"allowed: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in data:
            kwargs[name] = _convert(key, hints[name], data[name], f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key} is required")
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:  # __post_init__ cross-field checks
        raise ConfigError(f"{prefix or cls.__name__}: {exc}") from exc
    _validate_defaults(obj, prefix)
    return obj


def _validate_defaults(obj: Any, prefix: str) -> None:
    """Re-check defaults too, so a bad default in code is caught the first time it loads."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        if not dataclasses.is_dataclass(value):
            _convert(key, hints[f.name], value, f.metadata)


def read_toml(path: str | Path) -> dict[str, Any]:
    """The tables of a TOML file, unvalidated.

    Raises:
        ConfigError: the file is missing, cannot be read or is not valid TOML (the path named).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
    return data


def merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` laid on top, table by table, key by key (neither is changed)."""
    out = dict(base)
    for key, value in over.items():
        out[key] = merge_tables(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) \
            else value
    return out


def load_toml(cls: type[T], path: str | Path, section: str | None = None) -> T:
    """Load ``cls`` from a TOML file (optionally from one ``[section]`` of it).

    Raises:
        ConfigError: the file is missing, is not valid TOML, or holds an invalid value.
    """
    data = read_toml(path)
    if section is not None:
        data = data.get(section, {})
    try:
        return from_dict(cls, data, prefix=section or "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def to_dict(obj: Any) -> dict[str, Any]:
    """The dataclass as plain TOML-compatible values (tuples become lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = [to_dict(v) if dataclasses.is_dataclass(v) else v for v in value]
        elif value is not None:
            out[f.name] = value.value if hasattr(value, "value") and not isinstance(value, (int, float, str)) else value
    return out


def describe(cls: type, prefix: str = "") -> list[str]:
    """One line per field: dotted key, default, range and meaning (for docs and --help)."""
    lines = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            lines.extend(describe(tp, key))
            continue
        default = f.default if f.default is not dataclasses.MISSING else "(required)"
        lines.append(f"{key} = {default!r}  # {f.metadata.get('doc', '')} [{_range_text(f.metadata)}]")
    return lines
