"""Body-rate inner loop and control allocation (batched numpy), run at the physics rate.

Input: collective mass-normalized thrust c (m/s^2) and body-rate commands (rad/s, FLU) - the PX4 offboard
modality. Output: per-rotor thrust commands (N), saturated to [thrust_min, thrust_max].

    tau_des = J K (omega_cmd - omega) + omega x J omega        (P rate loop with gyroscopic feed-forward)
    f       = A^-1 [m c, tau_des]                               (A = DroneParams.allocation)
    f       = clip(f, thrust_min, thrust_max)
"""

from __future__ import annotations

import numpy as np

from quadrace.drone import DroneParams


class RateController:
    """Batched body-rate controller + allocation. Per-drone parameters are (B, ...) arrays."""

    def __init__(self, drone: DroneParams, num_drones: int):
        B = num_drones
        self.inertia = np.tile(drone.inertia, (B, 1))  # (B, 3) kg m^2
        self.mass = np.full(B, drone.mass)  # (B,) kg
        self.gain = np.tile(drone.rate_gain, (B, 1))  # (B, 3) 1/s
        self.alloc_inv_T = np.tile(drone.allocation_inv.T, (B, 1, 1))  # (B, 4, 4) so f = wrench @ A^-T
        self.thrust_min = np.full(B, drone.thrust_min)
        self.thrust_max = np.full(B, drone.thrust_max)

    def rotor_thrusts(self, c: np.ndarray, omega_cmd: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """c (B,) m/s^2, omega_cmd (B, 3) rad/s, omega (B, 3) rad/s body -> rotor thrust commands (B, 4) N."""
        J = self.inertia
        Jw = J * omega
        tau = J * self.gain * (omega_cmd - omega) + np.cross(omega, Jw)
        wrench = np.concatenate([(self.mass * c)[:, None], tau], axis=1)  # (B, 4)
        f = np.einsum("bi,bij->bj", wrench, self.alloc_inv_T)
        return np.clip(f, self.thrust_min[:, None], self.thrust_max[:, None])
