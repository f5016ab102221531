"""Build typed dataclasses from plain dicts, rejecting unknown keys and wrong types.

This is the one validation point for configuration: everything past it holds typed values.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import types
import typing
from typing import Any, Dict, Optional, Type, TypeVar

from semslam.errors import ConfigError

T = TypeVar("T")

#: a decimal number in exponent form without a dot, which YAML 1.1 leaves a string
_FLOAT_LITERAL = re.compile(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+")

#: Maps a dotted key path ("mapping.lr") to the file (or "--set") that set it, for error messages.
Origins = Dict[str, str]


def _where(path: str, origins: Origins) -> str:
    # The longest known prefix names the file that introduced the key.
    parts = path.split(".")
    for n in range(len(parts), 0, -1):
        src = origins.get(".".join(parts[:n]))
        if src:
            return f" (in {src})"
    return ""


def _convert(value: Any, tp: Any, path: str, origins: Origins) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, path, origins)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"config key '{path}' has an invalid value{_where(path, origins)}")
    if origin is typing.Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(f"config key '{path}' must be one of {choices}, got {value!r}{_where(path, origins)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{path}' must be a mapping, got {value!r}{_where(path, origins)}")
        return from_dict(tp, value, origins, prefix=path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            choices = ", ".join(repr(m.value) for m in tp)
            raise ConfigError(
                f"config key '{path}' must be one of {choices}, got {value!r}{_where(path, origins)}"
            ) from None
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{path}' must be a list, got {value!r}{_where(path, origins)}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ConfigError(
                    f"config key '{path}' must have {len(args)} items, got {len(value)}{_where(path, origins)}"
                )
            return tuple(_convert(v, a, f"{path}[{i}]", origins) for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_convert(v, item, f"{path}[{i}]", origins) for i, v in enumerate(value)]
        return tuple(out) if (origin is tuple or tp is tuple) else out
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{path}' must be a mapping, got {value!r}{_where(path, origins)}")
        vt = args[1] if len(args) == 2 else Any
        return {str(k): _convert(v, vt, f"{path}.{k}", origins) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{path}' must be true or false, got {value!r}{_where(path, origins)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{path}' must be an integer, got {value!r}{_where(path, origins)}")
        return value
    if tp is float:
        if isinstance(value, str) and _FLOAT_LITERAL.fullmatch(value.strip()):
            # YAML 1.1 (PyYAML) reads ``3e-4`` and ``1e5`` (no dot) as strings
            return float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{path}' must be a number, got {value!r}{_where(path, origins)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{path}' must be a string, got {value!r}{_where(path, origins)}")
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")


def from_dict(cls: Type[T], data: Dict[str, Any], origins: Optional[Origins] = None, prefix: str = "") -> T:
    """Instantiate dataclass ``cls`` from ``data``; unknown keys and wrong types raise ``ConfigError``."""
    origins = origins or {}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            known = ", ".join(sorted(names))
            raise ConfigError(f"unknown config key '{path}'{_where(path, origins)}; known keys here: {known}")
        kwargs[key] = _convert(value, hints[key], path, origins)
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config section '{prefix or 'root'}': {e}") from None
    return obj


def to_dict(obj: Any) -> Any:
    """Plain YAML-able structure of a (nested) config dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj
