"""Top and side views of a track (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from quadrace.atomic import save_figure  # noqa: E402
from quadrace.track import Track  # noqa: E402


def plot_track(track: Track, out: str | Path, trajectories: list[np.ndarray] | None = None) -> Path:
    """Write a PNG with top (x-y) and side (x-z) views; optional trajectories are (T, 3) arrays."""
    fig, (top, side) = plt.subplots(1, 2, figsize=(12, 5))
    for ax, (i, j), title in ((top, (0, 1), "top view (x-y)"), (side, (0, 2), "side view (x-z)")):
        if track.num_gates:
            corners = track.gate_corners()
            for g in range(track.num_gates):
                c = np.vstack([corners[g], corners[g][:1]])
                ax.plot(c[:, i], c[:, j], color="tab:orange", lw=2)
                n = track.gate_rot[g][:, 0]
                pos = track.gate_pos[g]
                ax.annotate("", xy=(pos[i] + n[i], pos[j] + n[j]), xytext=(pos[i], pos[j]),
                            arrowprops={"arrowstyle": "->", "color": "tab:red"})
                ax.text(pos[i], pos[j], f" {g + 1}", fontsize=9)
        else:
            ax.plot(track.target[i], track.target[j], "r*", ms=14, label="target")
        ax.plot(track.start_pos[i], track.start_pos[j], "gs", label="start")
        for traj in trajectories or []:
            ax.plot(traj[:, i], traj[:, j], lw=1, alpha=0.7)
        ax.set_xlim(track.box_min[i], track.box_max[i])
        ax.set_ylim(track.box_min[j], track.box_max[j])
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    fig.suptitle(f"track '{track.name}': {track.num_gates} gates, {track.laps} lap(s)")
    out = save_figure(fig, out, dpi=100)
    plt.close(fig)
    return out
