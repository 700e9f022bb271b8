"""L1 adaptive element on the collective-thrust channel (the "L1-MPC" baseline's adaptive part), batched.

Structure of Hanover et al. 2022 ("Performance, Precision, and Payloads: Adaptive Nonlinear MPC for
Quadrotors", RA-L; the likeliest reading of the AC-MPC paper's [l1mpc], docs/baselines.md): a state predictor, a
piecewise-constant adaptation law and a low-pass-filtered compensation of the *matched* uncertainty. Here at
the CTBR level, in mass-normalized units (m/s^2), running at the control period T_s:

    predictor   v^_k = v^_{k-1} + T_s [ -g e_z + R_{k-1} e_z (c_{k-1} + sigma_m) + R_{k-1} [e_x e_y] sigma_um
                                       - a (v^_{k-1} - v_{k-1}) ]                    (A_s = -a I)
    adaptation  [sigma_um1, sigma_um2, sigma_m]_k = -R_k' (a e^{-a T_s} / (1 - e^{-a T_s})) (v^_k - v_k)
    control     u_k = e^{-w_co T_s} u_{k-1} - (1 - e^{-w_co T_s}) sigma_m,k / e^{-a T_s}
                c_cmd = clip(c_MPC + u_k, 0, c_max)

with c_{k-1} the collective command actually sent (after clipping). For a constant disturbance the estimate
converges to e^{-a T_s} sigma (the Euler predictor's bias; derivation in docs/baselines.md), which the control
law divides out. Anti-windup: while c_cmd is clipped, the adaptation and the filter hold their values.
sigma_um (body x/y) is estimated; mode A (default, Hanover's choice) never compensates it (thrust cannot act
sideways), mode B (``unmatched_ff``) hands d_W = LPF(R [sigma_um; 0]) / e^{-a T_s} to the MPC's prediction.
Units: v (B, 3) m/s world, R (B, 3, 3) body -> world, c (B,) m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadrace import ConfigError


@dataclass(frozen=True)
class L1Settings:
    """a (1/s): predictor pole (a T_s <= 0.05 keeps the estimate's bias small); cutoff (rad/s): low-pass
    bandwidth of the compensation (w_co T_s <= 0.5)."""

    a: float = 2.0
    # Mode B (a documented deviation from Hanover et al.): also feed the low-passed unmatched estimate, as a
    # world-frame acceleration, into the MPC's prediction (``unmatched_accel``). False = mode A, the paper-like one.
    unmatched_ff: bool = False
    # rad/s; 20 (w_co T_s = 0.4) took the horizontal track from 98 % to 64 % success (it chases motor-lag transients)
    cutoff: float = 5.0

    def validate(self, dt: float) -> L1Settings:
        if not (self.a > 0 and self.cutoff > 0):
            raise ConfigError(f"L1: a and cutoff must be > 0, got a {self.a}, cutoff {self.cutoff}")
        if self.cutoff * dt > 1.0:
            raise ConfigError(f"L1: cutoff {self.cutoff} rad/s is too high for T_s {dt} s (cutoff * T_s <= 1)")
        return self


class L1Adaptive:
    """Batched L1 element for B drones: ``reset(idx, v)``, ``update(v, R) -> sigma (B, 3)``, ``compensate(c_mpc)
    -> c_cmd (B,)`` (call in that order once per control step)."""

    def __init__(self, batch: int, dt: float, c_max: float, gravity: float = 9.81,
                 settings: L1Settings | None = None):
        self.s = (settings or L1Settings()).validate(dt)
        self.B, self.dt, self.c_max, self.g = int(batch), float(dt), float(c_max), float(gravity)
        e = np.exp(-self.s.a * self.dt)
        self.bias = e  # steady-state estimate / true disturbance
        self.gain = self.s.a * e / (1.0 - e)
        self.lpf = np.exp(-self.s.cutoff * self.dt)
        self.v_hat = np.zeros((self.B, 3))
        self.sigma = np.zeros((self.B, 3))  # [um_x, um_y, m] m/s^2 (body axes)
        self.u = np.zeros(self.B)  # compensation, m/s^2
        self.R_prev = np.tile(np.eye(3), (self.B, 1, 1))
        self.c_prev = np.full(self.B, self.g)
        self.v_prev = np.zeros((self.B, 3))
        self.d_um = np.zeros((self.B, 3))  # low-passed unmatched acceleration, world frame (mode B)
        self.saturated = np.zeros(self.B, dtype=bool)
        self.started = np.zeros(self.B, dtype=bool)

    def reset(self, idx: np.ndarray | None = None) -> None:
        idx = np.arange(self.B) if idx is None else np.asarray(idx)
        self.sigma[idx] = 0.0
        self.u[idx] = 0.0
        self.d_um[idx] = 0.0
        self.saturated[idx] = False
        self.started[idx] = False

    def update(self, v: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Measured v (B, 3) world, R (B, 3, 3): advance the predictor to now, adapt. Returns sigma (B, 3)."""
        fresh = ~self.started
        if fresh.any():  # first step after a reset: start the predictor on the measurement
            self.v_hat[fresh] = v[fresh]
            self.v_prev[fresh] = v[fresh]
            self.R_prev[fresh] = R[fresh]
            self.started[fresh] = True
        Rp = self.R_prev
        acc = (Rp[:, :, 2] * (self.c_prev + self.sigma[:, 2])[:, None] + Rp[:, :, 0] * self.sigma[:, :1]
               + Rp[:, :, 1] * self.sigma[:, 1:2])
        acc[:, 2] -= self.g
        v_hat = self.v_hat + self.dt * (acc - self.s.a * (self.v_hat - self.v_prev))
        v_hat[fresh] = v[fresh]
        err = v_hat - v
        sigma = -self.gain * np.einsum("bji,bj->bi", R, err)  # R' err: body axes
        hold = self.saturated
        self.sigma = np.where(hold[:, None], self.sigma, sigma)
        self.v_hat, self.v_prev, self.R_prev = v_hat, v.copy(), R.copy()
        d = (R[:, :, 0] * self.sigma[:, :1] + R[:, :, 1] * self.sigma[:, 1:2]) / self.bias
        self.d_um = self.lpf * self.d_um + (1.0 - self.lpf) * d
        return self.sigma.copy()

    def unmatched_accel(self) -> np.ndarray | None:
        """(B, 3) m/s^2 world-frame unmatched disturbance for the MPC (mode B), or None (mode A)."""
        return self.d_um.copy() if self.s.unmatched_ff else None

    def compensate(self, c_mpc: np.ndarray) -> np.ndarray:
        """c_mpc (B,) m/s^2 -> c_cmd (B,) m/s^2 = clip(c_mpc + u_L1); remembers the sent command."""
        u = self.lpf * self.u - (1.0 - self.lpf) * self.sigma[:, 2] / self.bias
        raw = c_mpc + u
        c_cmd = np.clip(raw, 0.0, self.c_max)
        self.saturated = raw != c_cmd
        self.u = np.where(self.saturated, self.u, u)  # anti-windup: the filter holds while clipped
        self.c_prev = c_cmd
        return c_cmd
