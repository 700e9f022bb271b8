"""``quadrace study ...`` (the paper's experiments) and ``quadrace plan`` (time-optimal references)."""

from __future__ import annotations

import json

import click

from quadrace import ConfigError
from quadrace.command_support import FiniteFloatRange, OutFile, OutFolder, argv_from_params, friendly_errors, int_list
from quadrace_cli.evaluate import tracking_mpc_options


def _agent_runs(runs: tuple[str, ...]) -> dict[str, str]:
    """--run AGENT=RUN (repeatable, one per agent) -> {agent: folder} (the study checks agents and folders)."""
    parsed = _agent_run_lists(runs)
    twice = {a: f for a, f in parsed.items() if len(f) > 1}
    if twice:
        raise ConfigError(f"this study takes one run per agent, got several: {twice}")
    return {a: f[0] for a, f in parsed.items()}


def _agent_run_lists(runs: tuple[str, ...]) -> dict[str, list[str]]:
    """--run AGENT=RUN, repeatable also per agent (its seeds) -> {agent: [folders]}."""
    parsed: dict[str, list[str]] = {}
    for r in runs:
        agent, sep, folder = r.partition("=")
        if not sep:
            raise ConfigError(f"--run must be AGENT=RUN (e.g. acmpc=runs/NAME), got {r!r}")
        parsed.setdefault(agent, []).append(folder)
    return parsed


def _cell_runs(runs: tuple[str, ...]) -> dict[tuple[str, str], list[str]]:
    """--run AGENT:TRACK=RUN, repeatable per cell (its seeds) -> {(agent, track): [folders]}."""
    parsed: dict[tuple[str, str], list[str]] = {}
    for r in runs:
        try:
            left, folder = r.split("=", 1)
            agent, track = left.split(":")
        except ValueError:
            raise ConfigError(f"--run must be AGENT:TRACK=RUN, got {r!r}") from None
        parsed.setdefault((agent, track), []).append(folder)
    return parsed


def _quick_out(out: str, name: str) -> str:
    """``--quick`` writes beside the full study, not over it (a quick table has other settings)."""
    return f"runs/study_{name}_quick" if out == f"runs/study_{name}" else out


QUICK_HELP = "seconds-scale check of the machinery, not the science: "


@click.group()
def study() -> None:
    """The paper's experiments as commands (tables land in their --out folder; docs/results.md quotes them)."""


@study.command("table1")
@click.option("--out", type=OutFolder(), default=None,
              help="[runs/study_table1_paper; --protocol nominal: runs/study_table1]")
@click.option("--protocol", type=click.Choice(["paper", "nominal"]), default="paper", show_default=True,
              help="paper: realistic world, several seeds per learned cell, gust in +x, -x, +y, -y, AC-MPC - AC-MLP "
              "difference with its 95 % interval; nominal: nominal world, one run per cell, gust +x")
@click.option("--run", "runs", multiple=True, metavar="AGENT:TRACK=RUN",
              help="a learned controller's run folder, e.g. acmpc:horizontal=runs/h_mpc (repeat per cell; paper "
              "protocol: repeat per seed, runs trained on the nominal world from a 1 m start cube)")
@click.option("--gust-directions", default=None, help="paper protocol: comma-separated gust directions "
              "[+x,-x,+y,-y]")
@click.option("--allow-off-protocol-runs", is_flag=True, help="paper protocol: fly learned runs trained on another "
              "world, start cube or track too (the table names them)")
@click.option("--episodes", type=click.IntRange(1, 10_000_000), default=10_000, show_default=True,
              help="starts per cell (the paper: 10,000)")
@click.option("--start-cube", type=FiniteFloatRange(0.0, 1000.0), default=3.0, show_default=True,
              help="m, side of the start cube (the paper: 3 m)")
@click.option("--thrust-margin", default=0.8, show_default=True, help="of the MPC baselines' reference")
@click.option("--rate-margin", default=0.8, show_default=True)
@click.option("--gate-tol", default=0.05, show_default=True)
@click.option("--only", default=None, help="comma-separated controllers to run (acmlp,mpc,l1mpc,acmpc)")
@click.option("--chunk", type=click.IntRange(1, 100_000), default=1024, show_default=True)
@click.option("--fresh", is_flag=True, help="start over even if --out holds a Table I with other settings")
@click.option("--nproc", type=int, default=1, show_default=True,
              help="ranks on this machine (torchrun): each cell's chunks of starts split over them, same table")
