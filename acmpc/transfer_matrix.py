"""``quadrace eval RUN --matrix``: the same starts on nominal, realistic (20 ms latency), realistic at 40 ms latency,
realistic with PX4's rate loop, realistic seen through PX4's estimator error, and plants drawn from a
randomization profile, one table + JSON + PNG (the transfer check)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.build import load_run
from acmpc.evaluate import evaluate_agent
from quadrace.atomic import save_figure

# an estimator's correlated position error of the size EKF2 has on PX4 SITL at race speed (docs/results.md,
# PX4 SITL), through quadrace.env's pos_drift
PX4_ESTIMATE = {"pos_drift_range": (0.1, 0.1), "pos_drift_tau": 0.3}


def matrix_cells(profile: Any) -> list[tuple[str, str, dict[str, Any]]]:
    """(name, aero model, EnvConfig overrides) of the transfer matrix: the same starts on nominal, realistic
    (its default 20 ms command latency), realistic with 40 ms latency (the paper's test), realistic with PX4's
    rate loop as our SITL bridge sets it (40 Hz gyro low-pass, no gyroscopic feed-forward: the loop a PX4 flight
    runs), realistic seen through an estimator's correlated position error (``PX4_ESTIMATE``: what a flight on
    PX4's own estimate adds) and plants drawn from ``profile`` (one per episode)."""
    from quadrace.rate_controller import PX4RateLoop

    return [("nominal", "nominal", {}), ("realistic", "realistic", {}),
            ("realistic+40ms", "realistic", {"latency_range": (0.04, 0.04)}),
            ("realistic+px4_rate_loop", "realistic", {"rate_loop": PX4RateLoop()}),
            ("realistic+px4_estimate", "realistic", dict(PX4_ESTIMATE)),
            (f"randomized:{profile.name}", profile.model, profile.env_overrides())]


def evaluate_matrix(run: str | Path, profile_name: str | None = None, episodes: int = 64, seed: int = 12345,
                    out: str | Path | None = None) -> dict[str, Any]:
    """``quadrace eval RUN --matrix``: one table over ``matrix_cells``; writes ``eval_matrix.json`` / ``.png``
    (success and lap time per cell) into ``out`` (default: the run folder). ``profile_name`` None: the profile
    the run was trained with, else ``transfer``."""
    from quadrace.drone import load_drone
    from quadrace.randomization import load_profile

    cfg, agent, norm = load_run(run)
    profile = load_profile(profile_name or cfg.randomize or "transfer", load_drone(cfg.drone))
    rows = []
    for name, model, overrides in matrix_cells(profile):
        summary, _, _, _ = evaluate_agent(cfg, agent, norm, None, episodes, model, seed, env_overrides=overrides)
        rows.append({"cell": name, **{k: summary[k] for k in (
            "aero_model", "success_rate", "lap_time_mean", "lap_time_std", "mean_speed", "gates_passed_mean",
            "crashes", "mpc_failures", "cmd_delta_mean", "rate_delta_mean", "rate_hf_rms",
            "rate_hf_rms_periodogram")}})
    result = {"run": str(run), "profile": profile.name, "profile_ranges": profile.ranges, "episodes": episodes,
              "seed": seed, "cells": rows}
    folder = Path(out or run)
    folder.mkdir(parents=True, exist_ok=True)
    from acmpc.checkpoint import atomic_write_text

    atomic_write_text(folder / "eval_matrix.json", json.dumps(result, indent=1, default=_json_default))
    result["png"] = str(_matrix_plot(folder / "eval_matrix.png", rows, str(run)))
    return result


def _json_default(v: Any) -> Any:
    return float(v) if isinstance(v, (np.floating, np.integer)) else str(v)


def _matrix_plot(path: Path, rows: list[dict[str, Any]], title: str) -> Path:
    import matplotlib.pyplot as plt

    names = [r["cell"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    a.bar(names, [100 * r["success_rate"] for r in rows], color="tab:blue")
    a.set_ylabel("success (%)")
    a.set_ylim(0, 105)
    b.bar(names, [r["lap_time_mean"] or 0.0 for r in rows], color="tab:orange")
    b.set_ylabel("lap time (s)")
    for ax in (a, b):
        ax.tick_params(axis="x", rotation=20)
    fig.suptitle(f"transfer matrix: {title}")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)
    return path


def format_matrix(result: dict[str, Any]) -> str:
    lines = [f"transfer matrix of {result['run']} ({result['episodes']} starts per cell, profile "
             f"'{result['profile']}': {result['profile_ranges']})",
             f"  {'cell':<24} {'success':>8} {'lap (s)':>12} {'speed':>7} {'gates':>6} {'d-rate':>7} {'hf-rate':>8}"]
    for r in result["cells"]:
        lap = f"{r['lap_time_mean']:.2f}+-{r['lap_time_std']:.2f}" if r["lap_time_mean"] is not None else "-"
        lines.append(f"  {r['cell']:<24} {100 * r['success_rate']:>7.1f}% {lap:>12} {r['mean_speed']:>7.2f} "
                     f"{r['gates_passed_mean']:>6.2f} {r['rate_delta_mean']:>7.3f} {r['rate_hf_rms']:>8.3f}")
    lines.append("  d-rate: mean |change of the rate command| per step (rad/s); hf-rate: RMS of the rate commands "
                 "above 5 Hz (rad/s)")
    lines.append(f"  written: {result.get('png', '')} and eval_matrix.json")
    return "\n".join(lines)
