"""What every ``quadrace`` command shares: the bad-input contract (a ``ConfigError`` -> one line, exit 2), small
option parsers, and options written once: a dataclass field declared with ``option_field`` carries its flag, help
and type, and ``dataclass_options`` builds the click options from the fields (``TrainConfig`` for ``train``,
``FlyArgs`` for ``fly``), as CleanRL's ``Args`` + tyro do."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import click

from quadrace import ConfigError

AERO_CHOICE = click.Choice(["nominal", "realistic"])


def friendly_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn a ``ConfigError`` (bad file/field/value) into ``error: ...`` on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return wrapper


def int_list(text: str, option: str, allow_empty: bool = False, lo: int = -(2**31), hi: int = 2**31 - 1) -> list[int]:
    """'2,5,10' -> [2, 5, 10] (empty items skipped); anything else, nothing unless ``allow_empty``, or a value
    outside [lo, hi] (the default: what a C int holds; a 60-digit number is a typo, not a size) -> ConfigError
    naming the option and the value."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"{option} must be comma-separated integers, got {text!r}") from None
    if not values and not allow_empty:
        raise ConfigError(f"{option} must name at least one integer, got {text!r}")
    for v in values:
        if not lo <= v <= hi:
            shown = str(v) if len(str(v)) <= 24 else f"an integer of {len(str(abs(v)))} digits"
            raise ConfigError(f"{option} values must be in [{lo}, {hi}], got {shown}")
    return values


class IntList(click.ParamType):
    """An option of comma-separated integers ('512,512' -> [512, 512])."""

    name = "INTS"

    def convert(self, value, param, ctx):
        if isinstance(value, list):
            return value
        try:
            return int_list(value, param.opts[0] if param else "value")
        except ConfigError as exc:
            self.fail(str(exc), param, ctx)


def argv_from_params(ctx: click.Context, skip: tuple[str, ...] = ()) -> list[str]:
    """The command line that gives the same parameters as ``ctx`` (options set to their default are left out):
    how ``train --nproc N`` hands its own arguments to the torchrun ranks."""
    argv: list[str] = []
    for p in ctx.command.params:
        value = ctx.params.get(p.name)
        if p.name in skip or value is None or value == p.default:
            continue
        if isinstance(p, click.Argument):
            argv.append(str(value))
        elif getattr(p, "is_flag", False) or isinstance(value, bool):
            if value:
                argv.append(p.opts[0])
            elif p.secondary_opts:
                argv.append(p.secondary_opts[0])
        elif getattr(p, "multiple", False):
            for v in value:
                argv += [p.opts[0], str(v)]
        elif isinstance(value, list):  # an IntList option: back to its comma form
            argv += [p.opts[0], ",".join(map(str, value))]
        else:
            argv += [p.opts[0], str(value)]
    return argv