@tracking_mpc_options
@click.option("--l1-unmatched-ff", is_flag=True, help="L1-MPC in mode B (docs/baselines.md) [mode A]")
@click.option("--quick", is_flag=True, help=QUICK_HELP + "2 starts per cell, 8 planner nodes per segment "
              "[--out runs/study_table1_paper_quick; --protocol nominal: runs/study_table1_quick]")
@friendly_errors
def study_table1(out: str | None, protocol: str, runs: tuple[str, ...], gust_directions: str | None,
                 allow_off_protocol_runs: bool, episodes: int, start_cube: float, thrust_margin: float,
                 rate_margin: float, gate_tol: float, only: str | None, chunk: int, fresh: bool, nproc: int,
                 tracking, l1_unmatched_ff: bool, quick: bool) -> None:
    """Table I: success rate and speed of AC-MLP, MPC, L1-MPC, AC-MPC on Horizontal, Vertical, Vertical + gust.

    The tracking options set both model-based rows (an --out holds one setting: a new one needs its own --out).
    An --out holds one protocol (its settings); a killed study resumes with the same command, and a seed added
    later (one more --run) flies only its own cells."""
    import os
    import sys

    from acmpc.studies.table1 import run_table1

    if nproc != 1:
        from acmpc.launch import launch_ranks

        argv = argv_from_params(click.get_current_context(), skip=("nproc",))
        sys.exit(launch_ranks(nproc, 0, None, ["table1", *argv], command="study"))
    ctx = None
    if "LOCAL_RANK" in os.environ:  # a torchrun rank of `study table1 --nproc N`
        from acmpc.distributed import init_from_env

        ctx = init_from_env()

    name = "table1" if protocol == "nominal" else "table1_paper"  # (the nominal protocol's folder as it was)
    out = out or f"runs/study_{name}"
    parsed = _cell_runs(runs)
    if protocol == "nominal":
        if allow_off_protocol_runs:
            raise ConfigError("--allow-off-protocol-runs is a --protocol paper option")
        several = {f"{a}:{t}": f for (a, t), f in parsed.items() if len(f) > 1}
        if several:
            raise ConfigError(f"--protocol nominal takes one --run per cell, got several: {several}")
    directions = None
    if gust_directions is not None:
        directions = [d.strip() for d in gust_directions.split(",") if d.strip()]
        if protocol == "nominal":
            raise ConfigError("--gust-directions is a --protocol paper option (the nominal protocol: +x)")
    from acmpc.baselines.l1_adaptive import L1Settings

    nodes = 20
    if quick:
        out, episodes, chunk, nodes = _quick_out(out, name), 2, 2, 8
    res = run_table1(out, parsed, episodes=episodes, start_cube=start_cube, thrust_margin=thrust_margin,
                     rate_margin=rate_margin, gate_tol=gate_tol, chunk=chunk, nodes=nodes,
                     only=only.split(",") if only else None, fresh=fresh, log=click.echo, ctx=ctx,
                     tracking=tracking, l1=L1Settings(unmatched_ff=True) if l1_unmatched_ff else None,
                     protocol=protocol, gust_directions=directions, allow_off_protocol=allow_off_protocol_runs)
    if ctx is not None:
        from acmpc.distributed import shutdown

        shutdown(ctx)
    if res is None:
        return
    click.echo(res["markdown"])
    click.echo(f"written: {out}/table1.json, {out}/table1.md")


@study.command("timing")
@click.option("--out", type=OutFolder(), default="runs/study_timing", show_default=True)
@click.option("--horizons", default="2,5,10,50", show_default=True, help="AC-MPC horizons for the inference times")
@click.option("--train-horizons", default="2,5,10", show_default=True, help="AC-MPC horizons for samples/s")
@click.option("--steps", type=click.IntRange(1, 10_000_000), default=300, show_default=True,
              help="inference steps timed per agent")
