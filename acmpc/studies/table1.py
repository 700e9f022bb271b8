"""``quadrace study table1``: the AC-MPC paper's Table I with our controllers, next to the paper's numbers.

Cells: {AC-MLP, MPC, L1-MPC, AC-MPC} x {Horizontal, Vertical, Vertical + wind gust}; each cell flies
``episodes`` starts drawn uniformly in a ``start_cube``-metre cube around the track's start (the paper: 10,000
in a 3 m cube) through ``acmpc.evaluate.evaluate_controller``, the one harness for every controller. Success
rate and mean speed (path length / flight time, all episodes) as in the paper. The gust is the paper's 11.5 N
for z in [8, 10] m; its direction is not given there.

Two protocols (``protocol``):

- ``paper`` (the default): every cell on the realistic world; the learned cells take several runs (seeds) each,
  which must have been trained on the nominal world from a 1 m start cube (``TRAINING``, read from each run's
  checkpoint config; refused otherwise unless ``allow_off_protocol``); the gust along world +x, -x, +y, -y as
  four settings, plus their mean; per setting the AC-MPC minus AC-MLP success difference with a 95 % interval
  (``difference_interval``: Welch t over the seeds' values, or over the starts when an agent has one seed).
- ``nominal``: the nominal world, one run per learned cell, the gust along +x only (the table docs/results.md
  shows; its settings are recorded as they always were, so its result folders resume).

Model-based controllers track a reference planned by ``quadrace plan`` with the given margins (cached);
learned ones come from run folders. Results are written after every cell (``table1.json``, atomically), and a
rerun skips the cells already done with the same settings (paper protocol: per run, while the run has not been
trained on since), so a killed study resumes; another seed given later flies only its own cells.

Distributed (``quadrace study table1 --nproc N``, or torchrun): every cell's chunks of starts are split over the
ranks (``evaluate_controller``'s chunk k keeps its seed whoever flies it, so the cell equals one process's);
rank 0 plans the references (the others then read the cache), records, writes and prints.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.checkpoint import atomic_write_text
from acmpc.controller_registry import controller_spec
from acmpc.studies.cells import check_runs, open_study, reusable, run_label, run_lists, save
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
LEARNED = ("acmlp", "acmpc")
NAMES = {"acmlp": "AC-MLP", "mpc": "MPC", "l1mpc": "L1-MPC", "acmpc": "AC-MPC"}
SETTINGS = ("horizontal", "vertical", "vertical_wind")  # the nominal protocol's
GUST = (11.5, 0.0, 0.0), 8.0, 10.0  # N (world), z band (m): the nominal protocol's gust (+x)
PROTOCOLS = ("paper", "nominal")
GUST_N, GUST_BAND = 11.5, (8.0, 10.0)  # the paper protocol's gust: N along each direction, z band (m)
GUST_DIRECTIONS = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0)}
#: what the paper protocol asks of a learned run's training (checkpoint config field: value)
TRAINING = {"aero_model": "nominal", "start_cube": 1.0, "randomize": None}
WORLD = "realistic"  # the paper protocol's world (the paper: its BEM simulator)


def gust_disturbance(direction: str | None = None):
    """The gust as a ``RegionForce``: the nominal protocol's (+x, ``GUST``) or ``GUST_N`` along ``direction``."""
    from quadrace.sim import RegionForce

    if direction is None:
        f, zmin, zmax = GUST
    else:
        f, (zmin, zmax) = gust_force(direction), GUST_BAND
    return RegionForce(force=f, box_min=(-math.inf, -math.inf, zmin), box_max=(math.inf, math.inf, zmax))


def gust_force(direction: str) -> tuple[float, float, float]:
    if direction not in GUST_DIRECTIONS:
        raise ConfigError(f"gust direction '{direction}': known are {', '.join(GUST_DIRECTIONS)}")
    return tuple(GUST_N * c for c in GUST_DIRECTIONS[direction])


