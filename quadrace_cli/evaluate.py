"""``quadrace eval`` (a run, a transfer matrix, or any controller through one harness), ``quadrace replay`` and
``quadrace view``."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click

from acmpc.controller_registry import ControllerChoice, controller_help
from acmpc.eval_args import CAMERAS, EvalArgs
from acmpc.mpc_models import MODELS
from quadrace import ConfigError
from quadrace.command_support import (
    AERO_CHOICE,
    FiniteFloatRange,
    OutFile,
    argv_from_params,
    dataclass_options,
    friendly_errors,
)


def tracking_mpc_options(f):
    """``--mpc-lead / --mpc-model / --mpc-thrust-fraction / --mpc-clock / --mpc-coast``: the tracking MPC's
    settings (``quadrace eval``, ``quadrace fly``, ``quadrace study table1``). The command receives them as one
    argument, ``tracking``: a validated ``TrackingSettings``, or None when none was given (the defaults)."""

    @functools.wraps(f)
    def wrapper(*args, mpc_lead, mpc_model, mpc_thrust_fraction, mpc_clock, mpc_coast, **kwargs):
        tracking = None
        if any(v is not None for v in (mpc_lead, mpc_model, mpc_thrust_fraction, mpc_clock)) or mpc_coast:
            from acmpc.baselines.tracking_mpc import settings_from_options

            tracking = settings_from_options(mpc_lead, mpc_model, mpc_thrust_fraction, mpc_clock, mpc_coast)
        return f(*args, tracking=tracking, **kwargs)

    w = friendly_errors(wrapper)  # a bad option value is a ConfigError: error line, exit 2
    w = click.option("--mpc-coast", is_flag=True,
                     help="mpc/l1mpc: after the reference's end fly on under its last thrust and attitude (through the "
                          "finish gate) instead of holding its last point [hold]")(w)
    w = click.option("--mpc-clock", type=click.Choice(["time", "progress"]), default=None,
                     help="mpc/l1mpc: reference clock: time (the episode time, the paper's tracking) or progress "
                          "(the reference point nearest the drone: a drone that falls behind is waited for) [time]")(w)
    w = click.option("--mpc-thrust-fraction", type=float, default=None,
                     help="mpc/l1mpc: the MPC's collective thrust bound as a fraction of 4 f_max (room for the rate "
                          "loop's differential thrust with the ctbr models) [1]")(w)
    w = click.option("--mpc-model", type=click.Choice(list(MODELS)), default=None,
                     help="mpc/l1mpc: the tracking MPC's model (acmpc.dynamics; ctbr_loop = rate commands through "
                          "the world's rate loop; ctbr_lag = the same and the motors' lag) [rotor]")(w)
    return click.option("--mpc-lead", default=None, help="mpc/l1mpc: 'THRUST,RATES' (s): send the plan's input this "
                        "far ahead, a lead for the motor lag the MPC does not model, e.g. 0.033,0.01 [0,0]")(w)


@click.command("eval")
@click.argument("run", required=False)
@dataclass_options(EvalArgs, ("controller", "reference", "policy", "sb3", "sb3_normalize", "start_cube", "chunk",
                              "out_dir", "pos_drift", "gust"))
@tracking_mpc_options
@dataclass_options(EvalArgs, ("l1_unmatched_ff", "track", "episodes", "aero", "seed", "video", "video_episodes",
                              "camera", "fps", "matrix", "profile", "nproc", "as_json"))
@friendly_errors
def eval_cmd(run: str | None, tracking, **fields) -> None:
    """Deterministic evaluation of a run (or of a model-based baseline, --controller mpc|l1mpc --reference F, an
    export --policy, a Stable-Baselines3 model --sb3 M.zip --track T): success rate, lap time, speed, gates,
    crashes, smoothness, plots."""
    from acmpc.evaluate import evaluate, format_summary
    from acmpc.transfer_matrix import evaluate_matrix, format_matrix

    args = EvalArgs(**fields, run=run, tracking=tracking)
    args.validate()
    if args.nproc != 1:
        import sys

        from acmpc.launch import launch_ranks

        sys.exit(launch_ranks(args.nproc, 0, None, argv_from_params(click.get_current_context(), skip=("nproc",)),
                              command="eval"))
    if args.chunked:
        _eval_controller(args)
        return
    if args.matrix:
        r = evaluate_matrix(args.run, args.profile, episodes=args.episodes, seed=args.seed)
        click.echo(json.dumps(r, default=str) if args.as_json else format_matrix(r))
        return
    s = evaluate(args.run, track=args.track, episodes=args.episodes, aero=args.aero, seed=args.seed,
                 record=args.video_episodes if args.video else 0)
    replays = s.pop("replays", None)
    if args.video:
        s["video"] = _render_replays(replays, s["track"], args.video, args.camera, args.fps)
    click.echo(json.dumps(s) if args.as_json else format_summary(s))


def parse_gust(text: str):
    """'FX,FY,FZ@ZMIN:ZMAX' -> quadrace.sim.RegionForce (a force on drones whose altitude is in [ZMIN, ZMAX])."""
    import math

    from quadrace.sim import RegionForce

    try:
        force_s, band = text.split("@")
        force = tuple(float(v) for v in force_s.split(","))
        zmin, zmax = (float(v) for v in band.split(":"))
    except ValueError:
        raise ConfigError(f"--gust must be 'FX,FY,FZ@ZMIN:ZMAX' (N, m), got {text!r}") from None
    if len(force) != 3 or not all(math.isfinite(v) for v in (*force, zmin, zmax)) or zmin >= zmax:
        raise ConfigError(f"--gust needs 3 finite force components and ZMIN < ZMAX, got {text!r}")
    return RegionForce(force=force, box_min=(-math.inf, -math.inf, zmin), box_max=(math.inf, math.inf, zmax))


def _eval_controller(args: EvalArgs) -> None:
    """The chunked evaluation of any controller (``acmpc.evaluate.evaluate_controller``); ``args`` validated."""
    from acmpc.checkpoint import atomic_write_text
    from acmpc.evaluate import evaluate_controller, format_summary

    overrides = {"disturbances": [parse_gust(args.gust)]} if args.gust else None
    if args.pos_drift is not None:
        overrides = (overrides or {}) | {"pos_drift_range": (args.pos_drift, args.pos_drift)}
    setup, controller, run = None, args.controller, args.run
    if args.policy is not None:
        from hil.policy_rollout import exported_setup

        setup, controller = exported_setup(args.policy, args.track, args.aero, args.start_cube, overrides), "export"
    if args.sb3 is not None:
        from acmpc.sb3_policy import sb3_setup

        setup, controller = sb3_setup(args.sb3, args.track, args.aero, args.start_cube, overrides,
                                      args.sb3_normalize), "sb3"
    if controller is None:  # a run: its own agent
        from acmpc.checkpoint import load_checkpoint

        controller = load_checkpoint(run)["config"].get("agent", "acmpc")  # TrainConfig.agent default
    l1 = None
    if args.l1_unmatched_ff:
        from acmpc.baselines.l1_adaptive import L1Settings

        l1 = L1Settings(unmatched_ff=True)
    from acmpc.distributed import init_from_env, shutdown

    ctx = init_from_env()
    s = evaluate_controller(controller, run=run, reference=args.reference, track=args.track, episodes=args.episodes,
                            aero=args.aero, seed=args.seed, start_cube=args.start_cube, chunk=args.chunk,
                            out=args.out_dir, progress=not args.as_json, env_overrides=overrides, ctx=ctx,
                            setup=setup, tracking=args.tracking, l1=l1)
    shutdown(ctx)
    if s is None:  # a rank other than 0: its chunks went to rank 0
        return
    if args.gust:
        s["gust"] = args.gust
    folder = Path(args.out_dir) if args.out_dir else (Path(run) if run else None)
    if folder is not None:
        atomic_write_text(folder / f"eval_{controller}.json", json.dumps(s, indent=1, default=str))
    if args.as_json:
        click.echo(json.dumps(s, default=str))
        return
    s["run"] = run or args.reference or args.policy or args.sb3
    click.echo(format_summary(s))
    click.echo(f"  controller     {controller}: {s['controller_ms_per_step']:.2f} ms per control step for "
               f"{s['batch_size']} drones; {s['wall_s']:.1f} s in all (start cube {s['start_cube']} m)")


def _render_replays(replays, track_name: str, out: str, camera: str, fps: float, drone: str = "4s",
                    width: int = 640, height: int = 480) -> str:
    """Render replays to a video file (``quadrace.render.render_video``); prints the rendering speed."""
    from quadrace.render import render_video

    n, wall = render_video(replays, track_name, out, camera, fps, drone, width, height)
    click.echo(f"video: {out} ({n} frames, {n / fps:.1f} s at {fps:g} fps; rendered and encoded at "
               f"{n / max(wall, 1e-9):.1f} frames/s)", err=True)
    return out


@click.command()
@click.argument("source")
@click.option("--out", type=OutFile("replay.mp4"), required=True, help="video file: .mp4 (imageio-ffmpeg) or .gif")
@click.option("--camera", type=click.Choice(CAMERAS), default="chase", show_default=True)
@click.option("--fps", type=FiniteFloatRange(0.0, 1000.0, min_open=True), default=50.0, show_default=True)
@click.option("--episodes", type=click.IntRange(1, 64), default=1, show_default=True,
              help="run folders: deterministic episodes to roll out and show one after another")
@click.option("--model", "aero", type=AERO_CHOICE, default=None, help="run folders: simulator [the run's]")
@click.option("--track", "track_name", default=None,
              help="the track (run folders: the run's; replay files: the recorded one; flight logs: required)")
@click.option("--size", default="640x480", show_default=True, help="WIDTHxHEIGHT in pixels")
@click.option("--save-states", default=None, help="also write the replayed states to this .npz")
@friendly_errors
def replay(source: str, out: str, camera: str, fps: float, episodes: int, aero: str | None,
           track_name: str | None, size: str, save_states: str | None) -> None:
    """Render a video of a run (rolls out deterministic episodes), a shipped policy or export (flown in our world
    by the controller fly flies; --model, default realistic), a replay file (eval --video
    --save-states), a flight log (flight.npz) or PX4's ULog of a flight (px4.ulg, its own estimate): recorded
    states only, no physics drift. Needs MUJOCO_GL=egl on a headless machine."""
    from hil.flight_log import load_recorded
    from quadrace.render import replay_track, save_replays

    try:
        width, height = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size must be WIDTHxHEIGHT, got {size!r}") from None
    src = Path(source)
    if src.is_dir():
        from acmpc.evaluate import evaluate

        s = evaluate(src, track=track_name, episodes=episodes, aero=aero, plots=False, record=episodes)
        replays, track_name = s.pop("replays"), s["track"]
        click.echo(f"rolled out {episodes} episode(s): success {100 * s['success_rate']:.0f} %", err=True)
    elif src.suffix == ".qpol" or (not src.exists() and "/" not in source and "." not in source):
        from hil.policy_rollout import fly_policy_in_world  # a shipped policy's name or an export file

        replays, track_name = fly_policy_in_world(source, track=track_name, model=aero or "realistic",
                                                  episodes=episodes)
        ok = sum(r.crash is None and r.lap_time is not None for r in replays)
        click.echo(f"flew {source} in our world ({aero or 'realistic'}): {ok}/{episodes} episode(s) finished",
                   err=True)
    elif src.suffix in (".npz", ".ulg") and src.exists():
        replays = load_recorded(src)
        track_name = track_name or (replay_track(src) if src.suffix == ".npz" else None)
        if track_name is None:
            raise ConfigError(f"{src} is a flight log and does not name its track: pass --track")
    else:
        raise ConfigError(f"replay source {source!r}: expected a run folder, a shipped policy's name, an export "
                          "(.qpol), a replay .npz, a flight.npz or PX4's ULog of a flight (.ulg)")
    if save_states:
        save_replays(save_states, replays, track_name)
    _render_replays(replays, track_name, out, camera, fps, width=width, height=height)


@click.command()
@click.option("--track", "track_name", default=None, help="the track [circle; with --policy: the run's]")
@click.option("--policy", "run", default=None, help="a run folder, a shipped policy's name or an export (.qpol): "
              "it flies live (keys: docs in --help)")
@click.option("--controller", type=ControllerChoice(), default=None,
              help="which controller flies (default: the run's): " + controller_help())
@click.option("--reference", default=None, help="mpc/l1mpc: the reference to track (quadrace plan TRACK --out F)")
@click.option("--model", "aero", type=AERO_CHOICE, default=None, help="simulator [the run's / nominal]")
@click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=0, show_default=True,
              help="start of episode k: seed + k")
@friendly_errors
def view(track_name: str | None, run: str | None, controller: str | None, reference: str | None, aero: str | None,
         seed: int) -> None:
    """The MuJoCo viewer on a track (needs a display); with --policy RUN (or --controller mpc --reference F) a
    controller flies one drone live in real time.

    \b
    Keys: space pause/resume, backspace or R new episode, + / - speed x2 / /2.
    """
    if run is None and controller is None and reference is None:
        from quadrace.viewer import view_track

        view_track(track_name or "circle")
        return
    from acmpc.evaluate import controller_setup
    from acmpc.live_view import LiveSession, run_viewer

    if run is not None and not Path(run).is_dir() and controller is None:  # a shipped policy or an export
        from hil.policy_rollout import exported_setup

        setup, controller = exported_setup(run, track_name, aero), "export"
    else:
        if controller is None:
            if run is None:
                raise ConfigError("--reference needs --controller mpc or l1mpc")
            from acmpc.checkpoint import load_checkpoint

            controller = load_checkpoint(run)["config"].get("agent", "acmpc")  # TrainConfig.agent default
        setup = controller_setup(controller, run=run, reference=reference, track=track_name, aero=aero)
    session = LiveSession(setup.env(1, seed), setup.controller, seed=seed, echo=click.echo)
    click.echo(f"{controller} on '{setup.track}' ({setup.model}); space pause, backspace new episode, +/- speed")
    run_viewer(session)
