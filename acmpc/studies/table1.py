"""``quadrace study table1``: the AC-MPC paper's Table I with our controllers, next to the paper's numbers.

Cells: {AC-MLP, MPC, L1-MPC, AC-MPC} x {Horizontal, Vertical, Vertical + wind gust}; each cell flies
``episodes`` starts drawn uniformly in a ``start_cube``-metre cube around the track's start (the paper: 10,000
in a 3 m cube) through ``acmpc.evaluate.evaluate_controller``, the one harness for every controller. Success
rate and mean speed (path length / flight time, all episodes) as in the paper. The gust is the paper's 11.5 N
for z in [8, 10] m; its direction is not given there: ours is +x (world).

Model-based controllers track a reference planned by ``quadrace plan`` with the given margins (cached);
learned ones come from run folders. Results are written after every cell (``table1.json``, atomically), and a
rerun skips the cells already done with the same settings, so a killed study resumes.

Distributed (``quadrace study table1 --nproc N``, or torchrun): every cell's chunks of starts are split over the
ranks (``evaluate_controller``'s chunk k keeps its seed whoever flies it, so the cell equals one process's);
rank 0 plans the references (the others then read the cache), records, writes and prints.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import check_runs, open_study, save
from quadrace import ConfigError

#: Table I of Romero et al. (AC-MPC, T-RO 2025): success rate %, average speed m/s (docs/baselines.md)
PAPER = {
    ("acmlp", "horizontal"): (74.78, 7.74), ("acmlp", "vertical"): (53.61, 10.56),
    ("acmlp", "vertical_wind"): (6.5, 10.67),
    ("mpc", "horizontal"): (64.94, 4.15), ("mpc", "vertical"): (72.27, 4.25), ("mpc", "vertical_wind"): (0.0, 6.44),
    ("l1mpc", "horizontal"): (80.0, 5.24), ("l1mpc", "vertical"): (100.0, 4.61),
    ("l1mpc", "vertical_wind"): (41.66, 8.69),
    ("acmpc", "horizontal"): (90.37, 6.51), ("acmpc", "vertical"): (64.47, 10.05),
    ("acmpc", "vertical_wind"): (83.33, 10.76),
}
CONTROLLERS = ("acmlp", "mpc", "l1mpc", "acmpc")
NAMES = {"acmlp": "AC-MLP", "mpc": "MPC", "l1mpc": "L1-MPC", "acmpc": "AC-MPC"}
SETTINGS = ("horizontal", "vertical", "vertical_wind")
GUST = (11.5, 0.0, 0.0), 8.0, 10.0  # N (world), z band (m)


def gust_disturbance():
    from quadrace.sim import RegionForce

    f, zmin, zmax = GUST
    return RegionForce(force=f, box_min=(-math.inf, -math.inf, zmin), box_max=(math.inf, math.inf, zmax))


def run_table1(out: str | Path, runs: dict[tuple[str, str], str], episodes: int = 10_000, start_cube: float = 3.0,
               thrust_margin: float = 0.8, rate_margin: float = 0.8, gate_tol: float = 0.05, seed: int = 12345,
               chunk: int = 1024, only: list[str] | None = None, fresh: bool = False, nodes: int = 20,
               log=print, ctx=None, tracking=None, l1=None) -> dict[str, Any] | None:
    """``runs``: {(agent, track): run folder} for the learned controllers (missing ones are left out and said
    so). Returns the result dict (also in ``out/table1.json``; ``out/table1.md`` is the table). An ``out``
    holding a Table I with other settings is refused unless ``fresh``. ``ctx`` (``acmpc.distributed.DistContext``):
    a rank of a distributed study; only rank 0 returns the result (the others None). ``tracking``
    (``TrackingSettings``) / ``l1`` (``L1Settings``): the model-based rows' settings (None: the defaults)."""
    from acmpc.distributed import DistContext, gather_objects

    ctx = ctx or DistContext()
    if not ctx.is_main:
        log = _quiet
    for (agent, track), folder in runs.items():
        if track not in ("horizontal", "vertical"):
            raise ConfigError(f"--run {agent}:{track}=...: the learned Table I cells are on horizontal|vertical")
        check_runs({agent: folder})
    from acmpc.baselines.plan_files import plan_cached
    from acmpc.baselines.planner import PlanSettings
    from acmpc.evaluate import evaluate_controller
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    settings = {"episodes": episodes, "start_cube": start_cube, "thrust_margin": thrust_margin,
                "rate_margin": rate_margin, "gate_tol": gate_tol, "seed": seed, "gust": GUST}
    if nodes != 20:  # (kept out of the default settings so older result folders still resume)
        settings["nodes"] = nodes
    if tracking is not None:  # (likewise: only what differs from the defaults is recorded)
        settings["tracking"] = dataclasses.asdict(tracking)
    if l1 is not None:
        settings["l1"] = dataclasses.asdict(l1)
    path, result = open_study(out, "table1", settings, fresh=fresh)
    out = path.parent
    drone = load_drone("4s")
    plan_settings = PlanSettings(thrust_margin=thrust_margin, rate_margin=rate_margin, gate_tol=gate_tol, nodes=nodes)
    refs = {}
    for turn in ((0,) if not ctx.active else (0, 1)):  # distributed: rank 0 plans, then the others read its cache
        if ctx.active and turn == 1:
            gather_objects(None, ctx)  # a barrier: rank 0's references are on disk
        if (turn == 0) != ctx.is_main:
            continue
        for track in ("horizontal", "vertical"):
            ref, ref_path, _ = plan_cached(load_track(track), drone, plan_settings, out / f"reference_{track}.npz")
            refs[track] = (str(ref_path), ref.meta["lap_time"])
    result["references"] = {k: {"file": v[0], "lap_time": v[1]} for k, v in refs.items()}
    for ctl in only or CONTROLLERS:
        if ctl not in CONTROLLERS:
            raise ConfigError(f"unknown Table I controller '{ctl}' (known: {', '.join(CONTROLLERS)})")
        for setting in SETTINGS:
            key = f"{ctl}/{setting}"
            if key in result["cells"]:
                continue
            track = "vertical" if setting.startswith("vertical") else "horizontal"
            overrides = {"disturbances": [gust_disturbance()]} if setting == "vertical_wind" else None
            if ctl in ("mpc", "l1mpc"):
                kw = {"reference": refs[track][0], "tracking": tracking, "l1": l1 if ctl == "l1mpc" else None}
            else:
                run = runs.get((ctl, track))
                if run is None:
                    log(f"  {key}: no {ctl} run for the {track} track given: left out")
                    continue
                kw = {"run": run}
            t0 = time.perf_counter()
            s = evaluate_controller(ctl, track=track, episodes=episodes, seed=seed, start_cube=start_cube,
                                    env_overrides=overrides, chunk=chunk, plots=False, progress=True, ctx=ctx, **kw)
            if s is None:  # not rank 0: its chunks went into rank 0's summary
                continue
            cell = {k: s[k] for k in ("success_rate", "mean_speed", "lap_time_mean", "gates_passed_mean", "crashes",
                                      "mpc_failures", "controller_ms_per_step", "episodes")}
            cell.update({"source": kw.get("run") or kw.get("reference"), "wall_s": time.perf_counter() - t0})
            if "mpc_model" in s:
                cell.update({k: s[k] for k in ("mpc_model", "mpc_lead")})
            result["cells"][key] = cell
            save(path, result)
            log(f"  {key}: success {100 * cell['success_rate']:.2f} %, speed {cell['mean_speed']:.2f} m/s "
                f"({cell['wall_s']:.0f} s)")
    if not ctx.is_main:
        return None
    md = format_table1(result)
    atomic_write_text(out / "table1.md", md)
    result["markdown"] = md
    return result


