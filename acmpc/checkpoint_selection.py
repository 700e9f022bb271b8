"""Keep the best policy a run has seen (``select_every``): a fixed deterministic eval on the training world.

PPO's last iterate is not its best: a run can end in a phase where it trades success for speed (the circle
smooth recipe's seed 2 ended at 0.83 training success after 0.93 a few iterations before; docs/training.md).
Every ``select_every`` iterations (and after the last one) the trainer flies the policy mean from
``select_episodes`` fixed starts on the world it trains on: its aero model and, when the run randomizes, the
same ``select_episodes`` plants of its profile each time (drawn with ``SELECT_SEED``). The best score so far
(success rate first, then the mean lap time, then the mean return) is written as ``RUN/best/``, an ordinary
policy folder: ``quadrace eval RUN/best``, ``quadrace export RUN/best``, ``--matrix``.

The selection never sees the test: ``SELECT_SEED`` is not the seed of ``quadrace eval`` / ``--matrix`` (12345),
and the nominal / latency / PX4 rate-loop cells of the matrix are not the training world.

``RUN/best/checkpoint.pt`` holds the policy only (config, networks, normalizer, counters): it evaluates and
exports like a run, it does not resume (resume ``RUN``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from acmpc.checkpoint import CHECKPOINT_NAME, atomic_write_text, save_checkpoint, save_config
from acmpc.trainer_parts import TrainerParts

SELECT_SEED = 777  # starts and plants of the selection eval; never 12345 (the final eval's and the matrix's)
BEST_DIR = "best"


def score(success: float, lap: float, ret: float = 0.0) -> tuple[float, float, float]:
    """Order of two selection evals: higher success first, then the faster mean lap (no lap: worst), then the
    higher mean return (what decides on a task without laps, e.g. hover)."""
    return (float(success), -float(lap) if math.isfinite(lap) else -math.inf, float(ret))


def is_better(new: dict[str, Any], old: dict[str, Any] | None) -> bool:
    """``new`` beats ``old`` (a tie keeps the older one: the choice does not flicker between equals)."""
    return old is None or score(new["success"], new["lap"], new.get("return", 0.0)) > \
        score(old["success"], old["lap"], old.get("return", 0.0))


def training_world_overrides(cfg) -> dict[str, Any]:
    """``EnvConfig`` fields of the run's training world (its randomization profile), for an eval env."""
    if not cfg.randomize:
        return {}
    from quadrace.drone import load_drone
    from quadrace.randomization import load_profile

    return load_profile(cfg.randomize, load_drone(cfg.drone)).env_overrides()


def selection_eval(tr: TrainerParts) -> dict[str, Any]:
    """Fly ``tr``'s policy mean from the fixed selection starts: {"iteration", "samples", "success", "lap",
    "gates", "return"}. Leaves the trainer's torch RNG as it found it (selection does not change training)."""
    from acmpc.evaluate import evaluate_agent

    cfg = tr.cfg
    rng = torch.get_rng_state()
    try:
        s, _, _, _ = evaluate_agent(cfg, tr.agent, tr.norm, episodes=cfg.select_episodes, seed=SELECT_SEED,
                                    env_overrides=training_world_overrides(cfg))
    finally:
        torch.set_rng_state(rng)
    lap = s.get("lap_time_mean")
    return {"iteration": tr.iteration, "samples": tr.samples, "success": float(s["success_rate"]),
            "lap": float(lap) if lap is not None else math.nan, "gates": float(s["gates_passed_mean"]),
            "return": float(s["return_mean"])}


def write_best(tr: TrainerParts, result: dict[str, Any]) -> Path:
    """``RUN/best/``: the policy of ``tr`` now (checkpoint.pt, atomically), config.yaml and best.json."""
    folder = tr.out / BEST_DIR
    folder.mkdir(parents=True, exist_ok=True)
    save_checkpoint(folder / CHECKPOINT_NAME, {
        "config": tr.cfg.to_dict(), "iteration": tr.iteration, "samples": tr.samples,
        "agent": tr.agent.state_dict(), "normalizer": tr.norm.state_dict(), "obs_dim": tr.env.obs_dim,
        "track": tr.cfg.track, "agent_kind": tr.cfg.agent, "selection": result, "policy_only": True})
    save_config(folder / "config.yaml", tr.cfg.to_dict())
    shown = result | {"lap": result["lap"] if math.isfinite(result["lap"]) else None}  # strict JSON: no NaN
    atomic_write_text(folder / "best.json", json.dumps(
        shown | {"selected_on": selection_world(tr.cfg), "seed": SELECT_SEED}, indent=1))
    return folder


def shipped_policy(run: str | Path, cfg) -> Path:
    """The folder a finished run's final eval flies and a user should fly: ``RUN/best`` when the run selects
    (``select_every`` > 0 and a selection was written), else ``RUN`` (its last iterate). A late collapse of PPO
    therefore cannot become the run's result."""
    best = Path(run) / BEST_DIR
    if cfg.select_every and (best / CHECKPOINT_NAME).exists():
        return best
    return Path(run)


def selection_world(cfg) -> str:
    """Which world the selection flies, in words (for best.json and the train command's last line)."""
    plants = f" + {cfg.select_episodes} plants of profile '{cfg.randomize}'" if cfg.randomize else ""
    return f"{cfg.aero_model}{plants}, {cfg.select_episodes} starts (seed {SELECT_SEED})"


def best_after_resume(out: Path, from_checkpoint: dict[str, Any] | None) -> dict[str, Any] | None:
    """The best score a resumed run must beat: the checkpoint's, or ``RUN/best/best.json``'s when that one is
    better (a kill between writing RUN/best and the next checkpoint leaves it newer than the checkpoint; it is
    a policy the run did train, so it is not thrown away)."""
    on_disk = None
    path = Path(out) / BEST_DIR / "best.json"
    if path.exists():
        try:
            data = json.loads(path.read_text())
            on_disk = {k: data[k] for k in ("iteration", "samples", "success", "lap", "gates", "return")}
            on_disk["lap"] = math.nan if on_disk["lap"] is None else float(on_disk["lap"])
        except (ValueError, KeyError, TypeError):
            on_disk = None  # unreadable: RUN/best is replaced by the next selection
    if on_disk is not None and is_better(on_disk, from_checkpoint):
        return on_disk
    return from_checkpoint
