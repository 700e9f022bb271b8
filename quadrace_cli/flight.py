"""``quadrace fly``, ``quadrace export`` and ``quadrace bench policy``: flight and policy export commands."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from acmpc.controller_registry import ControllerChoice, controller_help
from hil.fly_args import FlyArgs
from quadrace import ConfigError
from quadrace.command_support import FiniteFloatRange, OutFile, OutFolder, dataclass_options, friendly_errors
from quadrace_cli.evaluate import tracking_mpc_options


def fly_options(*names: str):
    """``FlyArgs``' options (``hil/fly_args.py``: flag, help, type and default of each field), in groups around
    the options that are the command's own."""
    return dataclass_options(FlyArgs, names)


@click.command("policy")
@click.argument("policy_file")
@click.option("--steps", type=click.IntRange(1, 10_000_000), default=500, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@friendly_errors
def bench_policy_cmd(policy_file: str, steps: int, as_json: bool) -> None:
    """Per-step latency (mean, p99) of an exported policy on one core."""
    from hil.bench import bench_policy

    result = bench_policy(policy_file, steps=steps)
    click.echo(json.dumps(result) if as_json else "\n".join(f"{k:>18}: {v}" for k, v in result.items()))


@click.command("export")
@click.argument("run")
@click.option("--out", type=OutFile("policy.qpol"), required=True,
              help="output file, e.g. policy.qpol (data only: manifest + weights, docs/hil.md)")
@click.option("--card", is_flag=True, help="also write OUT's .json card (what it was trained on, the run's "
              "eval_matrix.json): a shipped policy in assets/policies/ has one")
@friendly_errors
def export_cmd(run: str, out: str, card: bool) -> None:
    """Export a trained run (runs/NAME) to one file for flight (weights, normalization, drone, track, scaling)."""
    from hil.export import export_run
    from hil.policy_card import card_matrix, write_card

    if card:
        card_matrix(run)  # refused before anything is written
    click.echo(f"wrote {export_run(run, out)}")
    if card:
        click.echo(f"wrote {write_card(out, run)}")


@click.command()
@fly_options("hil", "policy")
@click.option("--controller", type=ControllerChoice("reference"), default=None,
              help="fly a model-based baseline on --reference instead of --policy: " + controller_help("reference"))
@click.option("--reference", default=None, help="with --controller: the reference (quadrace plan TRACK --out F)")
@tracking_mpc_options
@fly_options("track", "drone", "connect", "mocap", "state_source", "px4_build", "sitl_ekf2", "model", "laps",
             "max_tilt_deg", "max_speed", "force_ending", "other_track")
@click.option("--restore", is_flag=True, help="only put back the PX4 parameters a killed flight left changed "
              "(its restore file), then exit")
@fly_options("dry_run", "keep_logs", "video", "operator", "no_px4_fence", "fence_speed", "yes", "out")
@friendly_errors
def fly(controller: str | None, reference: str | None, tracking, restore: bool, **fields) -> None:
    """Fly a policy through PX4 offboard (body rates + collective thrust). See docs/hil.md.

    \b
    quadrace fly --hil px4-sitl --px4-build ~/PX4-Autopilot/build/px4_sitl_default
    quadrace fly --hil px4-sih --policy policy.qpol
    quadrace fly --hil real --connect serial:///dev/ttyACM0:921600 --mocap vicon://192.168.1.10 --state mocap
    Exit code 0: all gates, no crash, no safety trigger; 1: flown but not clean; 2: bad input or refused.
    """
    from hil.flight_target import TargetError  # PX4's refusals (OffboardError) and lost links (LinkError) too
    from hil.fly import fly as run_flight

    if (controller is None) != (reference is None):
        raise ConfigError("--controller mpc|l1mpc and --reference go together")
    policy = fields.pop("policy")
    if controller is not None:
        policy = f"reference:{reference}:{controller}"
    elif tracking is not None:
        raise ConfigError("--mpc-model / --mpc-lead / --mpc-thrust-fraction / --mpc-clock / --mpc-coast need "
                          "--controller mpc|l1mpc")
    fields["yes"] = fields["yes"] or fields["hil"] != "real"  # the checklist is confirmed on a real vehicle only
    args = FlyArgs(**fields, policy=policy, tracking=tracking)
    if restore:
        from hil.fly import restore_params

        try:
            restore_params(args, echo=click.echo)
        except TargetError as exc:
            click.echo(f"error: {exc}", err=True)
            sys.exit(2)
        return
    try:
        r = run_flight(args, echo=click.echo)
    except TargetError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    laps_txt = ", ".join(f"{t:.2f} s" for t in r.lap_times) or "-"
    click.echo(f"gates passed {r.gates_passed}/{r.gates_total}, laps {laps_txt}, crash {'YES' if r.crashed else 'no'}"
               f", trigger {r.trigger or '-'}, landed {r.landed}")
    if r.gate_clearance:
        click.echo(f"gate clearance (true crossings, m to the opening's edge): min {r.gate_clearance['min']:.2f}, "
                   f"mean {r.gate_clearance['mean']:.2f}; max tilt {r.max_tilt_deg} deg; limits {r.limits}")
    click.echo(f"hover thrust {r.hover_thrust} (theory {r.hover_thrust_theory:.4f}); files: {r.files}")
    if r.loop_period_ms:
        click.echo("control loop period mean {mean:.2f} ms, p99 {p99:.2f} ms, max {max:.2f} ms".format(
            **r.loop_period_ms))
    if r.policy_ms:
        iters = f", mean iterations {r.mpc_iters_mean:.2f}" if r.mpc_iters_mean is not None else ""
        click.echo("policy step mean {mean:.3f} ms, p99 {p99:.3f} ms, max {max:.3f} ms; ".format(**r.policy_ms)
                   + f"MPC failures {r.mpc_failures}, unconverged {r.mpc_unconverged}{iters}")
    if r.smoothness:
        click.echo("race-phase commands: |d rate| {rate_delta_mean:.3f} rad/s per tick, rates above 5 Hz "
                   "{rate_hf_rms:.3f} rad/s RMS".format(**r.smoothness))
    if r.hold_error_m:
        click.echo("hover hold error |p - target|: mean {mean:.3f} m, max {max:.3f} m, final {final:.3f} m, "
                   "second half mean {second_half_mean:.3f} m / max {second_half_max:.3f} m".format(**r.hold_error_m))
    sys.exit(0 if r.ok or args.dry_run else 1)



@click.command("fly-check")
@click.option("--px4-build", required=True, envvar="QUADRACE_PX4_BUILD", help="PX4 SITL build folder (bin/px4, etc/)")
@click.option("--policy", "policies", multiple=True, help="shipped name or .qpol (repeatable); default: every shipped")
@click.option("--state", "states", multiple=True, type=click.Choice(["mocap", "px4"]),
              help="state source(s) to fly each policy on (repeatable); default: both")
@click.option("--repeats", default=1, show_default=True, type=click.IntRange(1, 20))
@click.option("--endings", default="", show_default=True, metavar="KIND,...",
              help="also force these endings (tilt, fence, abort, link) in the race, one flight each per track")
@click.option("--ending-at", default=2.0, show_default=True, type=FiniteFloatRange(0.0, 60.0),
              help="race time (s) of the forced endings")
@fly_options("sitl_ekf2")
@click.option("--out", type=OutFolder(), required=True,
              help="folder: one sub-folder per flight, table.md, flights.json")
@friendly_errors
def fly_check_cmd(px4_build: str, policies: tuple[str, ...], states: tuple[str, ...], repeats: int, endings: str,
                  ending_at: float, sitl_ekf2: str, out: str) -> None:
    """Fly policies on PX4 SITL with the default `fly` command, one at a time, and tabulate every flight:
    gates, lap (simulation clock) against the card's, gate clearance, tilt, ending, landing, PX4 failsafes."""
    from hil.fly_check import STATES, fly_check, plan_flights
    from hil.shipped import resolve, shipped

    names = list(policies) or list(shipped())
    for p in names:
        resolve(p)  # an unknown name is refused before anything flies
    kinds = tuple(k for k in endings.split(",") if k)
    try:
        flights = plan_flights(names, tuple(states) or STATES, repeats, kinds, ending_at)
    except ValueError as exc:
        raise ConfigError(f"--endings: {exc}") from None
    rows = fly_check(flights, px4_build, out, echo=click.echo, sitl_ekf2=sitl_ekf2)
    click.echo(Path(out, "table.md").read_text())
    sys.exit(0 if all(r["pass"] for r in rows) else 1)
