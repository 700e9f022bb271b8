"""``quadrace study parameters``: success rate of nominal-trained policies vs plant parameters they never saw.

The paper's parameter study (SplitS, 64 envs): mass up to +27 %, XY inertia +-80 %, body-rate limits +-40 %;
AC-MPC keeps a higher success rate than AC-MLP. Here on whatever track the given runs were trained on (both
agents must share it). Per point, ``episodes`` deterministic episodes from the run's start cube through
``acmpc.evaluate.evaluate_controller``:
- mass: the plant's mass x s (the inner loop keeps the nominal mass, as an autopilot would);
- inertia_xy: the plant's x and y inertia x s (z unchanged);
- rate_limits: the body-rate commands are clipped to s x the drone's limits (the policy's action map stays the
  one it was trained with, so a lower limit clips its commands, a higher one changes nothing it asks for).
Resumable: one JSON written after every point; figures ``parameters_<name>.png``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import check_runs, open_study, save
from quadrace import ConfigError

SWEEPS: dict[str, list[float]] = {
    "mass": [1.0, 1.09, 1.18, 1.27, 1.36],
    "inertia_xy": [0.2, 0.6, 1.0, 1.4, 1.8],
    "rate_limits": [0.6, 0.8, 1.0, 1.2, 1.4],
}


def overrides_for(param: str, scale: float, drone) -> dict[str, Any]:
    if param == "mass":
        return {"mass_scale_range": (scale, scale)}
    if param == "inertia_xy":
        return {"inertia_scale": (scale, scale, 1.0)}
    if param == "rate_limits":
        return {"rate_limits": tuple(float(scale * r) for r in drone.rate_limits)}
    raise ConfigError(f"unknown parameter '{param}' (known: {', '.join(SWEEPS)})")


def run_parameters(out: str | Path, runs: dict[str, str], episodes: int = 64, seed: int = 12345,
                   sweeps: dict[str, list[float]] | None = None, log=print) -> dict[str, Any]:
    """``runs``: {agent: run folder}. Returns the result dict (also ``out/parameters.json`` and ``.md``)."""
    from acmpc.checkpoint import load_checkpoint
    from acmpc.evaluate import evaluate_controller
    from quadrace.drone import load_drone

    if not runs:
        raise ConfigError("give at least one trained run: --run acmpc=RUN --run acmlp=RUN")
    check_runs(runs)
    tracks = {agent: load_checkpoint(folder)["config"]["track"] for agent, folder in runs.items()}
    if len(set(tracks.values())) > 1:
        raise ConfigError(f"the runs were trained on different tracks ({tracks}): compare agents on one track")
    sweeps = sweeps or SWEEPS
    settings = {"episodes": episodes, "seed": seed, "sweeps": sweeps, "runs": runs}
    path, res = open_study(out, "parameters", settings, track=next(iter(tracks.values())))
    out = path.parent
    drone = load_drone("4s")
    for param, values in sweeps.items():
        for agent, folder in sorted(runs.items()):
            for v in values:
                key = f"{param}/{agent}/{v:g}"
                if key in res["cells"]:
                    continue
                t0 = time.perf_counter()
                s = evaluate_controller(agent, run=folder, episodes=episodes, seed=seed, plots=False,
                                        env_overrides=overrides_for(param, v, drone))
                res["cells"][key] = {"param": param, "agent": agent, "scale": v, "success_rate": s["success_rate"],
                                     "lap_time_mean": s["lap_time_mean"], "crashes": s["crashes"],
                                     "gates_passed_mean": s["gates_passed_mean"], "wall_s": time.perf_counter() - t0}
                save(path, res)
                log(f"  {key}: success {100 * s['success_rate']:.1f} %")
    md = format_parameters(res)
    atomic_write_text(out / "parameters.md", md)
    res["markdown"] = md
    res["png"] = [str(_plot(out, res, p)) for p in sweeps]
    return res


def format_parameters(res: dict[str, Any]) -> str:
    lines = []
    for param, values in res["settings"]["sweeps"].items():
        agents = sorted({c["agent"] for c in res["cells"].values() if c["param"] == param})
        lines += [f"**{param}** (scale of the nominal value; track {res['track']}, {res['settings']['episodes']} "
                  "episodes per point): success % (lap s)", "",
                  "| agent | " + " | ".join(f"x{v:g}" for v in values) + " |", "|---|" + "---|" * len(values)]
        for a in agents:
            row = []
            for v in values:
                c = res["cells"].get(f"{param}/{a}/{v:g}")
                if c is None:
                    row.append("-")
                else:
                    lap = f" ({c['lap_time_mean']:.2f})" if c["lap_time_mean"] else ""
                    row.append(f"{100 * c['success_rate']:.0f}{lap}")
            lines.append(f"| {a} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def _plot(out: Path, res: dict[str, Any], param: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for a in sorted({c["agent"] for c in res["cells"].values() if c["param"] == param}):
        cs = sorted((c for c in res["cells"].values() if c["param"] == param and c["agent"] == a),
                    key=lambda c: c["scale"])
        ax.plot([c["scale"] for c in cs], [100 * c["success_rate"] for c in cs], "o-", label=a)
    ax.set_xlabel(f"{param} (x nominal)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"{param} on '{res['track']}'")
    fig.tight_layout()
    p = out / f"parameters_{param}.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p
