"""How smooth a command sequence is: per-step change and the body-rate content above a cutoff frequency.

Used by evaluation (``acmpc.evaluate``) and flight logs alike, on physical commands [c m/s^2, wx, wy, wz rad/s].

The content above the cutoff is read from a Welch spectrum (Hann window, 1 s segments, 50 % overlap, each
segment linearly detrended; ``scipy.signal.welch``). A plain FFT of a whole episode treats it as one period of a
periodic signal: the jump from the last command back to the first (~3 rad/s on a circle lap: the drone starts
level and ends banked) leaks into every frequency and put a floor of ~0.2 rad/s RMS above 5 Hz under any policy,
smooth or not. That estimate is kept as ``rate_hf_rms_periodogram`` for comparison with older numbers.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

CUTOFF_HZ = 5.0  # above this a racing drone's rate commands are jitter, not manoeuvre (the paper's concern)
SEGMENT_S = 1.0  # s, Welch segment: 1 Hz resolution; episodes shorter than one segment are one segment


def rate_spectrum(rates: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """rates (n, k) -> (frequencies (F,) Hz, power spectral density (F, k) (rad/s)^2/Hz), Welch as above."""
    n = rates.shape[0]
    nperseg = min(n, max(int(round(SEGMENT_S / dt)), 8))
    return signal.welch(rates, fs=1.0 / dt, window="hann", nperseg=nperseg, detrend="linear", axis=0)


def _periodogram_above(x: np.ndarray, dt: float, cutoff_hz: float) -> float:
    """The whole-episode FFT estimate (leaks the end jump, see the module doc): variance above the cutoff."""
    n = x.shape[0]
    spec = np.abs(np.fft.rfft(x - x.mean(axis=0), axis=0)) ** 2
    f = np.fft.rfftfreq(n, dt)
    w = np.where((f == 0) | ((n % 2 == 0) & (f == f[-1])), 1.0, 2.0)[:, None]  # one-sided power weights
    power = w * spec / n**2  # sums to the variance
    return float(power[f > cutoff_hz].sum())


def command_smoothness(actions: np.ndarray, dt: float, cutoff_hz: float = CUTOFF_HZ) -> dict[str, float]:
    """actions (T, E, 4) per control step and episode, NaN after an episode ended.

    Returns ``cmd_delta_mean`` (mean |a_t - a_{t-1}| of c, m/s^2), ``rate_delta_mean`` (the same over the three
    rates, rad/s), ``rate_hf_rms`` (rad/s: RMS per axis of the rate commands' content above ``cutoff_hz``, from
    the Welch spectrum; mean over episodes of at least 1 s: the "oscillation above 5 Hz" number),
    ``rate_hf_fraction`` (that part of the rates' detrended variance) and ``rate_hf_rms_periodogram`` (the
    leaking whole-episode FFT estimate of the same, for comparison with older numbers)."""
    a = np.asarray(actions, dtype=float)
    d = np.abs(np.diff(a, axis=0))
    out = {"cmd_delta_mean": float(np.nanmean(d[..., 0])) if np.isfinite(d[..., 0]).any() else float("nan"),
           "rate_delta_mean": float(np.nanmean(d[..., 1:])) if np.isfinite(d[..., 1:]).any() else float("nan")}
    rms, frac, old = [], [], []
    for e in range(a.shape[1]):  # episodes differ in length: one spectrum each (a few per eval, not a hot path)
        rates = a[:, e, 1:]
        n = int(np.isfinite(rates[:, 0]).sum())
        if n * dt < 1.0:
            continue
        f, psd = rate_spectrum(rates[:n], dt)
        df = f[1] - f[0]
        hi, total = psd[f > cutoff_hz].sum() * df, psd.sum() * df
        rms.append(np.sqrt(hi / 3.0))
        frac.append(hi / total if total > 1e-12 else 0.0)  # a constant command: no variance
        old.append(np.sqrt(_periodogram_above(rates[:n], dt, cutoff_hz) / 3.0))
    out["rate_hf_rms"] = float(np.mean(rms)) if rms else float("nan")
    out["rate_hf_fraction"] = float(np.mean(frac)) if frac else float("nan")
    out["rate_hf_rms_periodogram"] = float(np.mean(old)) if old else float("nan")
    return out