def paper_settings(directions: Sequence[str]) -> tuple[str, ...]:
    """The paper protocol's settings: horizontal, vertical, one vertical gust setting per direction."""
    return ("horizontal", "vertical", *(f"vertical_gust{d}" for d in directions))


def run_table1(out: str | Path, runs: Mapping[tuple[str, str], str | Sequence[str]], episodes: int = 10_000,
               start_cube: float = 3.0, thrust_margin: float = 0.8, rate_margin: float = 0.8, gate_tol: float = 0.05,
               seed: int = 12345, chunk: int = 1024, only: list[str] | None = None, fresh: bool = False,
               nodes: int = 20, log=print, ctx=None, tracking=None, l1=None, protocol: str = "paper",
               gust_directions: Sequence[str] | None = None,
               allow_off_protocol: bool = False) -> dict[str, Any] | None:
    """``runs``: {(agent, track): run folder, or a list of folders (its seeds; the paper protocol only)} for the
    learned controllers (missing ones are left out and said so). Returns the result dict (also in
    ``out/table1.json``; ``out/table1.md`` is the table). An ``out`` holding a Table I with other settings is
    refused unless ``fresh``. ``ctx`` (``acmpc.distributed.DistContext``): a rank of a distributed study; only
    rank 0 returns the result (the others None). ``tracking`` (``TrackingSettings``) / ``l1`` (``L1Settings``):
    the model-based rows' settings (None: the defaults). ``protocol``: ``paper`` or ``nominal`` (module doc);
    ``gust_directions`` (paper protocol; None: all four of ``GUST_DIRECTIONS``); ``allow_off_protocol``: fly
    learned runs whose training differs from ``TRAINING`` (each cell records its run's training; the table
    names such runs)."""
    from acmpc.distributed import DistContext

    if protocol not in PROTOCOLS:
        raise ConfigError(f"Table I protocol '{protocol}': known are {' and '.join(PROTOCOLS)}")
    ctx = ctx or DistContext()
    if not ctx.is_main:
        log = _quiet
    lists = {}
    for (agent, track), folders in runs.items():
        if track not in ("horizontal", "vertical"):
            raise ConfigError(f"--run {agent}:{track}=...: the learned Table I cells are on horizontal|vertical")
        check_runs({agent: folders})
        lists[(agent, track)] = run_lists({agent: folders})[agent]
    for ctl in only or ():
        if ctl not in CONTROLLERS:
            raise ConfigError(f"unknown Table I controller '{ctl}' (known: {', '.join(CONTROLLERS)})")
    if protocol == "nominal":
        if gust_directions is not None and list(gust_directions) != ["+x"]:
            raise ConfigError(f"gust directions {list(gust_directions)}: the nominal protocol flies the gust "
                              "along +x only (the paper protocol takes the four directions)")
        several = {f"{a}:{t}": f for (a, t), f in lists.items() if len(f) > 1}
        if several:
            raise ConfigError(f"the nominal protocol takes one run per cell, got several: {several} (the paper "
                              "protocol takes one per seed)")
        return _run_nominal(out, {k: f[0] for k, f in lists.items()}, episodes, start_cube, thrust_margin,
                            rate_margin, gate_tol, seed, chunk, only, fresh, nodes, log, ctx, tracking, l1)
    directions = list(GUST_DIRECTIONS) if gust_directions is None else list(gust_directions)
    if not directions or len(set(directions)) < len(directions):
        raise ConfigError(f"gust directions {directions}: give each of {', '.join(GUST_DIRECTIONS)} at most once, "
                          "at least one")
    for d in directions:
        gust_force(d)
    return _run_paper(out, lists, episodes, start_cube, thrust_margin, rate_margin, gate_tol, seed, chunk, only,
                      fresh, nodes, log, ctx, tracking, l1, directions, allow_off_protocol)


def _common_settings(settings: dict[str, Any], nodes: int, tracking, l1) -> dict[str, Any]:
    if nodes != 20:  # (kept out of the default settings so older result folders still resume)
        settings["nodes"] = nodes
    if tracking is not None:  # (likewise: only what differs from the defaults is recorded)
        settings["tracking"] = dataclasses.asdict(tracking)
    if l1 is not None:
        settings["l1"] = dataclasses.asdict(l1)
    return settings


