"""``quadrace`` commands of the world layer: ``track show``, ``bench env`` (registered in ``cli.py``)."""

from __future__ import annotations

import json

import click

from quadrace.command_support import friendly_errors


@click.command("env")
@click.option("--drones", default=256, show_default=True, help="drones stepped together")
@click.option("--seconds", default=10.0, show_default=True, help="wall time to run")
@click.option("--model", default="realistic", show_default=True, help="aero model: nominal|realistic")
@click.option("--track", default="circle", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="print one JSON object")
@friendly_errors
def bench_env(drones: int, seconds: float, model: str, track: str, as_json: bool) -> None:
    """Control steps/s and physics steps/s of the batched env (random actions)."""
    from quadrace.bench import bench_env as run

    result = run(num_drones=drones, seconds=seconds, model=model, track=track)
    if as_json:
        click.echo(json.dumps(result))
    else:
        for k, v in result.items():
            click.echo(f"{k:>22}: {v:,.1f}" if isinstance(v, float) else f"{k:>22}: {v}")


@click.group()
def track() -> None:
    """Race tracks (built-in names or YAML files)."""


@track.command("show")
@click.argument("name")
@click.option("--out", default=None, help="PNG path (default: <name>.png)")
@friendly_errors
def track_show(name: str, out: str | None) -> None:
    """Top and side view of a track."""
    from quadrace.track import load_track
    from quadrace.track_plot import plot_track

    t = load_track(name)
    path = plot_track(t, out or f"{t.name}.png")
    click.echo(f"wrote {path} ({len(t.gates)} gates, {t.laps} lap(s))")


