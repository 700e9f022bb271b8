"""``quadrace track show``, ``quadrace bench env`` and ``quadrace aero``: the world's commands."""

from __future__ import annotations

import json

import click

from quadrace.command_support import FiniteFloatRange, OutFile, friendly_errors


@click.command("env")
@click.option("--drones", type=click.IntRange(1, 65536), default=256, show_default=True, help="drones stepped together")
@click.option("--seconds", type=FiniteFloatRange(0.0, 86400.0, min_open=True), default=10.0, show_default=True,
              help="wall time to run")
@click.option("--model", default="realistic", show_default=True, help="aero model: nominal|realistic")
@click.option("--track", default="circle", show_default=True)
@click.option("--numpy-step", is_flag=True, help="the world's numpy substep even where its C++ one is built")
@click.option("--json", "as_json", is_flag=True, help="print one JSON object")
@friendly_errors
def bench_env(drones: int, seconds: float, model: str, track: str, numpy_step: bool, as_json: bool) -> None:
    """Control steps/s and physics steps/s of the batched env (random actions), beside mj_step alone on the same
    model in the same run (ratio_to_mujoco: the env's world steps/s over MuJoCo's; the two take turns)."""
    from quadrace import substep
    from quadrace.bench import bench_env as run

    if numpy_step:
        substep.core = None  # every Substeps made from here on (this process) runs numpy
    result = run(num_drones=drones, seconds=seconds, model=model, track=track)
    if as_json:
        click.echo(json.dumps(result))
    else:
        for k, v in result.items():
            text = f"{v:.3f}" if k == "ratio_to_mujoco" else f"{v:,.1f}" if isinstance(v, float) else v
            click.echo(f"{k:>30}: {text}")


@click.group()
def track() -> None:
    """Race tracks (built-in names or YAML files)."""


@track.command("show")
@click.argument("name")
@click.option("--out", type=OutFile("track.png"), default=None, help="PNG path (default: <name>.png)")
@friendly_errors
def track_show(name: str, out: str | None) -> None:
    """Top and side view of a track."""
    from quadrace.track import load_track
    from quadrace.track_plot import plot_track

    t = load_track(name)
    path = plot_track(t, out or f"{t.name}.png")
    click.echo(f"wrote {path} ({len(t.gates)} gates, {t.laps} lap(s))")




@click.command("aero")
@click.option("--drone", default="4s", show_default=True, help="drone name or YAML path")
@click.option("--plot", "png", default=None, help="also write the figure (thrust ratio curves, trimmed flight)")
@click.option("--json", "as_json", is_flag=True, help="print one JSON object")
@friendly_errors
def aero(drone: str, png: str | None, as_json: bool) -> None:
    """What the realistic rotor model does: thrust ratio vs climb / edgewise speed, trimmed level flight, top
    level-flight speed (docs/aero.md)."""
    import numpy as np

    from quadrace.aero_curves import plot, thrust_ratio_curves, top_level_speed, trim_level_flight
    from quadrace.drone import load_drone

    d = load_drone(drone)
    speeds = np.array([0.0, 2.0, 5.0, 10.0, 15.0, 20.0, 25.0])
    curves = thrust_ratio_curves(d, speeds)
    trims = [trim_level_flight(d, float(v)) for v in speeds]
    out = {"drone": d.name, "speeds": speeds.tolist(), **{k: v.tolist() for k, v in curves.items() if k != "speed"},
           "trim": [t.__dict__ for t in trims], "top_level_speed": top_level_speed(d)}
    if png:
        plot(d, png)
        out["png"] = png
    if as_json:
        click.echo(json.dumps(out))
        return
    click.echo(f"{d.name}: T / (k Omega_h^2) at the hover rotor speed")
    click.echo(f"{'speed m/s':>10} {'climb':>7} {'descent':>8} {'edgewise':>9}")
    for i, v in enumerate(speeds):
        click.echo(f"{v:>10.0f} {curves['climb'][i]:>7.3f} {curves['descent'][i]:>8.3f} {curves['edgewise'][i]:>9.3f}")
    click.echo("trimmed level flight (realistic):")
    click.echo(f"{'speed m/s':>10} {'tilt deg':>9} {'Omega rad/s':>12} {'T/(k Omega^2)':>14}")
    for t in trims:
        click.echo(f"{t.speed:>10.0f} {t.tilt_deg:>9.1f} {t.omega:>12.0f} {t.thrust_ratio:>14.3f}")
    click.echo(f"top level-flight speed: {out['top_level_speed']:.1f} m/s (motor limit {d.omega_max:.0f} rad/s)")
    if png:
        click.echo(f"written: {png}")
