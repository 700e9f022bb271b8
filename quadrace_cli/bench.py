"""``quadrace bench mpc | mpc-accuracy | tracking | train``: the learning layer's hot paths, as printed numbers."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import click

from acmpc.controller_registry import ControllerChoice, controller_help
from quadrace.command_support import FiniteFloatRange, argv_from_params, friendly_errors, int_list
from quadrace_cli.evaluate import tracking_mpc_options


@click.command("mpc")
@click.option("--model", default="rotor", show_default=True, help="MPC dynamics: rotor|ctbr")
@click.option("--horizons", default="2,5,10", show_default=True)
@click.option("--batches", default="1,64,1024", show_default=True)
@click.option("--live/--recorded", default=True, show_default=True,
              help="time mpc.pytorch on the same problems in the same run when it is installed (pip install "
                   "--no-deps mpc==0.0.6); --recorded: the table recorded on the project's CPU")
@click.option("--json", "as_json", is_flag=True)
@friendly_errors
def bench_mpc(model: str, horizons: str, batches: str, live: bool, as_json: bool) -> None:
    """Forward and forward+backward time of the differentiable MPC vs mpc.pytorch (live, side by side)."""
    from acmpc.bench import mpc_bench

    hs, bs = int_list(horizons, "--horizons", lo=2, hi=1000), int_list(batches, "--batches", lo=1, hi=65536)
    mpc_bench(model=model, horizons=hs, batches=bs, as_json=as_json, live=live)


@click.command("mpc-accuracy")
@click.option("--model", default="rotor", show_default=True, help="MPC dynamics: rotor|ctbr")
@click.option("--horizons", default="2,5,10", show_default=True)
@click.option("--batch", default=1024, show_default=True, type=click.IntRange(1, 100_000))
@click.option("--max-iter", default=None, type=click.IntRange(1, 1000), help="[the trainer's mpc_max_iter]")
@click.option("--tol", default=None, type=FiniteFloatRange(0.0, 1e6), help="[the trainer's mpc_tol]")
@click.option("--u-tol", default=None, type=FiniteFloatRange(0.0, 1e6), help="[the trainer's mpc_u_tol]")
@click.option("--json", "as_json", is_flag=True)
@friendly_errors
def bench_mpc_accuracy(model: str, horizons: str, batch: int, max_iter: int | None, tol: float | None,
                       u_tol: float | None, as_json: bool) -> None:
    """Does 'converged' mean what it says? |u - u*| and gradient direction vs a tight solve, held-out problems."""
    from acmpc.bench import accuracy_check
    from acmpc.config import TrainConfig
    from acmpc.solver import MPCSettings

    hs = int_list(horizons, "--horizons", lo=2, hi=1000)
    cfg = TrainConfig()
    s = MPCSettings(max_iter=max_iter or cfg.mpc_max_iter, tol=cfg.mpc_tol if tol is None else tol,
                    u_tol=cfg.mpc_u_tol if u_tol is None else u_tol)
    import torch

    torch.set_num_threads(1)
    rows = accuracy_check(model, tuple(hs), batch, s)
    if as_json:
        click.echo(json.dumps(rows))
        return
    click.echo(f"model={model}, float32 at max_iter={s.max_iter} tol={s.tol:g} u_tol={s.u_tol:g} vs tight float64")
    def g(r, k):
        return "-" if r[k] is None else f"{r[k]:.3g}"

    for r in rows:
        click.echo(f"N={r['N']:>3} B={r['B']}: converged {r['converged_frac']:.3f}, iters {r['mean_iters']:.2f}, "
                   f"max|u-u*| converged {g(r, 'max_err_converged')} (u_tol {r['u_tol']:g}), "
                   f"unconverged {g(r, 'max_err_unconverged')}, min grad cosine {g(r, 'min_grad_cos_converged')}")


@click.command("tracking")
@click.option("--reference", default=None, help="reference file (quadrace plan) [a hover reference on 'hover']")
@click.option("--controller", type=ControllerChoice("reference"), default="mpc", show_default=True,
              help=controller_help("reference"))
@click.option("--batches", default="1,64,1024", show_default=True, help="drones flown together")
@click.option("--json", "as_json", is_flag=True)
@tracking_mpc_options
def bench_tracking(reference: str | None, controller: str, batches: str, as_json: bool, tracking=None) -> None:
    """Time per control step of the tracking MPC / L1-MPC, flying B drones in the world (one episode each);
    the --mpc-* options as in ``quadrace eval``."""
    from acmpc.baselines.reference import Reference
    from acmpc.evaluate import evaluate_controller
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    bs = int_list(batches, "--batches", lo=1, hi=65536)
    rows = []
    with tempfile.TemporaryDirectory(prefix="quadrace_bench_") as tmp:  # the default reference, removed after
        if reference is None:
            reference = str(Path(tmp) / "hover.npz")
            Reference.hover(load_track("hover"), load_drone("4s"), duration=5.0).save(reference)
        for b in bs:
            s = evaluate_controller(controller, reference=reference, episodes=b, chunk=b, plots=False,
                                    tracking=tracking)
            rows.append({"controller": controller, "model": tracking.model if tracking else "rotor", "batch": b,
                         "ms_per_step": s["controller_ms_per_step"],
                         "us_per_drone_step": 1e3 * s["controller_ms_per_step"] / b,
                         "success_rate": s["success_rate"], "track": s["track"]})
    if as_json:
        click.echo(json.dumps(rows))
        return
    for r in rows:
        click.echo(f"{r['controller']:>6} ({r['model']}) on {r['track']}: B = {r['batch']:>5}: "
                   f"{r['ms_per_step']:8.2f} ms per control step ({r['us_per_drone_step']:.0f} us per drone), "
                   f"success {100 * r['success_rate']:.0f} %")


@click.command("train")
@click.option("--agent", type=click.Choice(["acmpc", "acmlp", "both"]), default="both", show_default=True)
@click.option("--track", default="circle", show_default=True)
@click.option("--drones", type=click.IntRange(1, 65536), default=100, show_default=True)
@click.option("--iterations", type=click.IntRange(1, 100_000), default=2, show_default=True)
@click.option("--n-steps", type=click.IntRange(1, 100_000), default=50, show_default=True)
@click.option("--hidden", default="512,512", show_default=True, help="network sizes (the paper's by default)")
@click.option("--threads", default=1, show_default=True, type=click.IntRange(0, 256),
              help="torch threads per process (0 = torch's default: all cores)")
@click.option("--nproc", default="1", show_default=True,
              help="data-parallel ranks to time, e.g. 1,2 (torchrun; --drones is the total over the ranks)")
@click.option("--json", "as_json", is_flag=True)
@friendly_errors
def bench_train(agent: str, track: str, drones: int, iterations: int, n_steps: int, hidden: str,
                threads: int, nproc: str, as_json: bool) -> None:
    """Training samples/s (rollout + PPO update, paper hyperparameters) of AC-MPC and/or AC-MLP."""
    import os

    from acmpc.bench_train import bench_train as run
    from acmpc.bench_train import bench_train_ranks

    sizes, ranks = int_list(hidden, "--hidden", lo=1, hi=4096), int_list(nproc, "--nproc", lo=1, hi=1024)
    agents = ["acmpc", "acmlp"] if agent == "both" else [agent]
    if ranks != [1]:  # each rank count in its own torchrun job
        rows = [r | {"nproc": n} for n in ranks for r in bench_train_ranks(
            n, argv_from_params(click.get_current_context(), skip=("nproc", "as_json")) + ["--json"])]
    else:
        rows = run(agents, track, drones, iterations, n_steps, hidden=sizes, threads=threads)
        from acmpc.distributed import init_from_env, shutdown

        shutdown(init_from_env())  # under torchrun: leave the process group cleanly
        if int(os.environ.get("RANK", "0")) != 0:
            return  # a torchrun rank other than 0: rank 0 reports
    if as_json:
        click.echo(json.dumps(rows))
        return
    for r in rows:
        ranks_txt = f" {r['nproc']} rank(s)" if "nproc" in r else ""
        click.echo(f"{r['agent']:>6}{ranks_txt}: {r['samples_per_s']:8.0f} samples/s  (rollout {r['rollout_s']:.2f} s, "
                   f"update {r['update_s']:.2f} s per {r['samples_per_iteration']} samples)")
    if len(rows) == 2 and "nproc" not in rows[0]:
        click.echo(f"AC-MPC time per sample = {rows[1]['samples_per_s'] / rows[0]['samples_per_s']:.2f} x AC-MLP's")

