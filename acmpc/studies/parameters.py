"""``quadrace study parameters``: success rate of nominal-trained policies vs plant parameters they never saw.

The paper's parameter study (SplitS, 64 envs): mass up to +27 %, XY inertia +-80 %, body-rate limits +-40 %;
AC-MPC keeps a higher success rate than AC-MLP. Here on whatever track the given runs were trained on (both
agents must share it). Per point, ``episodes`` deterministic episodes from the run's start cube through
``acmpc.evaluate.evaluate_controller``:
- mass: the plant's mass x s (the inner loop keeps the nominal mass, as an autopilot would);
- inertia_xy: the plant's x and y inertia x s (z unchanged);
- rate_limits: the body-rate commands are clipped to s x the drone's limits (the policy's action map stays the
  one it was trained with, so a lower limit clips its commands, a higher one changes nothing it asks for).
Several runs per agent (its seeds): the table gives the mean and each run's success, the figure the mean and
the runs' min-max band. Resumable: one JSON written after every point; figures ``parameters_<name>.png``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import current_runs, open_study, reusable, run_label, save, study_runs
from quadrace import ConfigError
from quadrace.atomic import save_figure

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


def run_parameters(out: str | Path, runs: Mapping[str, str | Sequence[str]], episodes: int = 64, seed: int = 12345,
                   sweeps: dict[str, list[float]] | None = None, log=print) -> dict[str, Any]:
    """``runs``: {agent: run folder, or a list of folders (one per seed)}. Returns the result dict (also
    ``out/parameters.json`` and ``.md``).

    The runs are not part of the study's settings: a cell is keyed by its run, so giving one more seed later
    flies only that seed's cells, and a run trained on since is measured again (``cells.reusable``)."""
    from acmpc.evaluate import evaluate_controller
    from quadrace.drone import load_drone

    if not runs:
        raise ConfigError("give at least one trained run: --run acmpc=RUN --run acmlp=RUN")
    lists, idents = study_runs(runs)
    tracks = {i["run"]: i["track"] for ids in idents.values() for i in ids}
    if len(set(tracks.values())) > 1:
        raise ConfigError(f"the runs were trained on different tracks ({tracks}): compare agents on one track")
    sweeps = sweeps or SWEEPS
    settings = {"episodes": episodes, "seed": seed, "sweeps": sweeps}
    path, res = open_study(out, "parameters", settings, track=next(iter(tracks.values())))
    res["runs"] = current_runs(idents)
    out = path.parent
    drone = load_drone("4s")
    for param, values in sweeps.items():
        for agent, folders in sorted(lists.items()):
            for folder, ident in zip(folders, idents[agent], strict=True):
                for v in values:
                    key = cell_key(param, agent, ident["run"], v)
                    if reusable(res["cells"].get(key), ident):
                        continue
                    t0 = time.perf_counter()
                    s = evaluate_controller(agent, run=folder, episodes=episodes, seed=seed, plots=False,
                                            env_overrides=overrides_for(param, v, drone))
                    res["cells"][key] = {"param": param, "agent": agent, "scale": v, **ident,
                                         "label": run_label(folder), "success_rate": s["success_rate"],
                                         "lap_time_mean": s["lap_time_mean"], "crashes": s["crashes"],
                                         "gates_passed_mean": s["gates_passed_mean"],
                                         "wall_s": time.perf_counter() - t0}
                    save(path, res)
                    log(f"  {param} x{v:g} {agent} {run_label(folder)}: success {100 * s['success_rate']:.1f} %")
    save(path, res)
    md = format_parameters(res)
    atomic_write_text(out / "parameters.md", md)
    res["markdown"] = md
    res["png"] = [str(_plot(out, res, p)) for p in sweeps]
    return res


def cell_key(param: str, agent: str, run: str, scale: float) -> str:
    return f"{param}/{agent}/{scale:g}/{run}"


def _cells(res: dict[str, Any], param: str, agent: str, scale: float) -> list[dict[str, Any]]:
    """The cells of the study's current runs of ``agent`` at one point, in run order (missing ones left out)."""
    found = (res["cells"].get(cell_key(param, agent, run, scale)) for run in res["runs"].get(agent, []))
    return [c for c in found if c is not None]


def format_parameters(res: dict[str, Any]) -> str:
    """One table per parameter: a row per agent, the mean success over its runs (each run's in square brackets
    when there are several) and the mean lap of the runs that flew one."""
    lines = []
    for param, values in res["settings"]["sweeps"].items():
        lines += [f"**{param}** (scale of the nominal value; track {res['track']}, {res['settings']['episodes']} "
                  "episodes per point): success % (lap s); with several runs per agent: mean [each run's] (mean lap of "
                  "the runs that flew one)", "",
                  "| agent | runs | " + " | ".join(f"x{v:g}" for v in values) + " |",
                  "|---|---|" + "---|" * len(values)]
        for a in sorted(res["runs"]):
            row = []
            for v in values:
                cs = _cells(res, param, a, v)
                if not cs:
                    row.append("-")
                    continue
                succ = [100 * c["success_rate"] for c in cs]
                laps = [c["lap_time_mean"] for c in cs if c["lap_time_mean"]]
                text = f"{sum(succ) / len(succ):.0f}"
                if len(cs) > 1:
                    text += " [" + " / ".join(f"{x:.0f}" for x in succ) + "]"
                if laps:
                    text += f" ({sum(laps) / len(laps):.2f})"
                row.append(text)
            names = ", ".join(run_label(r) for r in res["runs"][a])
            lines.append(f"| {a} | {names} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def _plot(out: Path, res: dict[str, Any], param: str) -> Path:
    """Success vs scale per agent: the mean over its runs, the band between the runs' min and max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = res["settings"]["sweeps"][param]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for a in sorted(res["runs"]):
        pts = [(v, [100 * c["success_rate"] for c in _cells(res, param, a, v)]) for v in values]
        pts = [(v, s) for v, s in pts if s]
        if not pts:
            continue
        xs = [v for v, _ in pts]
        n = len(res["runs"][a])
        line, = ax.plot(xs, [sum(s) / len(s) for _, s in pts], "o-", label=a if n == 1 else f"{a} (mean of {n})")
        if n > 1:
            ax.fill_between(xs, [min(s) for _, s in pts], [max(s) for _, s in pts], color=line.get_color(),
                            alpha=0.2)
    ax.set_xlabel(f"{param} (x nominal)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"{param} on '{res['track']}'")
    fig.tight_layout()
    p = out / f"parameters_{param}.png"
    save_figure(fig, p, dpi=90)
    plt.close(fig)
    return p
