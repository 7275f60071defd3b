"""Options declared once, on the configuration's own fields.

Each field of a training configuration (:class:`ogm_models.train_config.TrainConfig` and the
:class:`~ogm_models.config.ModelConfig` and :class:`~ogm_models.losses.LossConfig` inside it)
is made by :func:`option`, which keeps its help text, choices and command-line shape in the
field's metadata beside its default. From those fields :func:`add_arguments` builds the
``ogm-train`` flags, :func:`given` reads back what a command line set, and :func:`check_choices`
checks the declared choices, so that no option is written down a second time.

A flag is the field's name with dashes (``lr_schedule`` -> ``--lr-schedule``); the fields of a
nested configuration get flags of their own names in a group of the nested field's name
(``model.kind`` -> ``--kind``). A boolean takes ``--x`` / ``--no-x``, so that a flag can turn off
what a configuration file turned on.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any

from ogm_infer.errors import ConfigError

_KEY = "ogm_option"


@dataclasses.dataclass(frozen=True)
class Option:
    """What a field declares besides its type and default. ``from_dataset``: the run takes the
    value from its dataset, so there is no flag. ``nargs`` / ``parse``: a flag that takes a list
    and ``parse`` turns into the field's value (raising ConfigError)."""

    help: str
    choices: tuple[Any, ...] | None = None
    metavar: str | tuple[str, ...] | None = None
    group: str | None = None
    from_dataset: bool = False
    nargs: str | int | None = None
    parse: Callable[[Any], Any] | None = None


def option(default: Any = dataclasses.MISSING, *, help: str,
           choices: Sequence[Any] | None = None, metavar: str | tuple[str, ...] | None = None,
           group: str | None = None, from_dataset: bool = False, nargs: str | int | None = None,
           parse: Callable[[Any], Any] | None = None,
           default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field that declares its option (see the module docstring)."""
    meta = {_KEY: Option(help=help, choices=None if choices is None else tuple(choices),
                         metavar=metavar, group=group, from_dataset=from_dataset, nargs=nargs,
                         parse=parse)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def declared(f: dataclasses.Field) -> Option | None:
    return f.metadata.get(_KEY)


def check_choices(obj: Any) -> None:
    """ConfigError for the first field of ``obj`` whose value is not one of its choices."""
    for f in dataclasses.fields(obj):
        opt = declared(f)
        if opt is not None and opt.choices is not None and getattr(obj, f.name) not in opt.choices:
            raise ConfigError(f"{f.name} {getattr(obj, f.name)!r} unknown; expected one of "
                              f"{opt.choices}")


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _nested(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _plain(tp: Any) -> tuple[Any, bool]:
    """The type inside ``X | None``, and whether None was allowed."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _default_text(f: dataclasses.Field) -> str:
    if f.default is dataclasses.MISSING:
        return ""
    value = f.default
    if value is None:
        return ""
    if isinstance(value, bool):
        value = "on" if value else "off"
    elif isinstance(value, tuple):
        value = " ".join(str(v) for v in value)
    return f" (default: {value})"


def _argument(f: dataclasses.Field, tp: Any, opt: Option, dest: str) -> tuple[list[str], dict]:
    inner, _ = _plain(tp)
    # argparse formats help with %: a literal percent sign must be doubled.
    kw: dict[str, Any] = {"dest": dest, "default": None,
                          "help": (opt.help + _default_text(f)).replace("%", "%%")}
    kw["metavar"] = opt.metavar if opt.metavar is not None else f.name.upper()
    if inner is bool:
        del kw["metavar"]
        kw["action"] = argparse.BooleanOptionalAction
    elif opt.nargs is not None:
        element = typing.get_args(inner)[0] if typing.get_origin(inner) is tuple else inner
        kw.update(nargs=opt.nargs, type=element)
    elif typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        kw.update(nargs=len(args), type=args[0])
    elif inner in (int, float, str):
        kw["type"] = inner
        if opt.choices is not None:
            kw["choices"] = opt.choices
            if opt.metavar is None:
                del kw["metavar"]
    else:
        raise TypeError(f"no command-line form for field {f.name} of type {tp}")
    return [flag(f.name)], kw


def _fields(cls: type) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(cls) if f.init]


def add_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "",
                  group: Any = None) -> None:
    """One flag per declared field of ``cls``, nested configurations included (each in an
    argument group of its field's name); a field without a declaration is a TypeError, since
    it would have no flag and no help."""
    groups: dict[str, Any] = {}
    for f, tp in _fields(cls):
        opt = declared(f)
        if opt is None:
            raise TypeError(f"{cls.__name__}.{f.name} declares no option (ogm_models.options)")
        dest = prefix + f.name
        if _nested(tp):
            add_arguments(parser, tp, dest + ".", parser.add_argument_group(f.name, opt.help))
            continue
        if opt.from_dataset:
            continue
        target = group
        if target is None and opt.group is not None:
            target = groups.get(opt.group) or groups.setdefault(
                opt.group, parser.add_argument_group(opt.group))
        flags, kw = _argument(f, tp, opt, dest)
        (target or parser).add_argument(*flags, **kw)


def given(args: argparse.Namespace, cls: type, prefix: str = "") -> dict[str, Any]:
    """The values a parsed command line set for ``cls``'s fields, as a nested dictionary of the
    configuration's own layout (only the flags that were given)."""
    out: dict[str, Any] = {}
    for f, tp in _fields(cls):
        opt = declared(f)
        dest = prefix + f.name
        if _nested(tp):
            inner = given(args, tp, dest + ".")
            if inner:
                out[f.name] = inner
            continue
        if opt is None or opt.from_dataset:
            continue
        value = getattr(args, dest, None)
        if value is None:
            continue
        out[f.name] = opt.parse(value) if opt.parse is not None else value
    return out


def required(cls: type) -> list[str]:
    """The fields of ``cls`` without a default: a run file or the command line must give them."""
    return [f.name for f in dataclasses.fields(cls) if f.init
            and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]

