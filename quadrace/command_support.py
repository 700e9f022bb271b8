"""What every ``quadrace`` command shares: the bad-input contract (a ``ConfigError`` -> one line, exit 2) and
small option parsers."""

from __future__ import annotations

import functools
import math
import os
import sys
from collections.abc import Callable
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
