"""How smooth a command sequence is: per-step change and the body-rate content above a cutoff frequency.

Used by evaluation (``acmpc.evaluate``) and flight logs alike, on physical commands [c m/s^2, wx, wy, wz rad/s].
"""

from __future__ import annotations

import numpy as np

CUTOFF_HZ = 5.0  # above this a racing drone's rate commands are jitter, not manoeuvre (the paper's concern)


def command_smoothness(actions: np.ndarray, dt: float, cutoff_hz: float = CUTOFF_HZ) -> dict[str, float]:
    """actions (T, E, 4) per control step and episode, NaN after an episode ended.

    Returns ``cmd_delta_mean`` (mean |a_t - a_{t-1}| of c, m/s^2), ``rate_delta_mean`` (the same over the three
    rates, rad/s), ``rate_hf_rms`` (rad/s: RMS of the rate commands' Fourier components above ``cutoff_hz``,
    mean over episodes of at least 1 s; the "oscillation above 5 Hz" number) and ``rate_hf_fraction`` (that
    part of the rates' variance)."""
    a = np.asarray(actions, dtype=float)
    d = np.abs(np.diff(a, axis=0))
    out = {"cmd_delta_mean": float(np.nanmean(d[..., 0])) if np.isfinite(d[..., 0]).any() else float("nan"),
           "rate_delta_mean": float(np.nanmean(d[..., 1:])) if np.isfinite(d[..., 1:]).any() else float("nan")}
    rms, frac = [], []
    for e in range(a.shape[1]):
        rates = a[:, e, 1:]
        n = int(np.isfinite(rates[:, 0]).sum())
        if n * dt < 1.0:
            continue
        x = rates[:n] - rates[:n].mean(axis=0)
        spec = np.abs(np.fft.rfft(x, axis=0)) ** 2  # (F, 3)
        f = np.fft.rfftfreq(n, dt)
        w = np.where((f == 0) | ((n % 2 == 0) & (f == f[-1])), 1.0, 2.0)[:, None]  # one-sided power weights
        power = w * spec / n**2  # sums to the variance
        hi = power[f > cutoff_hz].sum()
        rms.append(np.sqrt(hi / 3.0))
        total = power.sum()
        frac.append(hi / total if total > 0 else 0.0)
    out["rate_hf_rms"] = float(np.mean(rms)) if rms else float("nan")
    out["rate_hf_fraction"] = float(np.mean(frac)) if frac else float("nan")
    return out