@click.option("--train-iterations", type=click.IntRange(1, 100_000), default=3, show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN", help="also time a trained policy (acmpc=RUN)")
@click.option("--curves", "curves", multiple=True, metavar="STUDY_JSON:ARM",
              help="also the training wall time and samples to --level training success of a saved learning-curve "
              "arm, per seed (e.g. docs/results_data/cost_3seeds_4M.json:diag; repeatable)")
@click.option("--level", type=FiniteFloatRange(0, 1, min_open=True), default=0.9, show_default=True,
              help="training success rate for --curves")
@click.option("--quick", is_flag=True, help=QUICK_HELP + "N = 2 only, 5 inference steps, AC-MLP's samples/s from "
              "1 iteration [--out runs/study_timing_quick]")
@friendly_errors
def study_timing(out: str, horizons: str, train_horizons: str, steps: int, train_iterations: int,
                 runs: tuple[str, ...], curves: tuple[str, ...], level: float, quick: bool) -> None:
    """Inference step time and training samples/s, AC-MLP vs AC-MPC N = 2, 5, 10, 50, next to the paper's."""
    from acmpc.studies.timing import run_timing

    if quick:
        out, horizons, steps, train_horizons, train_iterations = _quick_out(out, "timing"), "2", 5, "", 1
    hs = int_list(horizons, "--horizons", allow_empty=True, lo=2, hi=1000)
    ths = int_list(train_horizons, "--train-horizons", allow_empty=True, lo=2, hi=1000)
    parsed = _agent_runs(runs)
    pairs = []
    for c in curves:
        src, sep, arm = c.rpartition(":")
        if not sep or not src or not arm:
            raise ConfigError(f"--curves must be STUDY_JSON:ARM (e.g. docs/results_data/cost_3seeds_4M.json:diag)"
                              f", got {c!r}")
        pairs.append((src, arm))
    res = run_timing(out, hs, steps=steps, train_horizons=ths, train_iterations=train_iterations, runs=parsed,
                     curves=pairs, level=level, log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/timing.json, {out}/timing.md")


@study.command("parameters")
@click.option("--out", type=OutFolder(), default="runs/study_parameters", show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN",
              help="acmpc=RUN and/or acmlp=RUN (one track); repeat an agent for its seeds (mean and spread)")
@click.option("--episodes", type=click.IntRange(1, 1_000_000), default=64, show_default=True,
              help="episodes per point (the paper: 64)")
@click.option("--only", default=None, help="comma-separated parameters (mass,inertia_xy,rate_limits)")
@click.option("--quick", is_flag=True, help=QUICK_HELP + "2 episodes per point, each parameter's two ends "
              "[--out runs/study_parameters_quick]")
@friendly_errors
def study_parameters(out: str, runs: tuple[str, ...], episodes: int, only: str | None, quick: bool) -> None:
    """Success of nominal-trained policies vs mass (to +36 %), XY inertia (+-80 %) and body-rate limits (+-40 %)."""
    from acmpc.studies.parameters import SWEEPS, run_parameters

    parsed = _agent_run_lists(runs)
    sweeps = SWEEPS
    if only:
        unknown = [p for p in only.split(",") if p not in SWEEPS]
        if unknown:
            raise ConfigError(f"unknown parameters {unknown} (known: {', '.join(SWEEPS)})")
        sweeps = {p: SWEEPS[p] for p in only.split(",")}
    if quick:
        out, episodes = _quick_out(out, "parameters"), 2
        sweeps = {p: [v[0], v[-1]] for p, v in sweeps.items()}
    res = run_parameters(out, parsed, episodes=episodes, sweeps=sweeps, log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/parameters.json, parameters.md, " + ", ".join(res["png"]))


@study.command("laptimes")
@click.option("--out", type=OutFolder(), default="runs/study_laptimes", show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN",
              help="acmpc=RUN and/or acmlp=RUN; repeat an agent for its seeds (a mean row per agent)")
@click.option("--episodes", type=click.IntRange(1, 1_000_000), default=64, show_default=True)
@click.option("--start-cube", type=FiniteFloatRange(0.0, 1000.0), default=0.5, show_default=True,
              help="m (the paper: 0.5)")
@click.option("--quick", is_flag=True, help=QUICK_HELP + "2 episodes per cell, no planner reference lap "
              "[--out runs/study_laptimes_quick]")
@friendly_errors
def study_laptimes(out: str, runs: tuple[str, ...], episodes: int, start_cube: float, quick: bool) -> None:
    """Lap time and success on the nominal and realistic worlds, next to the paper's SplitS numbers."""
    from acmpc.studies.laptimes import run_laptimes

    if quick:
        out, episodes = _quick_out(out, "laptimes"), 2
    parsed = _agent_run_lists(runs)
    res = run_laptimes(out, parsed, episodes=episodes, start_cube=start_cube, reference_lap=not quick,
                       log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/laptimes.json, {out}/laptimes.md")


@click.command()
@click.argument("track_name", metavar="TRACK")
@click.option("--out", type=OutFile("reference.npz"), default=None,
              help="reference file (.npz) [runs/references/<track>_<settings>.npz]")
@click.option("--thrust-margin", type=float, default=1.0, show_default=True,
              help="fraction of the rotor thrust limit the plan may use")
@click.option("--rate-margin", type=float, default=1.0, show_default=True,
              help="fraction of the body-rate limits the plan may use")
@click.option("--nodes", type=click.IntRange(2, 200), default=20, show_default=True,
              help="nodes per segment (one segment per gate)")
@click.option("--gate-tol", type=float, default=0.3, show_default=True,
              help="m: each segment ends within this distance of its gate's centre")
@click.option("--mode", type=click.Choice(["segments", "cpc"]), default="segments", show_default=True,
              help="segments: a duration per gate (fast); cpc: progress variables, gates passed at any node (slow)")
@click.option("--drone", default="4s", show_default=True)
@click.option("--periodic", is_flag=True, help="a flying lap: from the last gate through every gate back to it, "
              "ending in the state it started in (segments mode)")
@click.option("--force", is_flag=True, help="plan again even if --out holds a plan with the same settings")
@click.option("--show", "show_png", type=OutFile("plan.png"), default=None,
              help="also plot the plan (top/side view, speed, thrust, rates)")
@click.option("--bound", is_flag=True, help="also solve the point-mass lower bound and print it")
@click.option("--json", "as_json", is_flag=True)
@friendly_errors
def plan(track_name: str, out: str | None, thrust_margin: float, rate_margin: float, nodes: int, gate_tol: float,
         mode: str, drone: str, periodic: bool, force: bool, show_png: str | None, bound: bool, as_json: bool) -> None:
    """Time-optimal reference through TRACK's gates (full rotor model, CasADi + IPOPT): quadrace[baselines]."""
    from acmpc.baselines.plan_files import plan_cached, plot_reference
    from acmpc.baselines.planner import PlanSettings
    from acmpc.baselines.point_mass import point_mass_bound
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    settings = PlanSettings(mode=mode, nodes=nodes, thrust_margin=thrust_margin, rate_margin=rate_margin,
                            gate_tol=gate_tol, periodic=periodic).validate()
    trk, drn = load_track(track_name), load_drone(drone)
    ref, path, cached = plan_cached(trk, drn, settings, out, force=force)
    m = dict(ref.meta)
    m["file"], m["cached"] = str(path), cached
    if bound:
        b = point_mass_bound(trk, drn, settings)
        m["point_mass_lap_time"], m["point_mass_solve_time_s"] = b["lap_time"], b["solve_time_s"]
    if show_png:
        m["png"] = str(plot_reference(ref, trk, show_png))
    if as_json:
        click.echo(json.dumps(m, default=str))
        return
    click.echo(f"plan of '{trk.name}' ({'cached' if cached else 'solved'}): lap {m['lap_time']:.3f} s, "
               f"peak speed {m['peak_speed']:.1f} m/s, segments {[round(t, 3) for t in m['segment_times']]}")
    click.echo(f"  IPOPT {m['ipopt_status']}, {m['ipopt_iterations']} iterations, {m['solve_time_s']:.2f} s; "
               f"thrust margin {thrust_margin}, rate margin {rate_margin}, {nodes} nodes/segment, gate tol "
               f"{gate_tol} m")
    if bound:
        click.echo(f"  point-mass bound: {m['point_mass_lap_time']:.3f} s ({m['point_mass_solve_time_s']:.2f} s)")
    click.echo(f"  written: {path}" + (f", {m['png']}" if show_png else ""))



@study.command("hessian")
@click.option("--out", type=OutFolder(), default="runs/study_hessian", show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN",
              help="acmpc=RUN (required: its cost map is the target), acmlp=RUN (adds the AC-MLP critic control)")
@click.option("--samples", type=click.IntRange(1, 10**8), default=2**16, show_default=True,
              help="control steps recorded (the design: 2^19)")
@click.option("--drones", type=click.IntRange(1, 65536), default=64, show_default=True)
@click.option("--random-critics", type=click.IntRange(0, 10_000), default=5, show_default=True,
              help="untrained-critic controls")
@click.option("--shuffles", type=click.IntRange(0, 10**6), default=200, show_default=True,
              help="shuffled-label permutations")
@click.option("--boot", type=click.IntRange(1, 10**6), default=1000, show_default=True,
              help="episode-block bootstrap resamples")
@click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=0, show_default=True)
@click.option("--quick", is_flag=True, help="minutes-scale check: 4,096 steps, 2 untrained critics, 20 shuffles, "
              "100 bootstrap resamples [--out runs/study_hessian_quick]")
@click.option("--fresh", is_flag=True, help="start over even if --out holds a Hessian study with other settings")
@friendly_errors
def study_hessian(out: str, runs: tuple[str, ...], samples: int, drones: int, random_critics: int, shuffles: int,
                  boot: int, seed: int, quick: bool, fresh: bool) -> None:
    """Does the critic's Hessian w.r.t. position/velocity predict the learned (scale-free, log) cost weights?"""
    from acmpc.studies.hessian import run_hessian

    if quick:
        out, samples, random_critics, shuffles, boot = _quick_out(out, "hessian"), 4096, 2, 20, 100
    res = run_hessian(out, _agent_runs(runs), samples=samples, drones=drones, seed=seed,
                      random_critics=random_critics, shuffles=shuffles, boot=boot, fresh=fresh, log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/hessian.json, {out}/hessian.md")


def _curves_command(name: str):
    from acmpc.studies.curves import STUDIES

    arms = ", ".join(STUDIES[name])

    @study.command(name)
    @click.option("--out", type=OutFolder(), default=f"runs/study_{name}", show_default=True)
    @click.option("--config", "config_file", default="circle_quick", show_default=True,
                  help="base TrainConfig every arm changes: a built-in config's name (configs/<name>.yaml) or a "
                  "YAML path")
    @click.option("--seeds", default="0,1,2", show_default=True, help="seeds per arm (>= 3 for a spread)")
    @click.option("--jobs", type=click.IntRange(1, 1024), default=1, show_default=True,
                  help="runs trained in parallel (one torch thread each)")
    @click.option("--only", default=None, help=f"comma-separated arms ({arms})")
    @click.option("--iterations", type=click.IntRange(1, 100_000), default=None,
                  help="training iterations per run [the config's] (a shorter budget for every arm)")
    @click.option("--quick", is_flag=True, help=QUICK_HELP + "hover, tiny networks, 2 iterations per run "
                  f"[--out runs/study_{name}_quick]")
    @click.option("--reuse", "reuse", multiple=True, type=click.Path(exists=True, file_okay=False),
                  help="another study's (or multi-seed job's) folder: its finished runs of an arm's exact config "
                  "and seed are copied in instead of trained again (repeatable; the table names each copy)")
    @click.option("--from-json", "from_json", multiple=True, type=click.Path(exists=True, dir_okay=False),
                  help="a saved study JSON (docs/results_data/*.json): the table and figure are rebuilt from its "
                  "arms of the same config and seeds, nothing trains (repeatable; arms of other studies count)")
    @friendly_errors
    def command(out: str, config_file: str, seeds: str, jobs: int, only: str | None, iterations: int | None,
                quick: bool, reuse: tuple[str, ...], from_json: tuple[str, ...]) -> None:
        import dataclasses

        from acmpc.config import TrainConfig
        from acmpc.studies.curves import run_curves

        if quick:
            out = _quick_out(out, name)
        base = TrainConfig.from_yaml(config_file)
        if iterations is not None:
            base = dataclasses.replace(base, iterations=iterations)
        res = run_curves(name, out, base, int_list(seeds, "--seeds", lo=0, hi=2**32 - 1), jobs=jobs, quick=quick,
                         only=only.split(",") if only else None, reuse=list(reuse), from_json=list(from_json),
                         log=click.echo)
        click.echo(res["markdown"])
        click.echo(f"written: {out}/{name}.json, {name}.md, {name}.png")

    command.__doc__ = {"cost": "Learning curves of the diagonal, Cholesky and full cost maps (AC-MPC).",
                       "mpve": "Learning curves with and without MPVE at GAE lambda 0.5 / 0.8 / 0.95 (AC-MPC).",
                       "exploration": "Learning curves over the initial log-std, AC-MLP and AC-MPC."}[name]
    return command


for _name in ("cost", "mpve", "exploration"):
    _curves_command(_name)
