"""quadrace command line: click commands only (parse, call one library function, print).

Every command turns a ``quadrace.ConfigError`` (bad file/field/value) into a clear message and exit code 2.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any

import click

from quadrace import ConfigError


def _friendly_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except ConfigError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)

    return wrapper


@click.group()
@click.version_option(package_name="quadrace")
def main() -> None:
    """quadrace: train agile quadrotor racing policies with AC-MPC in MuJoCo and fly them on PX4."""


# --------------------------------------------------------------------------------------------- bench
@main.group()
def bench() -> None:
    """Benchmarks of the hot paths (print numbers; --json for machines)."""


@bench.command("env")
@click.option("--drones", default=256, show_default=True, help="drones stepped together")
@click.option("--seconds", default=10.0, show_default=True, help="wall time to run")
@click.option("--model", default="realistic", show_default=True, help="aero model: nominal|realistic")
@click.option("--track", default="circle", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="print one JSON object")
@_friendly_errors
def bench_env(drones: int, seconds: float, model: str, track: str, as_json: bool) -> None:
    """Control steps/s and physics steps/s of the batched env (random actions)."""
    from quadrace.bench import bench_env as run

    result = run(num_drones=drones, seconds=seconds, model=model, track=track)
    if as_json:
        click.echo(json.dumps(result))
    else:
        for k, v in result.items():
            click.echo(f"{k:>22}: {v:,.1f}" if isinstance(v, float) else f"{k:>22}: {v}")


@bench.command("mpc")
@click.option("--model", default="rotor", show_default=True, help="MPC dynamics: rotor|ctbr")
@click.option("--horizons", default="2,5,10", show_default=True)
@click.option("--batches", default="1,64,1024", show_default=True)
@click.option("--json", "as_json", is_flag=True)
@_friendly_errors
def bench_mpc(model: str, horizons: str, batches: str, as_json: bool) -> None:
    """Forward and forward+backward time of the differentiable MPC vs mpc.pytorch's table."""
    from acmpc.bench import mpc_bench

    try:
        hs = [int(h) for h in horizons.split(",")]
        bs = [int(b) for b in batches.split(",")]
    except ValueError:
        raise ConfigError(f"--horizons/--batches must be comma-separated integers, got {horizons!r}, {batches!r}")
    mpc_bench(model=model, horizons=hs, batches=bs, as_json=as_json)


# --------------------------------------------------------------------------------------------- tracks
@main.group()
def track() -> None:
    """Race tracks (built-in names or YAML files)."""


@track.command("show")
@click.argument("name")
@click.option("--out", default=None, help="PNG path (default: <name>.png)")
@_friendly_errors
def track_show(name: str, out: str | None) -> None:
    """Top and side view of a track."""
    from quadrace.track import load_track
    from quadrace.track_plot import plot_track

    t = load_track(name)
    path = plot_track(t, out or f"{t.name}.png")
    click.echo(f"wrote {path} ({len(t.gates)} gates, {t.laps} lap(s))")


@main.command()
@click.option("--track", "track_name", default="circle", show_default=True)
@_friendly_errors
def view(track_name: str) -> None:
    """Open the MuJoCo viewer on a track (needs a display)."""
    from quadrace.viewer import view_track

    view_track(track_name)


if __name__ == "__main__":
    main()
