"""quadrace command line: click commands only (parse, call one library function, print).

Every command turns a ``quadrace.ConfigError`` (bad file/field/value) into a clear message and exit code 2.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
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
        raise ConfigError(
            f"--horizons/--batches must be comma-separated integers, got {horizons!r}, {batches!r}") from None
    mpc_bench(model=model, horizons=hs, batches=bs, as_json=as_json)


@bench.command("tracking")
@click.option("--reference", default=None, help="reference file (quadrace plan) [a hover reference on 'hover']")
@click.option("--controller", type=click.Choice(["mpc", "l1mpc"]), default="mpc", show_default=True)
@click.option("--batches", default="1,64,1024", show_default=True, help="drones flown together")
@click.option("--json", "as_json", is_flag=True)
@_friendly_errors
def bench_tracking(reference: str | None, controller: str, batches: str, as_json: bool) -> None:
    """Time per control step of the tracking MPC / L1-MPC, flying B drones in the world (one episode each)."""
    from acmpc.baselines.reference import Reference
    from acmpc.evaluate import evaluate_controller
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    try:
        bs = [int(b) for b in batches.split(",")]
    except ValueError:
        raise ConfigError(f"--batches must be comma-separated integers, got {batches!r}") from None
    if reference is None:
        import tempfile

        reference = str(Path(tempfile.mkdtemp()) / "hover.npz")
        Reference.hover(load_track("hover"), load_drone("4s"), duration=5.0).save(reference)
    rows = []
    for b in bs:
        s = evaluate_controller(controller, reference=reference, episodes=b, chunk=b, plots=False)
        rows.append({"controller": controller, "batch": b, "ms_per_step": s["controller_ms_per_step"],
                     "us_per_drone_step": 1e3 * s["controller_ms_per_step"] / b, "success_rate": s["success_rate"],
                     "track": s["track"]})
    if as_json:
        click.echo(json.dumps(rows))
        return
    for r in rows:
        click.echo(f"{r['controller']:>6} on {r['track']}: B = {r['batch']:>5}: {r['ms_per_step']:8.2f} ms per control "
                   f"step ({r['us_per_drone_step']:.0f} us per drone), success {100 * r['success_rate']:.0f} %")


# --------------------------------------------------------------------------------------------- studies
def _agent_runs(runs: tuple[str, ...]) -> dict[str, str]:
    """--run AGENT=RUN (repeatable) -> {agent: folder} (the study checks agents and folders)."""
    parsed = {}
    for r in runs:
        agent, sep, folder = r.partition("=")
        if not sep:
            raise ConfigError(f"--run must be AGENT=RUN (e.g. acmpc=runs/NAME), got {r!r}")
        parsed[agent] = folder
    return parsed


@main.group()
def study() -> None:
    """The paper's experiments as commands (tables land in their --out folder; docs/results.md quotes them)."""


@study.command("table1")
@click.option("--out", default="runs/study_table1", show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT:TRACK=RUN",
              help="a learned controller's run folder, e.g. acmpc:horizontal=runs/h_mpc (repeat per cell)")