def _references(out: Path, ctx, thrust_margin: float, rate_margin: float, gate_tol: float,
                nodes: int) -> dict[str, tuple[str, float]]:
    """{track: (reference file, lap time)} of horizontal and vertical, planned (cached) by rank 0."""
    from acmpc.baselines.plan_files import plan_cached
    from acmpc.baselines.planner import PlanSettings
    from acmpc.distributed import gather_objects
    from quadrace.drone import load_drone
    from quadrace.track import load_track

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
    return refs


def _cell(s: dict[str, Any], kw: dict[str, Any], t0: float) -> dict[str, Any]:
    cell = {k: s[k] for k in ("success_rate", "mean_speed", "lap_time_mean", "gates_passed_mean", "crashes",
                              "mpc_failures", "controller_ms_per_step", "episodes")}
    cell.update({"source": kw.get("run") or kw.get("reference"), "wall_s": time.perf_counter() - t0})
    if "mpc_model" in s:
        cell.update({k: s[k] for k in ("mpc_model", "mpc_lead")})
    return cell


def _run_nominal(out, runs: dict[tuple[str, str], str], episodes, start_cube, thrust_margin, rate_margin, gate_tol,
                 seed, chunk, only, fresh, nodes, log, ctx, tracking, l1) -> dict[str, Any] | None:
    from acmpc.evaluate import evaluate_controller

    settings = {"episodes": episodes, "start_cube": start_cube, "thrust_margin": thrust_margin,
                "rate_margin": rate_margin, "gate_tol": gate_tol, "seed": seed, "gust": GUST}
    path, result = open_study(out, "table1", _common_settings(settings, nodes, tracking, l1), fresh=fresh)
    out = path.parent
    refs = _references(out, ctx, thrust_margin, rate_margin, gate_tol, nodes)
    result["references"] = {k: {"file": v[0], "lap_time": v[1]} for k, v in refs.items()}
    for ctl in only or CONTROLLERS:
        for setting in SETTINGS:
            key = f"{ctl}/{setting}"
            if key in result["cells"]:
                continue
            track = "vertical" if setting.startswith("vertical") else "horizontal"
            overrides = {"disturbances": [gust_disturbance()]} if setting == "vertical_wind" else None
            if controller_spec(ctl).source == "reference":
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
            cell = result["cells"][key] = _cell(s, kw, t0)
            save(path, result)
            log(f"  {key}: success {100 * cell['success_rate']:.2f} %, speed {cell['mean_speed']:.2f} m/s "
                f"({cell['wall_s']:.0f} s)")
    if not ctx.is_main:
        return None
    md = format_table1(result)
    atomic_write_text(out / "table1.md", md)
    result["markdown"] = md
    return result


def training_identity(agent: str, track: str, folder: str | Path) -> dict[str, Any]:
    """What a learned cell of the paper protocol is measured on (``cells.run_identity``'s fields: run, track,
    samples, seed) and how the run was trained (``train_aero_model``, ``train_start_cube``, ``train_randomize``),
    from its checkpoint; the run's agent must be ``agent``."""
    from acmpc.checkpoint import checkpoint_path, load_checkpoint
    from acmpc.config import TrainConfig

    ckpt = load_checkpoint(folder)
    cfg = TrainConfig.from_checkpoint(ckpt["config"], source=str(folder))
    where = f"--run {agent}:{track}={folder} ({checkpoint_path(folder)}, checkpoint config)"
    if cfg.agent != agent:
        raise ConfigError(f"{where}: agent is {cfg.agent}, not {agent}")
    return {"run": str(Path(folder).resolve()), "track": cfg.track, "samples": int(ckpt.get("samples", 0)),
            "seed": cfg.seed, "train_aero_model": cfg.aero_model, "train_start_cube": cfg.start_cube,
            "train_randomize": cfg.randomize, "checkpoint": str(checkpoint_path(folder))}


