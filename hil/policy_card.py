"""A shipped policy's card: ``NAME.json`` beside an exported ``NAME.qpol`` (``quadrace export --card``), read
back by ``hil.shipped.card``."""

from __future__ import annotations

import json
from pathlib import Path

from quadrace import ConfigError

LICENSE = "MIT"  # the project's (LICENSE, pyproject's ``license``): a card says the shipped weights are under it too


def card_matrix(run: str | Path) -> Path:
    """The run's ``eval_matrix.json`` a card needs (checked before anything is exported)."""
    matrix = Path(run) / "eval_matrix.json"
    if not matrix.exists():
        raise ConfigError(f"{run}: no eval_matrix.json; run 'quadrace eval {run} --matrix' before writing a card")
    return matrix


def write_card(policy_file: str | Path, run: str | Path) -> Path:
    """``NAME.json`` beside an exported ``NAME.qpol``: the run it came from, what it was trained on (world,
    randomization profile and ranges), samples and training wall time (from ``metrics.jsonl``), and the run's
    ``eval_matrix.json`` (``quadrace eval RUN --matrix``, required: a shipped policy says what it flies), its
    flight envelope (hil.flight_envelope: 16 realistic episodes; ``fly`` sets its race limits from it) and the
    license the exported weights are under (``LICENSE``)."""
    import datetime

    from acmpc.checkpoint import atomic_write_text
    from acmpc.config import TrainConfig
    from acmpc.seeds import read_metrics
    from hil.flight_envelope import measure_envelope
    from quadrace.drone import load_drone
    from quadrace.randomization import load_profile

    run, policy_file = Path(run), Path(policy_file)
    matrix = card_matrix(run)
    cfg = TrainConfig.from_yaml(run / "config.yaml")
    rows = read_metrics(run)
    if not rows and (run / "best.json").exists():  # RUN/best (a selection): its run's rows up to its iteration
        best = json.loads((run / "best.json").read_text())
        rows = [r for r in read_metrics(run.parent) if r.get("iteration", 0) <= best["iteration"]]
    profile = load_profile(cfg.randomize, load_drone(cfg.drone)) if cfg.randomize else None
    world = f"{cfg.aero_model} world" + (f" + plant randomization profile '{profile.name}' {profile.ranges}"
                                         if profile else "")
    trained = datetime.datetime.fromtimestamp((run / "checkpoint.pt").stat().st_mtime, datetime.UTC)
    info = {"name": policy_file.stem, "license": LICENSE, "run": f"{run} (seed {cfg.seed})", "trained_on": world,
            "agent": cfg.agent, "track": cfg.track, "drone": cfg.drone, "samples": rows[-1]["samples"] if rows else 0,
            "train_wall_min": round(sum(r.get("rollout_s", 0) + r.get("update_s", 0) for r in rows) / 60, 1),
            "trained": trained.strftime("%Y-%m-%d"), "eval": json.loads(matrix.read_text()),
            "config": cfg.to_dict(), "envelope": measure_envelope(str(policy_file)).to_dict()}
    path = policy_file.with_suffix(".json")
    atomic_write_text(path, json.dumps(info, indent=1, default=float) + "\n")
    return path
