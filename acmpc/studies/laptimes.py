"""``quadrace study laptimes``: lap time and success of trained policies on the nominal and realistic worlds.

The paper (SplitS, 64 starts in a 0.5 m cube): AC-MLP 5.09 +- 0.008 s nominal / 5.179 s realistic, AC-MPC N = 2
5.13 +- 0.008 / 5.24 s, all 100 %. Here on the track the runs were trained on (their track is in the table; the
paper's numbers are SplitS's), optionally with the time-optimal reference's lap time of the same track
(``quadrace plan``) as the physical anchor. Resumable: one JSON written after every cell.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import check_runs, open_study, save
from quadrace import ConfigError

PAPER = {("acmlp", "nominal"): "5.09 +- 0.008 s, 100 %", ("acmlp", "realistic"): "5.179 s, 100 %",
         ("acmpc", "nominal"): "5.13 +- 0.008 s, 100 %", ("acmpc", "realistic"): "5.24 s, 100 %"}
MODELS = ("nominal", "realistic")


def run_laptimes(out: str | Path, runs: dict[str, str], episodes: int = 64, start_cube: float = 0.5,
                 seed: int = 12345, reference_lap: bool = True, log=print) -> dict[str, Any]:
    from acmpc.checkpoint import load_checkpoint
    from acmpc.evaluate import evaluate_controller

    if not runs:
        raise ConfigError("give at least one trained run: --run acmpc=RUN --run acmlp=RUN")
    check_runs(runs)
    settings = {"episodes": episodes, "start_cube": start_cube, "seed": seed, "runs": runs}
    path, res = open_study(out, "laptimes", settings)
    for agent, folder in sorted(runs.items()):
        track = load_checkpoint(folder)["config"]["track"]
        for model in MODELS:
            key = f"{agent}/{model}"
            if key in res["cells"]:
                continue
            t0 = time.perf_counter()
            s = evaluate_controller(agent, run=folder, episodes=episodes, seed=seed, start_cube=start_cube,
                                    aero=model, plots=False)
            res["cells"][key] = {"agent": agent, "model": model, "track": track, "success_rate": s["success_rate"],
                                 "lap_time_mean": s["lap_time_mean"], "lap_time_std": s["lap_time_std"],
                                 "mean_speed": s["mean_speed"], "crashes": s["crashes"],
                                 "wall_s": time.perf_counter() - t0}
            save(path, res)
            log(f"  {key}: success {100 * s['success_rate']:.1f} %, lap {s['lap_time_mean']}")
    if reference_lap and "reference" not in res:
        res["reference"] = _reference_lap(res)
        save(path, res)
    md = format_laptimes(res)
    atomic_write_text(path.with_suffix(".md"), md)
    res["markdown"] = md
    return res


def _reference_lap(res: dict[str, Any]) -> dict[str, Any] | None:
    """The time-optimal lap of the runs' track from hover (100 % thrust), if CasADi is installed."""
    try:
        from acmpc.baselines.plan_files import plan_cached
        from acmpc.baselines.planner import PlanSettings
        from quadrace.drone import load_drone
        from quadrace.track import load_track

        track = next(iter(res["cells"].values()))["track"]
        ref, path, _ = plan_cached(load_track(track), load_drone("4s"), PlanSettings())
        return {"track": track, "lap_time": ref.meta["lap_time"], "file": str(path)}
    except ConfigError as exc:  # no casadi, or no plan: the table goes without the anchor
        return {"error": str(exc)}


def format_laptimes(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = ["| agent | track | model | success % | lap (s) | speed (m/s) | paper (SplitS) |",
             "|---|---|---|---|---|---|---|"]
    for _key, c in sorted(res["cells"].items()):
        lap = f"{c['lap_time_mean']:.3f} +- {c['lap_time_std']:.3f}" if c["lap_time_mean"] else "-"
        lines.append(f"| {c['agent']} | {c['track']} | {c['model']} | {100 * c['success_rate']:.1f} | {lap} | "
                     f"{c['mean_speed']:.2f} | {PAPER[(c['agent'], c['model'])]} |")
    ref = res.get("reference") or {}
    note = f"{s['episodes']} starts in a {s['start_cube']} m cube, seed {s['seed']}."
    if "lap_time" in ref:
        note += f" Time-optimal lap of '{ref['track']}' from hover (rotor model, no drag): {ref['lap_time']:.3f} s."
    return "\n".join(lines + ["", note])
