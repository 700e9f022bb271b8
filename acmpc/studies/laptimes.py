"""``quadrace study laptimes``: lap time and success of trained policies on the nominal and realistic worlds.

The paper (SplitS, 64 starts in a 0.5 m cube): AC-MLP 5.09 +- 0.008 s nominal / 5.179 s realistic, AC-MPC N = 2
5.13 +- 0.008 / 5.24 s, all 100 %. Here on the track the runs were trained on (their track is in the table; the
paper's numbers are SplitS's), optionally with the time-optimal reference's lap time of the same track
(``quadrace plan``) as the physical anchor. Resumable: one JSON written after every cell.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import current_runs, open_study, reusable, run_label, save, study_runs
from quadrace import ConfigError

PAPER = {("acmlp", "nominal"): "5.09 +- 0.008 s, 100 %", ("acmlp", "realistic"): "5.179 s, 100 %",
         ("acmpc", "nominal"): "5.13 +- 0.008 s, 100 %", ("acmpc", "realistic"): "5.24 s, 100 %"}
MODELS = ("nominal", "realistic")


def run_laptimes(out: str | Path, runs: Mapping[str, str | Sequence[str]], episodes: int = 64,
                 start_cube: float = 0.5, seed: int = 12345, reference_lap: bool = True, log=print) -> dict[str, Any]:
    """``runs``: {agent: run folder, or a list of folders (one per seed)}; cells keyed by run as in
    ``quadrace study parameters`` (one more seed later flies only its own cells)."""
    from acmpc.evaluate import evaluate_controller

    if not runs:
        raise ConfigError("give at least one trained run: --run acmpc=RUN --run acmlp=RUN")
    lists, idents = study_runs(runs)
    settings = {"episodes": episodes, "start_cube": start_cube, "seed": seed}
    path, res = open_study(out, "laptimes", settings)
    res["runs"] = current_runs(idents)
    for agent, folders in sorted(lists.items()):
        for folder, ident in zip(folders, idents[agent], strict=True):
            for model in MODELS:
                key = cell_key(agent, model, ident["run"])
                if reusable(res["cells"].get(key), ident):
                    continue
                t0 = time.perf_counter()
                s = evaluate_controller(agent, run=folder, episodes=episodes, seed=seed, start_cube=start_cube,
                                        aero=model, plots=False)
                res["cells"][key] = {"agent": agent, "model": model, **ident, "label": run_label(folder),
                                     "success_rate": s["success_rate"], "lap_time_mean": s["lap_time_mean"],
                                     "lap_time_std": s["lap_time_std"], "mean_speed": s["mean_speed"],
                                     "crashes": s["crashes"], "wall_s": time.perf_counter() - t0}
                save(path, res)
                log(f"  {agent} {run_label(folder)} {model}: success {100 * s['success_rate']:.1f} %, "
                    f"lap {s['lap_time_mean']}")
    tracks = {c["track"] for c in _current(res)}
    if reference_lap and len(tracks) == 1 and (res.get("reference") or {}).get("track") != next(iter(tracks)):
        res["reference"] = _reference_lap(next(iter(tracks)))
    save(path, res)
    md = format_laptimes(res)
    atomic_write_text(path.with_suffix(".md"), md)
    res["markdown"] = md
    return res


def cell_key(agent: str, model: str, run: str) -> str:
    return f"{agent}/{model}/{run}"


def _current(res: dict[str, Any]) -> list[dict[str, Any]]:
    """The cells of the study's current runs, in agent / run / model order."""
    return [res["cells"][k] for a in sorted(res["runs"]) for r in res["runs"][a] for m in MODELS
            if (k := cell_key(a, m, r)) in res["cells"]]


def _reference_lap(track: str) -> dict[str, Any] | None:
    """The time-optimal lap of the runs' track from hover (100 % thrust), if CasADi is installed."""
    try:
        from acmpc.baselines.plan_files import plan_cached
        from acmpc.baselines.planner import PlanSettings
        from quadrace.drone import load_drone
        from quadrace.track import load_track

        ref, path, _ = plan_cached(load_track(track), load_drone("4s"), PlanSettings())
        return {"track": track, "lap_time": ref.meta["lap_time"], "file": str(path)}
    except ConfigError as exc:  # no casadi, or no plan: the table goes without the anchor
        return {"error": str(exc)}


def format_laptimes(res: dict[str, Any]) -> str:
    """A row per run and world; with several runs of an agent, a row of their mean beside (success: mean of the
    runs; lap: mean of the runs' mean laps +- their spread, the std over the runs that flew one)."""
    s = res["settings"]
    lines = ["| agent | run | track | model | success % | lap (s) | speed (m/s) | paper (SplitS) |",
             "|---|---|---|---|---|---|---|---|"]
    cur = _current(res)
    for c in cur:
        lap = f"{c['lap_time_mean']:.3f} +- {c['lap_time_std']:.3f}" if c["lap_time_mean"] else "-"
        lines.append(f"| {c['agent']} | {c['label']} | {c['track']} | {c['model']} | {100 * c['success_rate']:.1f} | "
                     f"{lap} | {c['mean_speed']:.2f} | {PAPER[(c['agent'], c['model'])]} |")
    for a in sorted(res["runs"]):
        if len(res["runs"][a]) < 2:
            continue
        for m in MODELS:
            cs = [c for c in cur if c["agent"] == a and c["model"] == m]
            laps = np.array([c["lap_time_mean"] for c in cs if c["lap_time_mean"]], dtype=float)
            lap = f"{laps.mean():.3f} +- {laps.std():.3f} ({len(laps)} of {len(cs)} runs)" if len(laps) else "-"
            succ = np.mean([100 * c["success_rate"] for c in cs])
            speed = np.mean([c["mean_speed"] for c in cs])
            lines.append(f"| **{a}, mean of {len(cs)} runs** | | {cs[0]['track']} | {m} | {succ:.1f} | {lap} | "
                         f"{speed:.2f} | {PAPER[(a, m)]} |")
    ref = res.get("reference") or {}
    note = f"{s['episodes']} starts in a {s['start_cube']} m cube, seed {s['seed']}."
    if "lap_time" in ref:
        note += f" Time-optimal lap of '{ref['track']}' from hover (rotor model, no drag): {ref['lap_time']:.3f} s."
    return "\n".join(lines + ["", note])
