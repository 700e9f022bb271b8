"""Planned references on disk: a cache keyed by track + drone + planner settings, and the ``plan --show`` plot."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from acmpc.baselines.planner import PlanSettings, plan
from acmpc.baselines.reference import Reference, _digest, drone_hash, track_hash
from quadrace import ConfigError
from quadrace.atomic import save_figure
from quadrace.drone import DroneParams
from quadrace.track import Track

CACHE_DIR = Path("runs") / "references"


def plan_key(track: Track, drone: DroneParams, settings: PlanSettings) -> str:
    """What identifies a plan: the race (gates, start), the drone's parameters and every planner setting."""
    return _digest({"track": track_hash(track), "drone": drone_hash(drone), "settings": asdict(settings)})


def plan_cached(track: Track, drone: DroneParams, settings: PlanSettings, out: str | Path | None = None,
                force: bool = False) -> tuple[Reference, Path, bool]:
    """Load ``out`` if it holds this exact plan (same key), else solve and write it atomically.
    Returns (reference, path, cached)."""
    key = plan_key(track, drone, settings)
    path = Path(out) if out else CACHE_DIR / f"{track.name}_{key[:10]}.npz"
    if path.exists() and not force:
        try:
            ref = Reference.load(path)
        except ConfigError:
            ref = None  # a damaged or foreign file: plan again and replace it
        if ref is not None and ref.meta.get("plan_key") == key:
            return ref, path, True
    ref = plan(track, drone, settings)
    ref.meta["plan_key"] = key
    ref.save(path)
    return ref, path, False


def plot_reference(ref: Reference, track: Track, out: str | Path) -> Path:
    """Top / side view of the path with gates, coloured by speed; thrust per rotor and body rates vs time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speed = np.linalg.norm(ref.v, axis=1)
    fig = plt.figure(figsize=(13, 8))
    grid = fig.add_gridspec(2, 3)
    corners = track.gate_corners()
    for col, (i, j, title) in enumerate(((0, 1, "top view (x-y)"), (0, 2, "side view (x-z)"))):
        ax = fig.add_subplot(grid[0, col])
        for g in range(track.num_gates):
            c = np.vstack([corners[g], corners[g][:1]])
            ax.plot(c[:, i], c[:, j], color="tab:orange", lw=2)
            ax.text(track.gate_pos[g, i], track.gate_pos[g, j], f" {g + 1}", fontsize=9)
        sc = ax.scatter(ref.p[:, i], ref.p[:, j], c=speed, s=6, cmap="viridis")
        ax.plot(track.start_pos[i], track.start_pos[j], "gs")
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    fig.colorbar(sc, ax=fig.axes[:2], label="speed (m/s)", shrink=0.8)
    ax = fig.add_subplot(grid[0, 2])
    ax.plot(ref.t, speed)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("speed (m/s)")
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[1, :2])
    ax.plot(ref.t, ref.thrust, lw=0.8)
    ax.set_ylabel("rotor thrust (N)")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[1, 2])
    ax.plot(ref.t, ref.omega, lw=0.8)
    ax.legend(["wx", "wy", "wz"], fontsize=8)
    ax.set_ylabel("body rates (rad/s)")
    ax.set_xlabel("t (s)")
    ax.grid(alpha=0.3)
    m = ref.meta
    fig.suptitle(f"time-optimal plan of '{track.name}': {m.get('lap_time', 0):.3f} s, thrust margin "
                 f"{m.get('settings', {}).get('thrust_margin')}, peak {speed.max():.1f} m/s")
    out = save_figure(fig, out, dpi=90)
    plt.close(fig)
    return out
