"""Learning-curve studies: ``quadrace study cost | mpve | exploration``.

Each study is a set of *arms* (named ``TrainConfig`` changes on one base config) trained for several seeds
each (``acmpc.seeds.train_seed_groups``, all arms in one pool of ``jobs`` processes; ``OUT/<arm>/s<seed>/`` are
ordinary, resumable run folders; a finished seed is reused), then compared on the same axes: training success
and return against samples (mean and min-max band over seeds, one PNG), and a table with the final eval (64
deterministic starts per seed), samples to 90 % training success and wall time per run, then the same seed by
seed.

- ``cost``: AC-MPC with the diagonal, Cholesky and full cost maps (the paper: diagonal learns best);
- ``mpve``: AC-MPC with and without model-predictive value expansion at GAE lambda 0.5 / 0.8 / 0.95 (the paper:
  MPVE helps most at low lambda, at a training-time cost);
- ``exploration``: the initial log-std of both agents (the paper uses a lower one for AC-MPC).
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.checkpoint import atomic_write_text
from acmpc.config import TrainConfig
from acmpc.seeds import copy_finished_runs, read_metrics, train_seed_groups
from acmpc.studies.cells import check_no_other_study
from quadrace.atomic import save_figure

STUDIES: dict[str, dict[str, dict[str, Any]]] = {
    "cost": {c: {"agent": "acmpc", "cost": c} for c in ("diag", "cholesky", "full")},
    "mpve": {f"{'mpve' if m else 'no_mpve'}_lambda{lam}": {"agent": "acmpc", "mpve": m, "gae_lambda": lam}
             for lam in (0.5, 0.8, 0.95) for m in (False, True)},
    "exploration": {f"{a}_logstd{v:+.1f}": {"agent": a, "init_log_std": v}
                    for a in ("acmlp", "acmpc") for v in (-2.0, -1.2, -0.5, 0.0)},
}
PAPER = {
    "cost": "diagonal cost map learns best (Cholesky and full slower / lower)",
    "mpve": "MPVE helps most at low lambda, and costs training time",
    "exploration": "a lower initial std for AC-MPC than for AC-MLP",
}
#: ``--quick``: a seconds-scale check of the machinery (hover, tiny networks), not of the science
QUICK = dict(track="hover", drones=4, n_steps=16, iterations=2, hidden=[16, 16], minibatch_size=32, epochs=1,
             eval_episodes=2, threads=1)


def run_curves(study: str, out: str | Path, base: TrainConfig, seeds: list[int], jobs: int = 1,
               quick: bool = False, only: list[str] | None = None, reuse: list[str | Path] = (),
               from_json: list[str | Path] = (), log=print) -> dict[str, Any]:
    """``reuse``: folders of other studies / multi-seed jobs whose finished runs of an arm's exact configuration
    and seed are copied in instead of trained again (``acmpc.seeds.copy_finished_runs``). ``from_json``: saved
    study JSONs (``docs/results_data/*.json``) whose arms give every arm's rows and curves instead of run folders
    (``arms_from_json``): nothing trains, the table and figure are rebuilt from the numbers kept."""
    from quadrace import ConfigError

    if study not in STUDIES:
        raise ConfigError(f"unknown learning-curve study {study!r} (known: {', '.join(STUDIES)})")
    arms = STUDIES[study]
    if only:
        unknown = [a for a in only if a not in arms]
        if unknown:
            raise ConfigError(f"--only {unknown}: the {study} study's arms are {', '.join(arms)}")
        arms = {a: arms[a] for a in only}
    if quick:
        base = dataclasses.replace(base, **QUICK)
    out = Path(out)
    check_no_other_study(out, study)
    out.mkdir(parents=True, exist_ok=True)
    res: dict[str, Any] = {"study": study, "seeds": seeds, "base": base.to_dict(), "arms": {}, "paper": PAPER[study]}
    if from_json:
        if reuse:
            raise ConfigError("--from-json reads saved results and trains nothing: give it without --reuse")
        res["arms"] = arms_from_json(base, seeds, arms, list(from_json))
        for arm, a in res["arms"].items():
            log(f"{study}/{arm}: {a['change']} x seeds {seeds} <- {a['from_json']} ({a['from_json_arm']})")
        return _write(res, out, study)
    groups = []
    for arm, change in arms.items():
        cfg = dataclasses.replace(base, **change).validate()
        log(f"{study}/{arm}: {change} x seeds {seeds}")
        if reuse:
            copy_finished_runs(cfg, seeds, out / arm, list(reuse), log=log)
        groups.append((cfg, seeds, out / arm))
    results = train_seed_groups(groups, jobs=jobs, progress=False)  # every arm's runs in one pool of jobs
    for (arm, change), result in zip(arms.items(), results, strict=True):
        res["arms"][arm] = {"change": change, "spread": result["spread"],
                            "rows": [_row_summary(r) for r in result["rows"]],
                            "curves": [_curve(Path(r["run"])) for r in result["rows"]]}
    return _write(res, out, study)


def arms_from_json(base: TrainConfig, seeds: list[int], arms: dict[str, dict[str, Any]],
                   sources: list[str | Path]) -> dict[str, Any]:
    """Each arm of ``arms`` (name -> TrainConfig change on ``base``) from saved study JSONs: the first arm of a
    source whose base plus change is the same training config (every field, budget and eval_episodes included,
    but threads / select_every / the base seed; agent defaults resolved) and whose rows are ``seeds`` in order.
    The cost study's ``diag`` arm is found for the exploration study's ``acmpc_logstd-1.2`` that way. Raises
    ConfigError naming every arm not found, with the nearest candidate's differing fields."""
    from acmpc.seeds import NOT_SHAPING, differing_fields, resolved_config_dict
    from quadrace import ConfigError

    ignore = NOT_SHAPING - {"iterations", "total_samples", "eval_episodes"}  # the budget and the eval count
    loaded = []
    for path in sources:
        try:
            data = json.loads(Path(path).read_text())
            for name, a in data["arms"].items():  # what the table and figure read of each arm
                if lacking := [k for k in ("change", "spread", "rows", "curves") if k not in a]:
                    raise KeyError(f"arm {name!r} has no {', '.join(lacking)}")
            loaded.append((str(path), data["base"], data["arms"]))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError(f"--from-json {path}: not a study's JSON ({type(exc).__name__}: {exc})") from None
    found, missing = {}, []
    for arm, change in arms.items():
        want_cfg = dataclasses.replace(base, **change).validate()
        want = resolved_config_dict(want_cfg)
        nearest: tuple[int, str] | None = None
        for path, src_base, src_arms in loaded:
            for name, a in src_arms.items():
                got = resolved_config_dict(TrainConfig.from_dict({**src_base, **a["change"]}, source=path))
                diff = [f"{k}: {got[k]!r} (want {want.get(k)!r})"
                        for k in differing_fields(TrainConfig(**got), want_cfg, ignore)]
                have = [r.get("seed") for r in a["rows"]]
                if have != seeds:
                    diff.append(f"seeds {have} (want {seeds})")
                if not diff:
                    found[arm] = {**a, "change": change, "from_json": path, "from_json_arm": name}
                    break
                if nearest is None or len(diff) < nearest[0]:
                    nearest = (len(diff), f"nearest: {path}'s {name!r}, which differs in " + "; ".join(diff))
            if arm in found:
                break
        else:
            missing.append(f"{arm} ({nearest[1] if nearest else 'no arms in the sources'})")
    if missing:
        raise ConfigError(f"--from-json {', '.join(map(str, sources))}: no saved arm with the config and seeds "
                          f"of: " + "; ".join(missing))
    return found


def _write(res: dict[str, Any], out: Path, study: str) -> dict[str, Any]:
    """The table, figure and JSON of ``res`` under ``out`` (``<study>.md / .png / .json``)."""
    res["markdown"] = format_table(res)
    res["png"] = str(out / f"{study}.png")
    plot(res, res["png"])
    atomic_write_text(out / f"{study}.json", json.dumps(res, indent=1, default=float))
    atomic_write_text(out / f"{study}.md", res["markdown"] + "\n")
    return res


def _row_summary(r: dict[str, Any]) -> dict[str, Any]:
    keep = ("seed", "run", "samples", "eval_success_rate", "eval_lap_time", "eval_gates_passed",
            "samples_to_train_success_0.9", "extended_from_samples", "copied_from")
    return {k: r.get(k) for k in keep}


def _curve(run: Path) -> dict[str, list[float]]:
    """samples, training success, return, policy std (pre-squash, mean of the four action axes; None in rows
    that did not log it) and cumulative wall time (s, rollout + update) per iteration."""
    rows = read_metrics(run)
    wall = np.cumsum([r.get("rollout_s", 0.0) + r.get("update_s", 0.0) for r in rows]).tolist()
    return {"samples": [r["samples"] for r in rows], "success_rate": [r.get("success_rate") for r in rows],
            "return": [r.get("return") for r in rows], "std": [_mean_std(r) for r in rows], "wall_s": wall}


def _mean_std(row: dict[str, Any]) -> float | None:
    stds = [row.get(f"std_{k}") for k in ("c", "wx", "wy", "wz")]
    return None if any(v is None for v in stds) else float(np.mean(stds))


def format_table(res: dict[str, Any]) -> str:
    budgets = sorted({r["samples"] for a in res["arms"].values() for r in a["rows"] if r.get("samples")})
    budget = " / ".join(f"{b / 1e6:g} M" for b in budgets) or "-"
    lines = [f"**{res['study']}** ({len(res['seeds'])} seeds each: {res['seeds']}; {budget} samples per run); "
             f"the paper: {res['paper']}", "",
             "| arm | change | eval success, mean (min-max) | lap (s) | eval gates | training return, last 5 "
             "iterations | policy std, last iteration | samples to 90 % training success | wall per run (min) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for arm, a in res["arms"].items():
        s, lap, n90 = a["spread"]["eval_success_rate"], a["spread"]["eval_lap_time"], \
            a["spread"]["samples_to_train_success_0.9"]
        walls = [c["wall_s"][-1] / 60 for c in a["curves"] if c["wall_s"]]
        change = ", ".join(f"{k}={v}" for k, v in a["change"].items())
        gates = a["spread"]["eval_gates_passed"]
        lines.append(f"| {arm} | {change} | {100 * s['mean']:.1f} % ({100 * s['min']:.0f}-{100 * s['max']:.0f}) | "
                     + ("-" if lap["n"] == 0 else f"{lap['mean']:.2f}") + " | "
                     + ("-" if gates["n"] == 0 else f"{gates['mean']:.2f}") + " | "
                     + _final_return(a["curves"]) + " | " + _final_std(a["curves"]) + " | "
                     + ("never" if n90["n"] == 0 else f"{n90['mean'] / 1e6:.2f} M ({n90['n']} of "
                                                      f"{len(a['rows'])} seeds)")
                     + (f" | {np.mean(walls):.1f} |" if walls else " | - |"))
    lines += ["", *format_seed_table(res)]
    copied = [f"{arm} s{r['seed']} <- {r['copied_from']}" for arm, a in res["arms"].items() for r in a["rows"]
              if r.get("copied_from")]
    if copied:  # said, so nobody counts one run twice across studies without knowing
        lines += ["", "Runs copied from other studies (same config and seed): " + "; ".join(copied)]
    read = [f"{arm} <- {a['from_json']} ({a['from_json_arm']})" for arm, a in res["arms"].items()
            if a.get("from_json")]
    if read:
        lines += ["", "Arms read from saved study JSONs (`--from-json`, nothing retrained): " + "; ".join(read)]
    return "\n".join(lines)


def format_seed_table(res: dict[str, Any]) -> list[str]:
    """The same arms seed by seed (values ``a / b / c`` in the order of each arm's seeds): with three seeds a mean
    hides whether one seed failed or all flew a little worse. "Training success at half the budget" is the last
    iteration at or below half of the run's samples: whether the result needed the whole budget."""
    lines = ["Per seed (each cell: the arm's seeds in order, " + " / ".join(f"s{s}" for s in res["seeds"]) + "):", "",
             "| arm | eval success (%) | lap (s) | eval gates | first 90 % training success | training success at "
             "half the budget | policy std, last iteration | wall (min) |", "|---|---|---|---|---|---|---|---|"]

    def cell(values, fmt):
        return " / ".join("-" if v is None else fmt(v) for v in values)

    for arm, a in res["arms"].items():
        rows, curves = a["rows"], a["curves"]
        lines.append(" | ".join([
            f"| {arm}",
            cell([None if r.get("eval_success_rate") is None else 100 * r["eval_success_rate"] for r in rows],
                 lambda v: f"{v:.0f}"),
            cell([r.get("eval_lap_time") for r in rows], lambda v: f"{v:.2f}"),
            cell([r.get("eval_gates_passed") for r in rows], lambda v: f"{v:.1f}"),
            " / ".join("-" if r.get("eval_success_rate") is None else "never" if r.get(
                "samples_to_train_success_0.9") is None else f"{r['samples_to_train_success_0.9'] / 1e6:.2f} M"
                       for r in rows),
            cell([_success_at(c, r.get("samples"), 0.5) for r, c in zip(rows, curves, strict=True)],
                 lambda v: f"{v:.2f}"),
            cell([c["std"][-1] if c.get("std") else None for c in curves], lambda v: f"{v:.3f}"),
            cell([c["wall_s"][-1] / 60 if c["wall_s"] else None for c in curves], lambda v: f"{v:.1f}"),
        ]) + " |")
    return lines


def _success_at(curve: dict[str, list[float]], samples: float | None, fraction: float) -> float | None:
    """Training success of the last iteration at or below ``fraction`` of ``samples`` (None if there is none)."""
    if not samples:
        return None
    at = [v for n, v in zip(curve["samples"], curve["success_rate"], strict=True) if n <= fraction * samples]
    return at[-1] if at else None


def _final_return(curves: list[dict[str, list[float]]], last: int = 5) -> str:
    """Mean episode return of each seed's last ``last`` iterations, averaged over the seeds ("-" if none)."""
    per_seed = [np.mean(r) for c in curves if (r := [v for v in c["return"][-last:] if v is not None])]
    return "-" if not per_seed else f"{np.mean(per_seed):.1f}"


def _final_std(curves: list[dict[str, list[float]]]) -> str:
    """The policy's pre-squash std (mean of the four axes) at each seed's last iteration, averaged over the seeds."""
    last = [c["std"][-1] for c in curves if c.get("std") and c["std"][-1] is not None]
    return "-" if not last else f"{np.mean(last):.3f}"


def plot(res: dict[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    for arm, a in res["arms"].items():
        curves = [c for c in a["curves"] if c["samples"]]
        if not curves:
            continue
        n = min(len(c["samples"]) for c in curves)
        x = np.array(curves[0]["samples"][:n]) / 1e6
        for ax, key in zip(axes, ("success_rate", "return", "std"), strict=True):
            y = np.array([[np.nan if v is None else v for v in c.get(key, [None] * n)[:n]] for c in curves],
                         dtype=float)
            with warnings.catch_warnings():  # iterations without a finished episode are all-NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(y, axis=0)
            ax.plot(x, mean, label=arm)
            if len(curves) > 1:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    ax.fill_between(x, np.nanmin(y, axis=0), np.nanmax(y, axis=0), alpha=0.2)
    axes[0].set(xlabel="samples (M)", ylabel="training success rate", title=res["study"])
    axes[1].set(xlabel="samples (M)", ylabel="episode return")
    axes[2].set(xlabel="samples (M)", ylabel="policy std (pre-squash, mean of 4 axes)", yscale="log")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)
