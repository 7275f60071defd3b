"""Configuration dataclasses to and from plain dictionaries (JSON, metadata), by one rule.

The rule, for every configuration class in the package:

* unknown keys are an error that names them (a configuration this code does not understand
  cannot be reproduced);
* a missing key takes the field's default; a missing field without a default is an error;
* values are checked against the field's annotation, not cast: ``bool`` is not a number,
  ``int`` takes integral numbers only, ``float`` takes ints and floats, ``str`` takes strings;
  tuples are read from lists; a nested configuration is read by its own ``from_dict``;
  ``X | None`` takes None; ``dict`` and ``Any`` take the value as it is.

``DictConfig`` gives a dataclass ``to_dict`` / ``from_dict`` by this rule; a class with a
record format of its own (a version tag, a derived key) overrides them and still calls
:func:`from_dict` for its fields.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from .errors import ConfigError

T = TypeVar("T")


def to_dict(obj: Any) -> Any:
    """A dataclass (or a value inside one) as JSON-ready builtins: tuples become lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        own = getattr(obj, "to_dict", None)
        if own is not None and getattr(own, "__func__", None) is not DictConfig.to_dict:
            return own()
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def from_dict(cls: type[T], d: Any, where: str | None = None) -> T:
    """An instance of the dataclass ``cls`` from ``d``, by the module's rule; ``where`` names
    the place in a larger record (for messages), default the class name."""
    where = where or cls.__name__
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown} (known: {sorted(fields)})")
    missing = sorted(n for n, f in fields.items() if n not in d and f.default is dataclasses.MISSING
                     and f.default_factory is dataclasses.MISSING)
    if missing:
        raise ConfigError(f"{where}: missing keys {missing}")
    kwargs = {name: _value(hints[name], value, f"{where}.{name}") for name, value in d.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:  # the class's own __post_init__ checks
        raise ConfigError(f"{where}: {e}") from None


def _value(tp: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return v
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if v is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _value(option, v, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {v!r} fits none of {tp}")
    if origin is typing.Literal:
        if v not in typing.get_args(tp):
            raise ConfigError(f"{where}: {v!r} is not one of {typing.get_args(tp)}")
        return v
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(v).__name__}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], x, f"{where}[{i}]") for i, x in enumerate(v))
        if args and len(args) != len(v):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(v)}")
        return tuple(_value(a, x, f"{where}[{i}]") for i, (a, x) in enumerate(zip(args, v))) \
            if args else tuple(v)
    if origin in (dict, Mapping) or tp in (dict, Mapping):
        if not isinstance(v, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {type(v).__name__}")
        return dict(v)
    if origin is list or tp is list:
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(v).__name__}")
        return list(v)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(v, tp):
            return v
        own = getattr(tp, "from_dict", None)
        return own(v) if own is not None else from_dict(tp, v, where)
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{where}: expected true or false, got {v!r}")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                (isinstance(v, float) and not (math.isfinite(v) and v.is_integer())):
            raise ConfigError(f"{where}: expected an integer, got {v!r}")
        return int(v)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {v!r}")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError(f"{where}: expected a string, got {v!r}")
        return v
    if isinstance(tp, type):
        if not isinstance(v, tp):
            raise ConfigError(f"{where}: expected {tp.__name__}, got {v!r}")
        return v
    return v


class DictConfig:
    """Mixin: ``to_dict`` / ``from_dict`` for a dataclass, by the module's rule."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: to_dict(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls: type[T], d: Any) -> T:
        return from_dict(cls, d)