def _quiet(*_args: Any, **_kw: Any) -> None:
    pass


def format_table1(result: dict[str, Any]) -> str:
    s = result["settings"]
    head = ("| controller | Horizontal SR % | v m/s | Vertical SR % | v m/s | Vertical + gust SR % | v m/s |\n"
            "|---|---|---|---|---|---|---|")
    rows = []
    for ctl in CONTROLLERS:
        ours, paper = [], []
        for setting in SETTINGS:
            c = result["cells"].get(f"{ctl}/{setting}")
            ours += [f"{100 * c['success_rate']:.2f}", f"{c['mean_speed']:.2f}"] if c else ["-", "-"]
            p = PAPER[(ctl, setting)]
            paper += [f"{p[0]:g}", f"{p[1]:g}"]
        rows.append(f"| {NAMES[ctl]} (ours) | " + " | ".join(ours) + " |")
        rows.append(f"| {NAMES[ctl]} (paper) | " + " | ".join(paper) + " |")
    refs = result.get("references", {})
    note = (f"{s['episodes']} starts per cell, uniform in a {s['start_cube']} m cube around the start, nominal world, "
            f"seed {s['seed']}; gust {s['gust'][0][0]} N along world +x for z in [{s['gust'][1]}, {s['gust'][2]}] m. "
            f"MPC / L1-MPC track references planned at {s['thrust_margin']:g} thrust and {s['rate_margin']:g} "
            f"rate margin, gate tolerance {s['gate_tol']} m (" + ", ".join(
                f"{k} {v['lap_time']:.3f} s" for k, v in refs.items()) + ").")
    if "tracking" in s:
        t = s["tracking"]
        note += (f" Tracking MPC: model {t['model']}, collective bound {t['thrust_fraction']:g} of 4 f_max, input "
                 f"lead {t['thrust_lead']:g} s thrust / {t['rate_lead']:g} s rates, reference clock "
                 f"{t.get('clock', 'time')}{', coasting past its end' if t.get('coast') else ''}.")
    if "l1" in s:
        note += f" L1: unmatched feed-forward {'on (mode B)' if s['l1'].get('unmatched_ff') else 'off (mode A)'}."
    return "\n".join([head, *rows, "", note])