def off_protocol(ident: dict[str, Any], track: str) -> list[tuple[str, Any, Any]]:
    """(field, run's value, protocol's value) for each way a run's training differs from the paper protocol's
    (``TRAINING``; its track must be the cell's)."""
    bad = []
    if ident["track"] != track and Path(str(ident["track"])).stem != track:
        bad.append(("track", ident["track"], track))
    for field, want in TRAINING.items():
        have = ident[f"train_{field}"]
        same = (have is None and want is None) if want is None or have is None else (
            math.isclose(have, want) if isinstance(want, float) else have == want)
        if not same:
            bad.append((field, have, want))
    return bad


def _run_paper(out, lists: dict[tuple[str, str], list[str]], episodes, start_cube, thrust_margin, rate_margin,
               gate_tol, seed, chunk, only, fresh, nodes, log, ctx, tracking, l1, directions: list[str],
               allow_off_protocol: bool) -> dict[str, Any] | None:
    from acmpc.evaluate import evaluate_controller

    idents: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for (agent, track), folders in lists.items():  # every run checked before anything is flown
        idents[(agent, track)] = []
        for folder in folders:
            ident = training_identity(agent, track, folder)
            bad = off_protocol(ident, track)
            if bad and not allow_off_protocol:
                field, have, want = bad[0]
                raise ConfigError(
                    f"--run {agent}:{track}={folder}: {ident['checkpoint']} (checkpoint config) has {field} = "
                    f"{have!r}; the paper protocol flies policies trained on the {track} track, nominal world "
                    f"(aero_model 'nominal', no randomize) from a 1 m start cube (start_cube 1.0): train one so, "
                    "or pass --allow-off-protocol-runs to fly it anyway (the table then names it)")
            ident["off_protocol"] = [list(b) for b in bad]
            idents[(agent, track)].append(ident)
    settings = {"protocol": "paper", "world": WORLD, "episodes": episodes, "start_cube": start_cube,
                "thrust_margin": thrust_margin, "rate_margin": rate_margin, "gate_tol": gate_tol, "seed": seed,
                "gust": {"force_n": GUST_N, "z": list(GUST_BAND), "directions": directions},
                "training": dict(TRAINING)}
    path, result = open_study(out, "table1", _common_settings(settings, nodes, tracking, l1), fresh=fresh)
    out = path.parent
    refs = _references(out, ctx, thrust_margin, rate_margin, gate_tol, nodes)
    result["references"] = {k: {"file": v[0], "lap_time": v[1]} for k, v in refs.items()}
    result["runs"] = {f"{a}:{t}": [i["run"] for i in ids] for (a, t), ids in idents.items()}
    for ctl in only or CONTROLLERS:
        for setting in paper_settings(directions):
            track = "vertical" if setting.startswith("vertical") else "horizontal"
            direction = setting.removeprefix("vertical_gust") if "gust" in setting else None
            overrides = {"disturbances": [gust_disturbance(direction)]} if direction else None
            if controller_spec(ctl).source == "reference":
                jobs = [(f"{ctl}/{setting}", {"reference": refs[track][0], "tracking": tracking,
                                              "l1": l1 if ctl == "l1mpc" else None}, {})]
            else:
                if not idents.get((ctl, track)):
                    log(f"  {ctl}/{setting}: no {ctl} run for the {track} track given: left out")
                    continue
                jobs = [(cell_key(ctl, setting, i["run"]), {"run": i["run"]}, i) for i in idents[(ctl, track)]]
            for key, kw, ident in jobs:
                if (reusable(result["cells"].get(key), ident) if ident else key in result["cells"]):
                    continue
                t0 = time.perf_counter()
                s = evaluate_controller(ctl, track=track, episodes=episodes, seed=seed, start_cube=start_cube,
                                        aero=WORLD, env_overrides=overrides, chunk=chunk, plots=False,
                                        progress=True, ctx=ctx, **kw)
                if s is None:  # not rank 0: its chunks went into rank 0's summary
                    continue
                cell = _cell(s, kw, t0)
                cell.update({"protocol": "paper", "controller": ctl, "setting": setting, "track": track,
                             "aero_model": s["aero_model"], "start_cube": s["start_cube"], "gust": direction,
                             "gust_force": list(gust_force(direction)) if direction else None})
                if ident:
                    cell.update({**{k: v for k, v in ident.items() if k != "track"}, "train_track": ident["track"],
                                 "label": run_label(ident["run"])})
                result["cells"][key] = cell
                save(path, result)
                log(f"  {key}: success {100 * cell['success_rate']:.2f} %, speed {cell['mean_speed']:.2f} m/s "
                    f"({cell['wall_s']:.0f} s)")
    if not ctx.is_main:
        return None
    save(path, result)
    md = format_table1(result)
    atomic_write_text(out / "table1.md", md)
    result["markdown"] = md
    return result