class FiniteFloatRange(click.FloatRange):
    """``click.FloatRange`` that also refuses nan and inf (a range lets nan through: every comparison is False)."""

    def convert(self, value, param, ctx):
        v = super().convert(value, param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return v


def _named(option: str, value: str) -> str:
    return f"{option} {value!r}" if option else repr(value)


def _writable_place(path: Path, option: str, value: str) -> None:
    """The nearest existing folder above ``path`` is a folder we may write in (the rest is created)."""
    for above in path.absolute().parents:
        if above.exists():
            if not above.is_dir():
                raise ConfigError(f"{_named(option, value)}: {above} is a file, not a folder")
            if not os.access(above, os.W_OK | os.X_OK):
                raise ConfigError(f"{_named(option, value)}: cannot write in {above} (permission denied)")
            return


def check_out_folder(value: str, option: str = "--out") -> str:
    """An output folder: not an existing file, somewhere writable (ConfigError naming the option and value)."""
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{_named(option, value)} is an existing file; it must name a folder")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise ConfigError(f"{_named(option, value)}: cannot write in this folder (permission denied)")
    else:
        _writable_place(path, option, value)
    return value


def check_out_file(value: str, option: str = "--out", example: str = "out.png") -> str:
    """An output file: not an existing folder, somewhere writable (ConfigError naming the option and value)."""
    path = Path(value)
    if path.is_dir():
        raise ConfigError(f"{_named(option, value)} is a folder; it must name a file, e.g. "
                          f"{(path / example).as_posix()}")
    _writable_place(path, option, value)
    return value


class OutFolder(click.ParamType):
    """An ``--out`` folder (``check_out_folder``): refused before anything runs."""

    name = "DIR"

    def convert(self, value, param, ctx):
        try:
            return check_out_folder(value, "")  # click names the option itself
        except ConfigError as exc:
            self.fail(str(exc), param, ctx)


class OutFile(click.ParamType):
    """An ``--out`` file (``check_out_file``; ``example``: the file name the error suggests)."""

    name = "FILE"

    def __init__(self, example: str = "out.png"):
        self.example = example

    def convert(self, value, param, ctx):
        try:
            return check_out_file(value, "", self.example)
        except ConfigError as exc:
            self.fail(str(exc), param, ctx)


def option_field(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | None = None,
                 choices: Iterable[str] | None = None, type: click.ParamType | None = None,
                 metavar: str | None = None, command_line: bool = True) -> Any:
    """A dataclass field that is also a command-line option (``dataclass_options``): ``flag`` defaults to the
    field's name (``--fence-speed`` for ``fence_speed``); the click type comes from the annotation unless ``type``
    (``OutFolder()``, ...) or ``choices`` is given. ``command_line=False``: a field set by code only (documented by
    ``help``, no option). No default: a required option. A list default is copied for every instance."""
    meta = {"help": help, "flag": flag, "choices": tuple(choices) if choices else None, "type": type,
            "metavar": metavar, "command_line": command_line}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def field_flag(f: dataclasses.Field) -> str:
    """The option of a field: its ``flag`` metadata, else ``--`` + its name with dashes."""
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


def field_default(f: dataclasses.Field) -> Any:
    """A field's default (``dataclasses.MISSING``: none, a required option)."""
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


_ANNOTATION_TYPES = {"int": int, "float": float, "str": str, "list[int]": IntList()}


def _default_text(value: Any) -> str:
    if value is None:
        return "unset"
    return ",".join(map(str, value)) if isinstance(value, list) else str(value)


def _field_option(f: dataclasses.Field, unset_defaults: bool) -> Callable:
    """The ``click.option`` of one field (see ``dataclass_options``); its parameter is named after the field."""
    meta = f.metadata
    flag, default, help_text = field_flag(f), field_default(f), meta["help"] or None
    kind = str(f.type).replace("| None", "").strip()  # the annotation as written (``from __future__ import ...``)
    if unset_defaults:  # default None = not given; the field's default is shown at the end of the help
        decl = f"{flag}/--no-{flag[2:]}" if kind == "bool" else flag
        settings: dict[str, Any] = {"default": None, "help": f"{meta['help']} [{_default_text(default)}]"}
    elif kind == "bool":  # off by default: a flag; on: --x/--no-x
        if default is False:
            decl, settings = flag, {"is_flag": True, "help": help_text}
        else:
            decl, settings = f"{flag}/--no-{flag[2:]}", {"default": default, "help": help_text}
    elif default is dataclasses.MISSING:
        decl, settings = flag, {"required": True, "help": help_text}
    else:
        decl, settings = flag, {"default": default, "help": help_text}
        if default is not None:
            settings["show_default"] = True
    if kind != "bool":
        if meta.get("type") is not None:
            settings["type"] = meta["type"]
        elif meta.get("choices"):
            settings["type"] = click.Choice(meta["choices"])
        elif kind in _ANNOTATION_TYPES:
            settings["type"] = _ANNOTATION_TYPES[kind]
        else:
            raise TypeError(f"option {flag}: no click type for the annotation {f.type!r} (give option_field a type)")
    if meta.get("metavar"):
        settings["metavar"] = meta["metavar"]
    return click.option(decl, f.name, **settings)


def dataclass_options(cls: type, names: Iterable[str] | None = None, *, unset_defaults: bool = False) -> Callable:
    """A decorator adding one click option per ``option_field`` of the dataclass ``cls`` (in field order; only
    ``names`` when given, to interleave hand-written options): flag, type, choices, help and default all come from
    the field, and the command gets each value as a keyword named after the field. ``unset_defaults``: every option
    defaults to None ("not given": a config file or a resumed checkpoint is only overridden by what the command line
    names) and shows the field's default in its help, a bool becomes ``--x/--no-x``."""
    fields = [f for f in dataclasses.fields(cls) if f.metadata.get("command_line", False)]
    if names is not None:
        by_name = {f.name: f for f in fields}
        fields = [by_name[n] for n in names]

    def decorate(fn: Callable) -> Callable:
        for f in reversed(fields):
            fn = _field_option(f, unset_defaults)(fn)
        return fn

    return decorate
