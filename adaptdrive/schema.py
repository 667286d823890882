"""Strict loading of nested dataclasses from plain dicts (YAML).

One small mechanism serves task files and experiment configs alike:

* unknown keys are refused (a typo must not be ignored),
* every value is type-checked, numbers are range-checked from the field's metadata,
* ``Literal`` fields list their allowed values in the error,
* every error is a :class:`~adaptdrive.errors.ConfigError` naming the key path.

A field is declared with :func:`field`, which carries its one-line doc (used for ``--help``),
its bounds and its default.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Literal, Union, get_args, get_origin

from adaptdrive.errors import ConfigError

_MISSING = dataclasses.MISSING


def field(
    default: Any = _MISSING,
    *,
    doc: str,
    ge: float | None = None,
    le: float | None = None,
    gt: float | None = None,
    lt: float | None = None,
    factory: Any = _MISSING,
) -> Any:
    """A dataclass field with a doc line and optional numeric bounds."""
    meta = {"doc": doc, "ge": ge, "le": le, "gt": gt, "lt": lt}
    if factory is not _MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        args = get_args(tp)
        inner = _type_name(args[0]) if args else "any"
        return f"a list of {inner}"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return f"a mapping with keys {', '.join(f.name for f in dataclasses.fields(tp))}"
    if tp is type(None):
        return "null"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _check_bounds(value: float, meta: typing.Mapping[str, Any], path: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(path, value, "must be a finite number")
    bounds = []
    ok = True
    if meta.get("ge") is not None:
        bounds.append(f">= {meta['ge']}")
        ok &= value >= meta["ge"]
    if meta.get("gt") is not None:
        bounds.append(f"> {meta['gt']}")
        ok &= value > meta["gt"]
    if meta.get("le") is not None:
        bounds.append(f"<= {meta['le']}")
        ok &= value <= meta["le"]
    if meta.get("lt") is not None:
        bounds.append(f"< {meta['lt']}")
        ok &= value < meta["lt"]
    if not ok:
        raise ConfigError(path, value, "must be " + " and ".join(bounds))


def _convert_literal(tp: Any, value: Any, path: str) -> Any:
    allowed = get_args(tp)
    if isinstance(value, bool) or value not in allowed or type(value) not in {type(a) for a in allowed}:
        raise ConfigError(path, value, "must be one of " + ", ".join(repr(a) for a in allowed))
    return value


def _convert_union(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any]) -> Any:
    args = get_args(tp)
    if value is None and type(None) in args:
        return None
    errors = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return convert(arg, value, path, meta)
        except ConfigError as err:
            errors.append(err)
    if len(errors) == 1:
        raise errors[0]
    raise ConfigError(path, value, "must be " + _type_name(tp))


def _convert_sequence(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any]) -> Any:
    origin = get_origin(tp)
    if not isinstance(value, (list, tuple)):
        raise ConfigError(path, value, "must be " + _type_name(tp))
    args = get_args(tp)
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(path, value, f"must be a list of {len(args)} values")
        return tuple(convert(a, v, f"{path}[{i}]", meta) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    inner = args[0] if args else Any
    items = [convert(inner, v, f"{path}[{i}]", meta) for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _convert_mapping(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any]) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(path, value, "must be a mapping")
    kt, vt = get_args(tp) or (Any, Any)
    return {convert(kt, k, f"{path}.{k}"): convert(vt, v, f"{path}.{k}", meta) for k, v in value.items()}


def _convert_number(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any]) -> Any:
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and math.isfinite(value) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(path, value, "must be an integer")
    else:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, value, "must be a number")
        value = float(value)
    _check_bounds(value, meta, path)
    return value


def convert(tp: Any, value: Any, path: str, meta: typing.Mapping[str, Any] | None = None) -> Any:
    """Convert ``value`` to type ``tp`` or raise :class:`ConfigError` naming ``path``."""
    meta = meta or {}
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        return _convert_literal(tp, value, path)
    if origin in (Union, types.UnionType):
        return _convert_union(tp, value, path, meta)
    if origin in (list, tuple):
        return _convert_sequence(tp, value, path, meta)
    if origin is dict:
        return _convert_mapping(tp, value, path, meta)
    if dataclasses.is_dataclass(tp):
        return value if isinstance(value, tp) else from_dict(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, value, "must be true or false")
        return value
    if tp in (int, float):
        return _convert_number(tp, value, path, meta)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, value, "must be a string")
        return value
    raise TypeError(f"schema: unsupported type {tp!r} at {path}")  # a bug in a schema, not user input


def from_dict(cls: type, data: Any, path: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``, strictly (unknown keys refused)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path or "<root>", data, "must be " + _type_name(cls))
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            where = f"{path}.{key}" if path else str(key)
            raise ConfigError(where, data[key], "unknown key; allowed keys: " + ", ".join(fields))
    kwargs = {}
    for name, f in fields.items():
        where = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = convert(hints[name], data[name], where, f.metadata)
        elif f.default is _MISSING and f.default_factory is _MISSING:  # type: ignore[misc]
            raise ConfigError(where, None, "is required", message="required key is missing")
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if callable(check):
        check(path)
    return obj


def to_dict(obj: Any) -> Any:
    """Plain-data (YAML-ready) form of a dataclass tree; tuples become lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, Any]]:
    """Flattened ``(key path, doc, default)`` rows of a dataclass tree, for ``--help``."""
    rows: list[tuple[str, str, Any]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, key + "."))
            continue
        default = f.default if f.default is not _MISSING else (
            f.default_factory() if f.default_factory is not _MISSING else None  # type: ignore[misc]
        )
        rows.append((key, f.metadata.get("doc", ""), to_dict(default)))
        optional = [a for a in get_args(tp) if a is not type(None)] if get_origin(tp) in (Union, types.UnionType) else []
        if len(optional) == 1 and dataclasses.is_dataclass(optional[0]):  # an optional block: its keys when set
            rows.extend(describe(optional[0], key + "."))
    return rows


def set_path(data: dict, dotted: str, value: Any) -> None:
    """Set ``data['a']['b'] = value`` for ``dotted='a.b'`` (for ``--set a.b=value``)."""
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        nxt = node.get(k)
        if nxt is None:
            nxt = node[k] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(dotted, value, f"cannot set a sub-key of {k!r}, which is not a mapping")
        node = nxt
    node[keys[-1]] = value