def cell_key(ctl: str, setting: str, run: str | None = None) -> str:
    """A cell's key in ``table1.json``: ``CTL/SETTING`` (model-based), ``CTL/SETTING/RUN`` (a learned run)."""
    return f"{ctl}/{setting}" if run is None else f"{ctl}/{setting}/{run}"


def _quiet(*_args: Any, **_kw: Any) -> None:
    pass


# --- the AC-MPC minus AC-MLP difference and its interval

def welch_interval(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """(mean(a) - mean(b), lower, upper): Welch's t interval for the difference of two means from the samples
    ``a`` and ``b`` (>= 2 values each; unequal variances, Welch-Satterthwaite degrees of freedom)."""
    from scipy.stats import t as student_t

    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size < 2 or b.size < 2:
        raise ValueError(f"Welch's interval needs >= 2 values per group, got {a.size} and {b.size}")
    d = float(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se = math.sqrt(va + vb)
    if se == 0.0:
        return d, d, d
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    h = float(student_t.ppf(0.5 + level / 2, df)) * se
    return d, d - h, d + h


def wilson_interval(k: float, n: float, level: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval of a proportion, ``k`` successes in ``n`` trials."""
    from scipy.stats import norm

    if n <= 0:
        raise ValueError(f"Wilson's interval needs n > 0, got {n}")
    z = float(norm.ppf(0.5 + level / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def newcombe_interval(k1: float, n1: float, k2: float, n2: float,
                      level: float = 0.95) -> tuple[float, float, float]:
    """(p1 - p2, lower, upper): Newcombe's hybrid score interval for a difference of two proportions (his method
    10: from the two Wilson intervals), ``k1`` of ``n1`` against ``k2`` of ``n2``."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, level)
    l2, u2 = wilson_interval(k2, n2, level)
    d = p1 - p2
    return d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def difference_interval(a: Sequence[float], b: Sequence[float], n_a: Sequence[int], n_b: Sequence[int],
                        level: float = 0.95) -> dict[str, Any]:
    """The difference of success rates ``mean(a) - mean(b)`` (each value one seed's rate over its ``n`` starts)
    with its ``level`` interval: Welch's t over the seeds' values when both sides have >= 2 seeds (the spread
    between seeds is in it), else Newcombe's score interval over the starts of all seeds pooled (only the
    spread between starts)."""
    if len(a) >= 2 and len(b) >= 2:
        d, lo, hi = welch_interval(a, b, level)
        method = "welch"
    else:
        k_a, k_b = sum(r * n for r, n in zip(a, n_a, strict=True)), sum(r * n for r, n in zip(b, n_b, strict=True))
        d, lo, hi = newcombe_interval(k_a, sum(n_a), k_b, sum(n_b), level)
        method = "wilson"
    return {"difference": d, "lower": lo, "upper": hi, "method": method, "seeds": [len(a), len(b)], "level": level}


def format_table1(result: dict[str, Any]) -> str:
    """The markdown table of a Table I result (either protocol)."""
    if result["settings"].get("protocol") == "paper":
        return format_paper(result)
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
    note += _tracking_note(s)
    return "\n".join([head, *rows, "", note])


def _tracking_note(s: dict[str, Any]) -> str:
    note = ""
    if "tracking" in s:
        t = s["tracking"]
        note += (f" Tracking MPC: model {t['model']}, collective bound {t['thrust_fraction']:g} of 4 f_max, input "
                 f"lead {t['thrust_lead']:g} s thrust / {t['rate_lead']:g} s rates, reference clock "
                 f"{t.get('clock', 'time')}{', coasting past its end' if t.get('coast') else ''}.")
    if "l1" in s:
        note += f" L1: unmatched feed-forward {'on (mode B)' if s['l1'].get('unmatched_ff') else 'off (mode A)'}."
    return note



def _setting_name(setting: str, directions: Sequence[str]) -> str:
    if setting == "vertical_gust_mean":
        return f"Vertical + gust, mean of {', '.join(directions)}"
    if setting.startswith("vertical_gust"):
        return f"Vertical + gust {setting.removeprefix('vertical_gust')}"
    return setting.capitalize()


def seed_values(result: dict[str, Any], ctl: str, setting: str) -> list[dict[str, Any]]:
    """One entry per seed (learned: per current run; model-based: its one cell) of a paper-protocol setting:
    success, speed, starts, label. ``vertical_gust_mean``: each seed's mean over the gust directions (a seed
    with a direction missing is left out)."""
    s, cells = result["settings"], result["cells"]
    directions = s["gust"]["directions"]
    if setting == "vertical_gust_mean":
        parts = [seed_values(result, ctl, f"vertical_gust{d}") for d in directions]
        by_unit: dict[str, list[dict[str, Any]]] = {}
        for part in parts:
            for v in part:
                by_unit.setdefault(v["unit"], []).append(v)
        return [{"unit": u, "label": vs[0]["label"], "success": float(np.mean([v["success"] for v in vs])),
                 "speed": float(np.mean([v["speed"] for v in vs])), "starts": sum(v["starts"] for v in vs)}
                for u, vs in by_unit.items() if len(vs) == len(directions)]
    track = "vertical" if setting.startswith("vertical") else "horizontal"
    if ctl in LEARNED:
        found = [(r, cells.get(cell_key(ctl, setting, r))) for r in result.get("runs", {}).get(f"{ctl}:{track}", [])]
    else:
        found = [(ctl, cells.get(cell_key(ctl, setting)))]
    out = []
    for unit, c in found:
        if c is None:
            continue
        label = f"s{c['seed']}" if c.get("seed") is not None else c.get("label", "")
        out.append({"unit": unit, "label": label if ctl in LEARNED else "", "success": c["success_rate"],
                    "speed": c["mean_speed"], "starts": c["episodes"]})
    return out


def _mean_std(xs: list[float]) -> str:
    if not xs:
        return "-"
    return f"{np.mean(xs):.2f}" if len(xs) == 1 else f"{np.mean(xs):.2f} +- {np.std(xs, ddof=1):.2f}"


def _per_seed(vs: list[dict[str, Any]], key: str, scale: float) -> str:
    if len(vs) == 1 and not vs[0]["label"]:
        return ""
    return " / ".join(f"{scale * v[key]:.2f}" + (f" ({v['label']})" if v["label"] else "") for v in vs)


def format_paper(result: dict[str, Any]) -> str:
    """Paper protocol: a block of rows per setting (horizontal, vertical, each gust direction, their mean), a row
    per controller with each seed's value and the mean +- std over the seeds, the paper's numbers beside, and
    the AC-MPC - AC-MLP difference of success with its 95 % interval (``difference_interval``)."""
    s = result["settings"]
    directions = s["gust"]["directions"]
    lines = ["| setting | controller | SR % per seed | SR % mean +- std | v m/s per seed | v mean +- std | "
             "paper SR % | paper v m/s |", "|---|---|---|---|---|---|---|---|"]
    methods, seeds = set(), {}
    for setting in (*paper_settings(directions), "vertical_gust_mean"):
        name = _setting_name(setting, directions)
        paper_key = "vertical_wind" if "gust" in setting else setting
        for ctl in CONTROLLERS:
            vs = seed_values(result, ctl, setting)
            if ctl in LEARNED and vs:
                seeds[(ctl, "vertical" if "vertical" in setting else "horizontal")] = len(vs)
            p = PAPER[(ctl, paper_key)]
            lines.append(f"| {name} | {NAMES[ctl]} | {_per_seed(vs, 'success', 100)} | "
                         f"{_mean_std([100 * v['success'] for v in vs])} | {_per_seed(vs, 'speed', 1)} | "
                         f"{_mean_std([v['speed'] for v in vs])} | {p[0]:g} | {p[1]:g} |")
        a, b = seed_values(result, "acmpc", setting), seed_values(result, "acmlp", setting)
        paper_d = PAPER[("acmpc", paper_key)][0] - PAPER[("acmlp", paper_key)][0]
        diff = "-"
        if a and b:
            ci = difference_interval([v["success"] for v in a], [v["success"] for v in b],
                                     [v["starts"] for v in a], [v["starts"] for v in b])
            methods.add(ci["method"])
            how = "Welch t" if ci["method"] == "welch" else "Wilson score"
            diff = (f"{100 * ci['difference']:+.2f} [{100 * ci['lower']:+.2f}, {100 * ci['upper']:+.2f}] "
                    f"({how}, {len(a)} vs {len(b)} seeds)")
        lines.append(f"| {name} | **AC-MPC - AC-MLP** (points, 95 % CI) | | {diff} | | | {paper_d:+.2f} | |")
    refs = result.get("references", {})
    seeds_txt = ", ".join(f"{NAMES[c]} {t} {n}" for (c, t), n in sorted(seeds.items())) or "none flown"
    note = (f"Paper protocol: every cell on the {s['world']} world (aero_model {s['world']}); {s['episodes']} starts "
            f"per cell (seed {s['seed']}), uniform in a {s['start_cube']} m cube around the start. Learned cells: "
            f"one run per training seed, each trained on the nominal world from a "
            f"{s['training']['start_cube']:g} m start cube (seeds per cell: {seeds_txt}); each seed's value, then "
            f"mean +- sample std over the seeds. Gust: {s['gust']['force_n']} N along world "
            f"{', '.join(directions)} (one setting each) for z in [{s['gust']['z'][0]}, {s['gust']['z'][1]}] m, "
            "and the mean of the directions (per seed); the paper does not give its direction, its gust number "
            "stands beside each. Difference: AC-MPC minus AC-MLP success in percentage points, 95 % interval ")
    how = []
    if "welch" in methods:
        how.append("Welch t over the seeds' values (both agents with >= 2 seeds)")
    if "wilson" in methods:
        how.append("Newcombe's hybrid Wilson score interval over the pooled starts (an agent with one seed: the "
                   "spread between seeds is not in it)")
    note += ("; ".join(how) or "Welch t over the seeds' values, or Wilson score over the starts with one seed") + "."
    note += (f" MPC / L1-MPC track references planned at {s['thrust_margin']:g} thrust and {s['rate_margin']:g} "
             f"rate margin, gate tolerance {s['gate_tol']} m (" + ", ".join(
                 f"{k} {v['lap_time']:.3f} s" for k, v in refs.items()) + ").")
    off = sorted({(c.get("label", ""), tuple(map(tuple, c["off_protocol"]))) for c in result["cells"].values()
                  if c.get("off_protocol") and c.get("run") in {r for rs in result.get("runs", {}).values()
                                                                for r in rs}})
    if off:
        note += " Runs trained off the protocol (--allow-off-protocol-runs): " + "; ".join(
            f"{label}: " + ", ".join(f"{f} {have!r} (protocol {want!r})" for f, have, want in bad)
            for label, bad in off) + "."
    note += _tracking_note(s)
    return "\n".join([*lines, "", note])