@click.option("--episodes", default=10_000, show_default=True, help="starts per cell (the paper: 10,000)")
@click.option("--start-cube", default=3.0, show_default=True, help="m, side of the start cube (the paper: 3 m)")
@click.option("--thrust-margin", default=0.8, show_default=True, help="of the MPC baselines' reference")
@click.option("--rate-margin", default=0.8, show_default=True)
@click.option("--gate-tol", default=0.05, show_default=True)
@click.option("--only", default=None, help="comma-separated controllers to run (acmlp,mpc,l1mpc,acmpc)")
@click.option("--chunk", default=1024, show_default=True)
@click.option("--fresh", is_flag=True, help="start over even if --out holds a Table I with other settings")
@_friendly_errors
def study_table1(out: str, runs: tuple[str, ...], episodes: int, start_cube: float, thrust_margin: float,
                 rate_margin: float, gate_tol: float, only: str | None, chunk: int, fresh: bool) -> None:
    """Table I: success rate and speed of AC-MLP, MPC, L1-MPC, AC-MPC on Horizontal, Vertical, Vertical + gust."""
    from acmpc.studies.table1 import run_table1

    parsed = {}
    for r in runs:
        try:
            left, folder = r.split("=", 1)
            agent, track = left.split(":")
        except ValueError:
            raise ConfigError(f"--run must be AGENT:TRACK=RUN, got {r!r}") from None
        parsed[(agent, track)] = folder
    res = run_table1(out, parsed, episodes=episodes, start_cube=start_cube, thrust_margin=thrust_margin,
                     rate_margin=rate_margin, gate_tol=gate_tol, chunk=chunk,
                     only=only.split(",") if only else None, fresh=fresh, log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/table1.json, {out}/table1.md")


@study.command("timing")
@click.option("--out", default="runs/study_timing", show_default=True)
@click.option("--horizons", default="2,5,10,50", show_default=True, help="AC-MPC horizons for the inference times")
@click.option("--train-horizons", default="2,5,10", show_default=True, help="AC-MPC horizons for samples/s")
@click.option("--steps", default=300, show_default=True, help="inference steps timed per agent")
@click.option("--train-iterations", default=3, show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN", help="also time a trained policy (acmpc=RUN)")
@_friendly_errors
def study_timing(out: str, horizons: str, train_horizons: str, steps: int, train_iterations: int,
                 runs: tuple[str, ...]) -> None:
    """Inference step time and training samples/s, AC-MLP vs AC-MPC N = 2, 5, 10, 50, next to the paper's."""
    from acmpc.studies.timing import run_timing

    try:
        hs = [int(h) for h in horizons.split(",") if h]
        ths = [int(h) for h in train_horizons.split(",") if h]
    except ValueError:
        raise ConfigError(f"--horizons must be comma-separated integers, got {horizons!r}") from None
    parsed = _agent_runs(runs)
    res = run_timing(out, hs, steps=steps, train_horizons=ths, train_iterations=train_iterations, runs=parsed,
                     log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/timing.json, {out}/timing.md")


@study.command("parameters")
@click.option("--out", default="runs/study_parameters", show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN", help="acmpc=RUN and/or acmlp=RUN (one track)")
@click.option("--episodes", default=64, show_default=True, help="episodes per point (the paper: 64)")
@click.option("--only", default=None, help="comma-separated parameters (mass,inertia_xy,rate_limits)")
@_friendly_errors
def study_parameters(out: str, runs: tuple[str, ...], episodes: int, only: str | None) -> None:
    """Success of nominal-trained policies vs mass (to +36 %), XY inertia (+-80 %) and body-rate limits (+-40 %)."""
    from acmpc.studies.parameters import SWEEPS, run_parameters

    parsed = _agent_runs(runs)
    sweeps = SWEEPS
    if only:
        unknown = [p for p in only.split(",") if p not in SWEEPS]
        if unknown:
            raise ConfigError(f"unknown parameters {unknown} (known: {', '.join(SWEEPS)})")
        sweeps = {p: SWEEPS[p] for p in only.split(",")}
    res = run_parameters(out, parsed, episodes=episodes, sweeps=sweeps, log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/parameters.json, parameters.md, " + ", ".join(res["png"]))


@study.command("laptimes")
@click.option("--out", default="runs/study_laptimes", show_default=True)
@click.option("--run", "runs", multiple=True, metavar="AGENT=RUN", help="acmpc=RUN and/or acmlp=RUN")
@click.option("--episodes", default=64, show_default=True)
@click.option("--start-cube", default=0.5, show_default=True, help="m (the paper: 0.5)")
@_friendly_errors
def study_laptimes(out: str, runs: tuple[str, ...], episodes: int, start_cube: float) -> None:
    """Lap time and success on the nominal and realistic worlds, next to the paper's SplitS numbers."""
    from acmpc.studies.laptimes import run_laptimes

    parsed = _agent_runs(runs)
    res = run_laptimes(out, parsed, episodes=episodes, start_cube=start_cube, log=click.echo)
    click.echo(res["markdown"])
    click.echo(f"written: {out}/laptimes.json, {out}/laptimes.md")


# --------------------------------------------------------------------------------------------- training
AGENT_CHOICE = click.Choice(["acmpc", "acmlp"])
COST_CHOICE = click.Choice(["diag", "cholesky", "full"])
MPC_CHOICE = click.Choice(["rotor", "ctbr"])
AERO_CHOICE = click.Choice(["nominal", "realistic"])


@main.command()
@click.option("--track", default=None, help="track name or YAML path [circle]")
@click.option("--agent", type=AGENT_CHOICE, default=None, help="actor [acmpc]")
@click.option("--horizon", type=int, default=None, help="MPC horizon N >= 2 [2]")
@click.option("--mpc-model", type=MPC_CHOICE, default=None, help="MPC dynamics [rotor]")
@click.option("--cost", type=COST_CHOICE, default=None, help="cost-map parameterization [diag]")
@click.option("--mpve/--no-mpve", default=None, help="model-predictive value expansion in the critic loss")
@click.option("--mpve-weight", type=float, default=None)
@click.option("--gae-lambda", type=float, default=None)
@click.option("--aero-model", type=AERO_CHOICE, default=None, help="training simulator [nominal]")
@click.option("--drones", type=int, default=None, help="parallel drones [100]")
@click.option("--samples", type=int, default=None, help="total environment samples")
@click.option("--iterations", type=int, default=None, help="PPO iterations (overrides --samples)")
@click.option("--n-steps", type=int, default=None, help="steps per drone per iteration [250]")
@click.option("--minibatch", type=int, default=None, help="minibatch size [25000]")
@click.option("--epochs", type=int, default=None, help="epochs per iteration [10]")
@click.option("--hidden", default=None, help="hidden sizes, e.g. 512,512")
@click.option("--seed", type=int, default=None)
@click.option("--out", default=None, help="run folder [runs/<track>_<agent>_s<seed>]")
@click.option("--resume", default=None, help="continue the run in this folder from its last checkpoint")
@click.option("--config", "config_file", default=None, help="YAML file of TrainConfig fields")
@click.option("--eval-episodes", type=int, default=None, help="episodes of the final eval [64]; 0 = skip")
@click.option("--threads", type=int, default=None,
              help="torch intra-op threads [1]; 0 = torch default (all cores: faster on an idle machine, "
                   "collapses on a shared one)")
@click.option("--gate-start-prob", type=float, default=None,
              help="curriculum: fraction of resets started before a random gate [0]")
@click.option("--squash", type=click.Choice(["tanh", "clip", "tanh_mean"]), default=None,
              help="action distribution (acmpc/distributions.py) [tanh]")
@click.option("--randomize", default=None, help="plant randomization profile (assets/randomization/<name>.yaml "
              "or a path), redrawn per drone at every reset; needs the profile's --aero-model")
@click.option("--action-rate-penalty", type=float, default=None,
              help="smoothness term: reward -= w * |normalized action change|^2 per step [0]")
@click.option("--seeds", default=None, help="train one run per seed, e.g. 0,1,2, into OUT/s<seed> and report "
              "the spread (OUT/seeds.md); re-run to resume")
@click.option("--jobs", type=int, default=1, show_default=True, help="with --seeds: seeds trained in parallel "
              "processes (one torch thread each)")
@_friendly_errors
def train(track, agent, horizon, mpc_model, cost, mpve, mpve_weight, gae_lambda, aero_model, drones, samples,
          iterations, n_steps, minibatch, epochs, hidden, seed, out, resume, config_file, eval_episodes,
          threads, gate_start_prob, squash, randomize, action_rate_penalty, seeds, jobs) -> None:
    """Train an AC-MPC or AC-MLP racing policy with PPO (progress bar, TensorBoard, atomic checkpoints)."""
    from acmpc.config import TrainConfig
    from acmpc.evaluate import config_with_overrides, evaluate, format_summary
    from acmpc.ppo import Trainer, TrainingDiverged

    base = TrainConfig.from_yaml(config_file) if config_file else TrainConfig()
    hidden_list = None
    if hidden:
        try:
            hidden_list = [int(h) for h in hidden.split(",")]
        except ValueError:
            raise ConfigError(f"--hidden must be comma-separated integers, got {hidden!r}") from None
    flags = dict(
        track=track, agent=agent, horizon=horizon, mpc_model=mpc_model, cost=cost, mpve=mpve,
        mpve_weight=mpve_weight, gae_lambda=gae_lambda, aero_model=aero_model, drones=drones, total_samples=samples,
        iterations=iterations, n_steps=n_steps, minibatch_size=minibatch, epochs=epochs, hidden=hidden_list,
        seed=seed, eval_episodes=eval_episodes, threads=threads, gate_start_prob=gate_start_prob, squash=squash,
        randomize=randomize, action_rate_penalty=action_rate_penalty)
    cfg = config_with_overrides(base, **flags)
    asked = {k: v for k, v in flags.items() if v is not None}  # what a resume must honour or refuse
    if resume and config_file:
        raise ConfigError("--resume takes its settings from the checkpoint; --config cannot be combined with it")
    if seeds is not None:
        _train_seeds(cfg, seeds, out, resume, jobs)
        return
    if resume:
        if not Path(resume).is_dir():
            raise ConfigError(f"--resume: run folder not found: {resume}")
        run_dir = resume
    else:
        run_dir = out or f"runs/{Path_stem(cfg.track)}_{cfg.agent}_s{cfg.seed}"
    trainer = Trainer(cfg, run_dir, resume=bool(resume), changes=asked if resume else None)
    cfg = trainer.cfg
    click.echo(f"training {cfg.agent} on '{cfg.track}' ({cfg.aero_model}): {cfg.num_iterations} iterations x "
               f"{cfg.samples_per_iteration} samples, {cfg.drones} drones -> {run_dir}")
    finished_before = bool(resume) and trainer.iteration >= cfg.num_iterations
    try:
        trainer.train()
    except TrainingDiverged as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    last = trainer.history[-1] if trainer.history else {}
    if last:
        click.echo(f"done: {trainer.samples} samples, last iteration {last['samples_per_s']:.0f} samples/s, "
                   f"success {last['success_rate']:.2f}, return {last['return']:.2f}")
    if cfg.eval_episodes and finished_before and Path(run_dir, "eval.json").exists():
        click.echo(f"the run was already complete; its eval is {run_dir}/eval.json (re-run it with `quadrace eval`)")
    elif cfg.eval_episodes:
        from acmpc.checkpoint import atomic_write_text

        summary = evaluate(run_dir, episodes=cfg.eval_episodes)
        atomic_write_text(f"{run_dir}/eval.json", json.dumps(summary, indent=1))
        click.echo(format_summary(summary))


def _train_seeds(cfg, seeds: str, out: str | None, resume: str | None, jobs: int) -> None:
    from acmpc.seeds import format_table, train_seeds

    try:
        seed_list = [int(s) for s in seeds.split(",")]
    except ValueError:
        raise ConfigError(f"--seeds must be comma-separated integers, got {seeds!r}") from None
    if len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
        raise ConfigError(f"--seeds must be distinct non-negative integers, got {seeds!r}")
    if jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {jobs}")
    if resume:
        raise ConfigError("--seeds resumes by itself: run the same command with the same --out again")
    folder = out or f"runs/{Path_stem(cfg.track)}_{cfg.agent}_seeds"
    click.echo(f"training {cfg.agent} on '{cfg.track}' for seeds {seed_list} ({jobs} at a time) -> {folder}")
    result = train_seeds(cfg, seed_list, folder, jobs=jobs)
    click.echo(format_table(result))
    click.echo(f"written: {folder}/seeds.md, {folder}/seeds.json")


def Path_stem(track: str) -> str:
    from pathlib import Path

    return Path(track).stem


@main.command("eval")
@click.argument("run", required=False)
@click.option("--controller", type=click.Choice(["acmpc", "acmlp", "mpc", "l1mpc"]), default=None,
              help="which controller flies: a trained run (acmpc/acmlp, default: the run's) or a model-based "
              "baseline on --reference (mpc: tracking MPC, l1mpc: tracking MPC + L1 adaptive thrust)")
@click.option("--reference", default=None, help="mpc/l1mpc: the reference to track (quadrace plan TRACK --out F)")
@click.option("--start-cube", type=float, default=None, help="side (m) of the start-position cube [the run's / 1]")
@click.option("--chunk", type=click.IntRange(1, 100_000), default=1024, show_default=True,
              help="--controller: drones flown together (10,000 episodes run as ceil(10,000 / chunk) batches)")
@click.option("--out", "out_dir", default=None, help="--controller: folder for plots and eval.json [the run's]")
@click.option("--gust", default=None, help="--controller: a world-frame force region 'FX,FY,FZ@ZMIN:ZMAX' (N, m) on "
              "every drone, e.g. the paper's vertical-track gust '11.5,0,0@8:10'")
@click.option("--track", default=None, help="evaluate on another track (same task type)")
@click.option("--episodes", default=64, show_default=True)
@click.option("--model", "aero", type=AERO_CHOICE, default=None, help="simulator [the run's]")
@click.option("--seed", default=12345, show_default=True)
@click.option("--video", default=None, help="also render the first --video-episodes episodes to this .mp4/.gif")
@click.option("--video-episodes", type=click.IntRange(1, 64), default=2, show_default=True)
@click.option("--camera", type=click.Choice(["chase", "top", "fpv", "gate"]), default="chase", show_default=True)
@click.option("--fps", type=float, default=50.0, show_default=True, help="video frame rate")
@click.option("--matrix", is_flag=True, help="transfer matrix: the same starts on nominal, realistic, realistic + "
              "40 ms latency and plants drawn from --profile; writes eval_matrix.json / .png")
@click.option("--profile", default="transfer", show_default=True,
              help="randomization profile of the matrix (assets/randomization/<name>.yaml or a path)")
@click.option("--json", "as_json", is_flag=True)
@_friendly_errors
def eval_cmd(run: str | None, controller: str | None, reference: str | None, start_cube: float | None, chunk: int,
             out_dir: str | None, gust: str | None, track: str | None, episodes: int, aero: str | None, seed: int,
             video: str | None, video_episodes: int, camera: str, fps: float, matrix: bool, profile: str,
             as_json: bool) -> None:
    """Deterministic evaluation of a run (or of a model-based baseline, --controller mpc|l1mpc --reference F):
    success rate, lap time, speed, gates, crashes, smoothness, plots."""
    from acmpc.evaluate import evaluate, format_summary
    from acmpc.transfer_matrix import evaluate_matrix, format_matrix

    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if controller is not None or reference is not None or start_cube is not None or gust is not None:
        _eval_controller(run, controller, reference, start_cube, chunk, out_dir, gust, track, episodes, aero, seed,
                         video, matrix, as_json)
        return
    if run is None:
        raise ConfigError("give a run folder, or --controller mpc|l1mpc --reference ref.npz")
    if matrix:
        if track or aero:
            raise ConfigError("--matrix chooses the models itself and uses the run's track; drop --track/--model")
        r = evaluate_matrix(run, profile, episodes=episodes, seed=seed)
        click.echo(json.dumps(r, default=str) if as_json else format_matrix(r))
        return
    s = evaluate(run, track=track, episodes=episodes, aero=aero, seed=seed, record=video_episodes if video else 0)
    replays = s.pop("replays", None)
    if video:
        s["video"] = _render_replays(replays, s["track"], video, camera, fps)
    click.echo(json.dumps(s) if as_json else format_summary(s))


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


def _eval_controller(run, controller, reference, start_cube, chunk, out_dir, gust, track, episodes, aero, seed,
                     video, matrix, as_json) -> None:
    from acmpc.checkpoint import atomic_write_text
    from acmpc.evaluate import evaluate_controller, format_summary

    if video or matrix:
        raise ConfigError("--video and --matrix work on a run folder alone (without --controller/--reference/"
                          "--start-cube)")
    if controller is None:
        if run is None:
            raise ConfigError("--reference needs --controller mpc or l1mpc")
        from acmpc.checkpoint import load_checkpoint

        controller = load_checkpoint(run)["config"]["agent"]
    if controller in ("mpc", "l1mpc") and run is not None:
        raise ConfigError(f"--controller {controller} flies a reference, not a run: drop '{run}'")
    overrides = {"disturbances": [parse_gust(gust)]} if gust else None
    s = evaluate_controller(controller, run=run, reference=reference, track=track, episodes=episodes, aero=aero,
                            seed=seed, start_cube=start_cube, chunk=chunk, out=out_dir, progress=not as_json,
                            env_overrides=overrides)
    if gust:
        s["gust"] = gust
    folder = Path(out_dir) if out_dir else (Path(run) if run else None)
    if folder is not None:
        atomic_write_text(folder / f"eval_{controller}.json", json.dumps(s, indent=1, default=str))
    if as_json:
        click.echo(json.dumps(s, default=str))
        return
    s["run"] = run or reference
    click.echo(format_summary(s))
    click.echo(f"  controller     {controller}: {s['controller_ms_per_step']:.2f} ms per control step for "
               f"{s['batch_size']} drones; {s['wall_s']:.1f} s in all (start cube {s['start_cube']} m)")


@main.command()
@click.argument("track_name", metavar="TRACK")
@click.option("--out", default=None, help="reference file (.npz) [runs/references/<track>_<settings>.npz]")
@click.option("--thrust-margin", type=float, default=1.0, show_default=True,
              help="fraction of the rotor thrust limit the plan may use")
@click.option("--rate-margin", type=float, default=1.0, show_default=True,
              help="fraction of the body-rate limits the plan may use")
@click.option("--nodes", type=int, default=20, show_default=True, help="nodes per segment (one segment per gate)")
@click.option("--gate-tol", type=float, default=0.3, show_default=True,
              help="m: each segment ends within this distance of its gate's centre")
@click.option("--mode", type=click.Choice(["segments", "cpc"]), default="segments", show_default=True,
              help="segments: a duration per gate (fast); cpc: progress variables, gates passed at any node (slow)")
@click.option("--drone", default="4s", show_default=True)
@click.option("--force", is_flag=True, help="plan again even if --out holds a plan with the same settings")
@click.option("--show", "show_png", default=None, help="also plot the plan (top/side view, speed, thrust, rates)")
@click.option("--bound", is_flag=True, help="also solve the point-mass lower bound and print it")
@click.option("--json", "as_json", is_flag=True)
@_friendly_errors
def plan(track_name: str, out: str | None, thrust_margin: float, rate_margin: float, nodes: int, gate_tol: float,
         mode: str, drone: str, force: bool, show_png: str | None, bound: bool, as_json: bool) -> None:
    """Time-optimal reference through TRACK's gates (full rotor model, CasADi + IPOPT): quadrace[baselines]."""
    from acmpc.baselines.plan_files import plan_cached, plot_reference
    from acmpc.baselines.planner import PlanSettings, point_mass_bound
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    settings = PlanSettings(mode=mode, nodes=nodes, thrust_margin=thrust_margin, rate_margin=rate_margin,
                            gate_tol=gate_tol).validate()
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


def _render_replays(replays, track_name: str, out: str, camera: str, fps: float, drone: str = "4s",
                    width: int = 640, height: int = 480) -> str:
    """Render replays to a video file (quadrace.render); prints the rendering speed."""
    import time

    from quadrace.drone import load_drone
    from quadrace.render import TrackRenderer, frames, write_video
    from quadrace.track import load_track

    if not (0 < fps <= 120):
        raise ConfigError(f"--fps must be in (0, 120], got {fps}")
    track = load_track(track_name)
    renderer = TrackRenderer(load_drone(drone), track, width, height)
    t0 = time.perf_counter()
    n = write_video(out, frames(renderer, replays, camera, fps), fps)
    wall = time.perf_counter() - t0
    click.echo(f"video: {out} ({n} frames, {n / fps:.1f} s at {fps:g} fps; rendered and encoded at "
               f"{n / max(wall, 1e-9):.1f} frames/s)", err=True)
    return out


@main.command()
@click.argument("source")
@click.option("--out", required=True, help="video file: .mp4 (imageio-ffmpeg) or .gif")
@click.option("--camera", type=click.Choice(["chase", "top", "fpv", "gate"]), default="chase", show_default=True)
@click.option("--fps", type=float, default=50.0, show_default=True)
@click.option("--episodes", type=click.IntRange(1, 64), default=1, show_default=True,
              help="run folders: deterministic episodes to roll out and show one after another")
@click.option("--model", "aero", type=AERO_CHOICE, default=None, help="run folders: simulator [the run's]")
@click.option("--track", "track_name", default=None,
              help="the track (run folders: the run's; replay files: the recorded one; flight logs: required)")
@click.option("--size", default="640x480", show_default=True, help="WIDTHxHEIGHT in pixels")
@click.option("--save-states", default=None, help="also write the replayed states to this .npz")
@_friendly_errors
def replay(source: str, out: str, camera: str, fps: float, episodes: int, aero: str | None,
           track_name: str | None, size: str, save_states: str | None) -> None:
    """Render a video of a run (rolls out deterministic episodes), a replay file (eval --video --save-states) or a
    flight log (flight.npz): recorded states only, no physics drift. Needs MUJOCO_GL=egl on a headless machine."""
    from quadrace.render import load_replays, replay_track, save_replays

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
    elif src.suffix == ".npz" and src.exists():
        replays = load_replays(src)
        track_name = track_name or replay_track(src)
        if track_name is None:
            raise ConfigError(f"{src} is a flight log and does not name its track: pass --track")
    else:
        raise ConfigError(f"replay source {source!r}: expected a run folder, a replay .npz or a flight.npz")
    if save_states:
        save_replays(save_states, replays, track_name)
    _render_replays(replays, track_name, out, camera, fps, width=width, height=height)


@bench.command("train")
@click.option("--agent", type=click.Choice(["acmpc", "acmlp", "both"]), default="both", show_default=True)
@click.option("--track", default="circle", show_default=True)
@click.option("--drones", default=100, show_default=True)
@click.option("--iterations", default=2, show_default=True)
@click.option("--n-steps", default=50, show_default=True)
@click.option("--hidden", default="512,512", show_default=True, help="network sizes (the paper's by default)")
@click.option("--json", "as_json", is_flag=True)
@_friendly_errors
def bench_train(agent: str, track: str, drones: int, iterations: int, n_steps: int, hidden: str,
                as_json: bool) -> None:
    """Training samples/s (rollout + PPO update, paper hyperparameters) of AC-MPC and/or AC-MLP."""
    from acmpc.bench_train import bench_train as run

    try:
        sizes = [int(h) for h in hidden.split(",")]
    except ValueError:
        raise ConfigError(f"--hidden must be comma-separated integers, got {hidden!r}") from None
    rows = run(["acmpc", "acmlp"] if agent == "both" else [agent], track, drones, iterations, n_steps, hidden=sizes)
    if as_json:
        click.echo(json.dumps(rows))
        return
    for r in rows:
        click.echo(f"{r['agent']:>6}: {r['samples_per_s']:8.0f} samples/s  (rollout {r['rollout_s']:.2f} s, "
                   f"update {r['update_s']:.2f} s per {r['samples_per_iteration']} samples)")
    if len(rows) == 2:
        click.echo(f"AC-MPC time per sample = {rows[1]['samples_per_s'] / rows[0]['samples_per_s']:.2f} x AC-MLP's")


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


# --------------------------------------------------------------------------------------------- flight (hil)
@bench.command("policy")
@click.argument("policy_file")
@click.option("--steps", default=500, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@_friendly_errors
def bench_policy_cmd(policy_file: str, steps: int, as_json: bool) -> None:
    """Per-step latency (mean, p99) of an exported policy on one core."""
    from hil.bench import bench_policy

    result = bench_policy(policy_file, steps=steps)
    click.echo(json.dumps(result) if as_json else "\n".join(f"{k:>18}: {v}" for k, v in result.items()))


@main.command("export")
@click.argument("run")
@click.option("--out", required=True, help="output file, e.g. policy.qpol (data only: manifest + weights, docs/hil.md)")
@_friendly_errors
def export_cmd(run: str, out: str) -> None:
    """Export a trained run (runs/NAME) to one file for flight (weights, normalization, drone, track, scaling)."""
    from hil.export import export_run

    click.echo(f"wrote {export_run(run, out)}")


@main.group()
def checkpoint() -> None:
    """Checkpoint files (data only since 2026-12-16: see acmpc/checkpoint.py)."""


@checkpoint.command("upgrade")
@click.argument("run")
@click.option("--trust", is_flag=True, help="I trust this file: unpickling an old checkpoint can run code from it")
@_friendly_errors
def checkpoint_upgrade(run: str, trust: bool) -> None:
    """Convert a schema-1 checkpoint (written before 2026-12-16) to the data-only schema 2 (old file kept .v1)."""
    from acmpc.checkpoint import upgrade_checkpoint

    backup = upgrade_checkpoint(run, trust)
    click.echo(f"upgraded {run} (old file kept as {backup})")


@main.command()
@click.option("--hil", "hil_target", required=True, type=click.Choice(["px4-sitl", "px4-sih", "real"]),
              help="px4-sitl: our MuJoCo world is PX4's lockstep simulator (TCP 4560); px4-sih: PX4's built-in "
                   "SIH dynamics, gates flown virtually; real: a vehicle over --connect with --mocap")
@click.option("--policy", default="builtin:gates", show_default=True,
              help="export file from `quadrace export`, or builtin:gates / builtin:hover")
@click.option("--controller", type=click.Choice(["mpc", "l1mpc"]), default=None,
              help="fly a model-based baseline on --reference instead of --policy (tracking MPC / L1-MPC)")
@click.option("--reference", default=None, help="with --controller: the reference (quadrace plan TRACK --out F)")
@click.option("--track", "track_name", default="circle", show_default=True)
@click.option("--drone", default="4s", show_default=True)
@click.option("--connect", default="udpin://127.0.0.1:14540", show_default=True,
              help="offboard MAVLink link: udpin://host:port, serial:///dev/ttyACM0:921600, tcp://host:port "
                   "(loopback by default; a vehicle on the network needs udpin://0.0.0.0:14540 explicitly)")
@click.option("--mocap", default=None, help="real only: BACKEND://HOST (vicon, optitrack, qualisys, vrpn, ...)")
@click.option("--state", "state_source", default="px4", type=click.Choice(["px4", "mocap"]), show_default=True,
              help="policy state: PX4's estimate (ODOMETRY) or mocap (emulated in px4-sitl: the world's pose)")
@click.option("--px4-build", default=None, help="start PX4 SITL from this build folder (holds bin/px4, etc/)")
@click.option("--model", default="realistic", show_default=True, help="px4-sitl aero model: nominal|realistic")
@click.option("--laps", default=None, type=int,
              help="laps to fly (default: the track's); hover: hold for N x the track's time_limit")
@click.option("--max-tilt", "max_tilt", type=float, default=80.0, show_default=True,
              help="safety envelope: tilt (deg) above which the flight lands; racing policies launch at ~88")
@click.option("--dry-run", is_flag=True, help="everything but arming")
@click.option("--keep-logs", is_flag=True, help="keep PX4's work folder (default: its log and ULog go to --out)")
@click.option("--yes", is_flag=True, help="skip the interactive pre-flight confirmation")
@click.option("--out", default="flight", show_default=True, help="folder for flight.npz/.csv/.png, result.json")
@_friendly_errors
def fly(hil_target: str, policy: str, controller: str | None, reference: str | None, track_name: str, drone: str,
        connect: str, mocap: str | None,
        state_source: str, px4_build: str | None, model: str, laps: int | None, max_tilt: float, dry_run: bool,
        keep_logs: bool, yes: bool, out: str) -> None:
    """Fly a policy through PX4 offboard (body rates + collective thrust). See docs/hil.md.

    \b
    quadrace fly --hil px4-sitl --px4-build ~/PX4-Autopilot/build/px4_sitl_default
    quadrace fly --hil px4-sih --policy policy.qpol
    quadrace fly --hil real --connect serial:///dev/ttyACM0:921600 --mocap vicon://192.168.1.10 --state mocap
    Exit code 0: all gates, no crash, no safety trigger; 1: flown but not clean; 2: bad input or refused.
    """
    from hil.fly import FlyArgs
    from hil.fly import fly as run_flight
    from hil.mavlink_io import LinkError
    from hil.offboard import OffboardError

    if (controller is None) != (reference is None):
        raise ConfigError("--controller mpc|l1mpc and --reference go together")
    if controller is not None:
        policy = f"reference:{reference}" + (":l1" if controller == "l1mpc" else "")

    args = FlyArgs(hil=hil_target, policy=policy, track=track_name, drone=drone, connect=connect, mocap=mocap,
                   state_source=state_source, px4_build=px4_build, model=model, laps=laps, dry_run=dry_run,
                   yes=yes or hil_target != "real", out=out, max_tilt_deg=max_tilt, keep_logs=keep_logs)
    try:
        r = run_flight(args, echo=click.echo)
    except (OffboardError, LinkError) as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    laps_txt = ", ".join(f"{t:.2f} s" for t in r.lap_times) or "-"
    click.echo(f"gates passed {r.gates_passed}/{r.gates_total}, laps {laps_txt}, crash {'YES' if r.crashed else 'no'}"
               f", trigger {r.trigger or '-'}, landed {r.landed}")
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
    sys.exit(0 if r.ok or dry_run else 1)


if __name__ == "__main__":
    main()
