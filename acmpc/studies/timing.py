"""``quadrace study timing``: inference step time and training throughput of AC-MLP and AC-MPC (N = 2, 5, 10, 50)
on this machine, next to the paper's numbers (Romero et al.: inference AC-MLP 0.5 ms, AC-MPC N = 2 13.5 ms,
N = 5 37.5, N = 10 69.9, N = 50 210 ms; training to SplitS convergence AC-MLP 21 min, AC-MPC N = 2 11h30,
N = 5 22h06, N = 10 39h36 on a GPU workstation with mpc.pytorch).

Inference: the deployed step of one drone (observation -> actor mean; for AC-MPC cost map + warm-started iLQR
with the trainer's solver settings) along a rollout of that actor on the circle track, one torch thread; mean
and p99 over ``steps``. Untrained networks [512, 512] as in the paper by default: the arithmetic per iLQR
iteration does not depend on training, the number of iterations does (an untrained cost map converges in 0-1
warm-started iterations, so those times are lower bounds); ``runs`` = {agent: run folder} times trained
policies instead (their own network size), and the table says which.
Training: ``quadrace bench train`` samples/s (laptop settings, hidden [256, 256]) per agent and horizon, and,
from saved learning curves (``curves``: the JSONs of ``quadrace study cost|mpve|exploration``), the training wall
time and samples to a fixed training success rate per seed (``time_to_success``): the wall time the runs logged
(rollout + update, evaluations excluded), on whatever machine and load they ran.
Resumable like every study (one JSON written after each cell).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import open_study, save

PAPER_INFERENCE_MS = {"acmlp": 0.5, 2: 13.5, 5: 37.5, 10: 69.9, 50: 210.0}
PAPER_TRAINING = {"acmlp": "21 min", 2: "11h30", 5: "22h06", 10: "39h36"}


@torch.no_grad()
def inference_times(agent: str, horizon: int = 2, steps: int = 300, warmup: int = 20, seed: int = 0,
                    hidden: list[int] | None = None, run: str | None = None) -> dict[str, Any]:
    """Mean / p99 / max ms of one deployed actor step (batch 1) along a rollout of that actor on its track."""
    from acmpc.build import make_agent, make_env
    from acmpc.config import TrainConfig
    from acmpc.policy import ActionScale, shift_warm_start, state_size

    torch.manual_seed(seed)
    norm = None
    if run is not None:
        from acmpc.build import load_run

        cfg, ag, norm = load_run(run)
        if cfg.agent != agent:
            from quadrace import ConfigError

            raise ConfigError(f"{run}: an {cfg.agent} run, not {agent}")
        horizon = cfg.horizon
        env = make_env(cfg, num_envs=1, for_eval=True)
    else:
        cfg = TrainConfig(track="circle", agent=agent, horizon=horizon, hidden=hidden or [512, 512], seed=seed)
        env = make_env(cfg, num_envs=1, for_eval=True)
        ag = make_agent(cfg, env).eval()
    scale, nx = ActionScale.for_env(env), state_size(ag.actor)
    obs, _ = env.reset(seed=seed)
    u = ag.actor.hover_u(1) if agent == "acmpc" else None
    times, iters = [], []
    for i in range(warmup + steps):
        x0 = torch.as_tensor(env.mpc_state()[:, :nx], dtype=torch.float32)
        t0 = time.perf_counter()
        o = norm.normalize(obs) if (norm is not None and cfg.normalize_obs) else obs
        out = ag.actor(torch.as_tensor(o), x0, u)
        action = scale.to_physical(out.mean.numpy())
        if u is not None:
            u = shift_warm_start(out.u)
        dt = time.perf_counter() - t0
        if i >= warmup:
            times.append(dt)
            if getattr(out, "iters", None) is not None:
                iters.append(float(out.iters.float().mean()))
        obs, *_ = env.step(action)
    ms = np.array(times) * 1e3
    return {"agent": agent, "horizon": horizon if agent == "acmpc" else None, "run": run,
            "hidden": list(cfg.hidden), "mean_ms": float(ms.mean()),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "steps": steps,
            "mpc_iters_mean": float(np.mean(iters)) if iters else None}


def time_to_success(source: str | Path, arm: str, level: float = 0.9) -> dict[str, Any]:
    """The first iteration at which each seed's training success rate reaches ``level``, from one arm of a saved
    learning-curve study JSON: {"source", "arm", "agent", "horizon", "track", "level", "seeds": [{"seed",
    "samples", "wall_s"} (both None: never reached)], "budget"} (wall_s: the run's cumulative rollout + update
    time, s). Raises ConfigError naming the file and, for an unknown arm, the arms it has."""
    import json

    from acmpc.config import TrainConfig
    from quadrace import ConfigError

    try:
        data = json.loads(Path(source).read_text())
        arms, base = data["arms"], data["base"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--curves {source}: not a learning-curve study's JSON "
                          f"({type(exc).__name__}: {exc})") from None
    if arm not in arms:
        raise ConfigError(f"--curves {source}:{arm}: no such arm (it has {', '.join(arms)})")
    a = arms[arm]
    cfg = TrainConfig.from_dict({**base, **a["change"]}, source=str(source))
    seeds = []
    for row, curve in zip(a["rows"], a["curves"], strict=True):
        hit = next((i for i, sr in enumerate(curve["success_rate"]) if sr is not None and sr >= level), None)
        seeds.append({"seed": row.get("seed"), "samples": None if hit is None else curve["samples"][hit],
                      "wall_s": None if hit is None else curve["wall_s"][hit]})
    budget = max((c["samples"][-1] for c in a["curves"] if c["samples"]), default=None)
    return {"source": str(source), "arm": arm, "agent": cfg.agent, "horizon": cfg.horizon if cfg.agent == "acmpc"
            else None, "track": cfg.track, "level": level, "seeds": seeds, "budget": budget}


def format_time_to_success(rows: list[dict[str, Any]]) -> str:
    """One line per arm: per-seed wall time and samples to the success level, beside the paper's training time."""
    lines = ["| agent | track | arm (source) | seeds | wall to the level (min) | samples to the level | "
             "paper: SplitS training |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        name = "AC-MLP" if r["agent"] == "acmlp" else f"AC-MPC N = {r['horizon']}"
        walls = " / ".join("never" if s["wall_s"] is None else f"{s['wall_s'] / 60:.1f}" for s in r["seeds"])
        samples = " / ".join("never" if s["samples"] is None else f"{s['samples'] / 1e6:.2f} M" for s in r["seeds"])
        seeds = " / ".join(str(s["seed"]) for s in r["seeds"])
        paper = PAPER_TRAINING.get("acmlp" if r["agent"] == "acmlp" else r["horizon"], "-")
        lines.append(f"| {name} | {r['track']} | {r['arm']} ({Path(r['source']).name}) | {seeds} | {walls} | "
                     f"{samples} | {paper} |")
    level = {r["level"] for r in rows}
    return (f"Training time to {' / '.join(f'{v * 100:g} %' for v in sorted(level))} training success, from saved "
            "learning curves (wall: rollout + update as the runs logged it, evaluations excluded; never = not "
            "within the budget):\n\n" + "\n".join(lines))


def run_timing(out: str | Path, horizons: list[int] = (2, 5, 10, 50), steps: int = 300, train_horizons=(2, 5, 10),
               train_iterations: int = 3, runs: dict[str, str] | None = None,
               curves: list[tuple[str | Path, str]] = (), level: float = 0.9, log=print) -> dict[str, Any]:
    """``curves``: (study JSON, arm) pairs whose time to ``level`` training success is tabulated too; read each
    time (not a cell: nothing to measure), so adding one does not change the study's settings."""
    from acmpc.bench_train import bench_train

    torch.set_num_threads(1)
    settings = {"horizons": list(horizons), "steps": steps, "train_horizons": list(train_horizons),
                "train_iterations": train_iterations, "runs": runs or {}}
    path, res = open_study(out, "timing", settings)
    cells = res["cells"]
    runs = runs or {}
    jobs = [("inference", "acmlp", 0)] + [("inference", "acmpc", n) for n in horizons]
    jobs += [("trained", a, 0) for a in sorted(runs)]
    jobs += [("training", "acmlp", 0)] + [("training", "acmpc", n) for n in train_horizons]
    for kind, agent, n in jobs:
        key = f"{kind}/{agent}" + (f"/N{n}" if agent == "acmpc" and kind != "trained" else "")
        if key in cells:
            continue
        t0 = time.perf_counter()
        if kind == "inference":
            cell = inference_times(agent, n or 2, steps=steps)
        elif kind == "trained":
            cell = inference_times(agent, steps=steps, run=runs[agent])
        else:
            cell = bench_train([agent], iterations=train_iterations, hidden=[256, 256], horizon=n or 2)[0]
        cell["wall_s"] = time.perf_counter() - t0
        cells[key] = cell
        save(path, res)
        log(f"  {key}: " + (f"{cell['samples_per_s']:.0f} samples/s" if kind == "training"
                            else f"{cell['mean_ms']:.2f} ms mean, {cell['p99_ms']:.2f} ms p99"))
    to_success = [time_to_success(src, arm, level) for src, arm in curves]
    res["time_to_success"] = to_success  # this call's (none: none), never an earlier call's
    save(path, res)
    md = format_timing(res)
    if to_success:
        md += "\n\n" + format_time_to_success(to_success)
    atomic_write_text(path.with_suffix(".md"), md)
    res["markdown"] = md
    return res


def format_timing(res: dict[str, Any]) -> str:
    cells = res["cells"]
    lines = ["| agent | weights | inference mean (ms) | p99 (ms) | MPC iterations | paper (ms) | training samples/s "
             "| paper: SplitS training |", "|---|---|---|---|---|---|---|---|"]

    def row(name: str, pk, inf: dict | None, tr: dict | None, weights: str) -> str:
        it = f"{inf['mpc_iters_mean']:.2f}" if inf and inf.get("mpc_iters_mean") is not None else "-"
        a = (f"{inf['mean_ms']:.2f} | {inf['p99_ms']:.2f} | {it}" if inf else "- | - | -")
        t = f"{tr['samples_per_s']:.0f}" if tr else "-"
        return (f"| {name} | {weights} | {a} | {PAPER_INFERENCE_MS.get(pk, '-')} | {t} | "
                f"{PAPER_TRAINING.get(pk, '-')} |")

    lines.append(row("AC-MLP", "acmlp", cells.get("inference/acmlp"), cells.get("training/acmlp"),
                     "untrained [512, 512]"))
    ns = sorted({int(k.rsplit("N", 1)[1]) for k in cells if k.startswith(("inference/acmpc/N", "training/acmpc/N"))})
    for n in ns:
        lines.append(row(f"AC-MPC N = {n}", n, cells.get(f"inference/acmpc/N{n}"), cells.get(f"training/acmpc/N{n}"),
                         "untrained [512, 512]"))
    for a in ("acmlp", "acmpc"):
        c = cells.get(f"trained/{a}")
        if c:
            name = "AC-MLP" if a == "acmlp" else f"AC-MPC N = {c['horizon']}"
            lines.append(row(name, "acmlp" if a == "acmlp" else c["horizon"], c, None,
                             f"trained {c['hidden']} ({c['run']})"))
    return "\n".join(lines) + "\n\ntraining samples/s: `quadrace bench train` settings, hidden [256, 256], one thread."
