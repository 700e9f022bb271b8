"""What every ``quadrace`` command shares: the bad-input contract (a ``ConfigError`` -> one line, exit 2) and
small option parsers."""

from __future__ import annotations

import functools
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
