"""What every ``quadrace`` command shares: the bad-input contract (a ``ConfigError`` -> one line, exit 2) and
small option parsers."""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable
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


def int_list(text: str, option: str, allow_empty: bool = False) -> list[int]:
    """'2,5,10' -> [2, 5, 10] (empty items skipped); anything else, or nothing unless ``allow_empty``, ->
    ConfigError naming the option and the value."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"{option} must be comma-separated integers, got {text!r}") from None
    if not values and not allow_empty:
        raise ConfigError(f"{option} must name at least one integer, got {text!r}")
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
