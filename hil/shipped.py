"""Shipped policies: exported policy files in ``assets/policies/`` (``NAME.qpol``, written by ``quadrace export``,
and ``NAME.json``: the run it came from, what it was trained on and its evaluation), flown by name:
``quadrace fly --policy NAME``. A name that is not shipped is refused with the list of those that are."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from quadrace import ASSETS_DIR, ConfigError

POLICY_DIR = ASSETS_DIR / "policies"


def shipped() -> dict[str, Path]:
    """{name: policy file} of every shipped policy."""
    return {p.stem: p for p in sorted(POLICY_DIR.glob("*.qpol"))}


def card(name: str) -> dict[str, Any]:
    """The shipped policy's ``NAME.json`` (training and evaluation record)."""
    path = POLICY_DIR / f"{name}.json"
    if not path.exists():
        raise ConfigError(f"shipped policy '{name}' has no {path.name}")
    return json.loads(path.read_text())


def policy_track(spec: str) -> str:
    """The track a policy (shipped name or ``.qpol``) was trained on: its card's, else its manifest's."""
    name = Path(spec).stem
    if (POLICY_DIR / f"{name}.json").exists():
        return card(name)["track"]
    from hil.export import load_policy

    return load_policy(resolve(spec)).manifest["track"]["name"]


def card_matrix(run: str | Path) -> Path:
    """The run's ``eval_matrix.json`` a card needs (checked before anything is exported)."""
    matrix = Path(run) / "eval_matrix.json"
    if not matrix.exists():
        raise ConfigError(f"{run}: no eval_matrix.json; run 'quadrace eval {run} --matrix' before writing a card")
    return matrix


def write_card(policy_file: str | Path, run: str | Path) -> Path:
    """``NAME.json`` beside an exported ``NAME.qpol``: the run it came from, what it was trained on (world,
    randomization profile and ranges), samples and training wall time (from ``metrics.jsonl``), and the run's
    ``eval_matrix.json`` (``quadrace eval RUN --matrix``, required: a shipped policy says what it flies), and its
    flight envelope (hil.flight_envelope: 16 realistic episodes; ``fly`` sets its race limits from it)."""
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
    profile = load_profile(cfg.randomize, load_drone(cfg.drone)) if cfg.randomize else None
    world = f"{cfg.aero_model} world" + (f" + plant randomization profile '{profile.name}' {profile.ranges}"
                                         if profile else "")
    trained = datetime.datetime.fromtimestamp((run / "checkpoint.pt").stat().st_mtime, datetime.UTC)
    info = {"name": policy_file.stem, "run": f"{run} (seed {cfg.seed})", "trained_on": world, "agent": cfg.agent,
            "track": cfg.track, "drone": cfg.drone, "samples": rows[-1]["samples"] if rows else 0,
            "train_wall_min": round(sum(r.get("rollout_s", 0) + r.get("update_s", 0) for r in rows) / 60, 1),
            "trained": trained.strftime("%Y-%m-%d"), "eval": json.loads(matrix.read_text()),
            "config": cfg.to_dict(), "envelope": measure_envelope(str(policy_file)).to_dict()}
    path = policy_file.with_suffix(".json")
    atomic_write_text(path, json.dumps(info, indent=1, default=float) + "\n")
    return path


def resolve(spec: str) -> str:
    """A --policy value -> what ``PolicyRunner`` loads: builtin/reference specs and existing files as they are,
    a shipped name -> its file; a bare name that is not shipped -> ConfigError listing the shipped ones."""
    if spec.startswith(("builtin:", "reference:")) or Path(spec).exists():
        return spec
    names = shipped()
    if spec in names:
        return str(names[spec])
    if "/" not in spec and "." not in spec:
        listed = ", ".join(names) if names else "none"
        raise ConfigError(f"--policy {spec!r}: no such file and no shipped policy of that name (shipped: {listed}; "
                          f"{POLICY_DIR}); or builtin:gates / builtin:hover / an export file")
    return spec  # a file path that does not exist: the loader says so
