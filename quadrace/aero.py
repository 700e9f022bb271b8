"""Batched rotor, motor and aerodynamic models: ``nominal`` and ``realistic`` (equations in docs/aero.md).

All arrays are batched over drones (B, ...). Body frame FLU, SI units.

nominal:    rotor speed lag  dOmega/dt = (Omega_cmd - Omega) / tau,   T_i = k Omega_i^2,  no drag.
realistic:  nominal plus (each term switchable through ``AeroTerms``)
  - axial inflow (BEM-like, C_T linear in advance ratio):  T_i = k Omega_i^2 - k a Omega_i v_ax,i,
    a = 2 pi / (D J0), v_ax,i = z-component of the rotor hub's body velocity (v_b + omega x r_i);
    climbing reduces thrust, descending increases it;
  - linear body/rotor drag:  F = -D_lin v_b;   quadratic drag:  F = -D_quad |v_b| v_b (elementwise);
  - H-force / induced drag:  F = -c_h (sum_i Omega_i) [v_bx, v_by, 0];
  - command latency (handled by ``quadrace.sim``, a delay line of commands).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadrace import ConfigError
from quadrace.drone import AERO_MODELS, DroneParams


@dataclass(frozen=True)
class AeroTerms:
    """Which terms of the aerodynamic model are on."""

    inflow: bool = False
    drag_linear: bool = False
    drag_quadratic: bool = False
    h_force: bool = False
    latency: bool = False

    @staticmethod
    def for_model(model: str) -> AeroTerms:
        if model == "nominal":
            return AeroTerms()
        if model == "realistic":
            return AeroTerms(True, True, True, True, True)
        raise ConfigError(f"unknown aero model '{model}' (known: {', '.join(AERO_MODELS)})")


class RotorAero:
    """Motor lag + thrust map + drag for B drones. Per-drone parameters are arrays so they can be randomized."""

    def __init__(self, drone: DroneParams, num_drones: int, terms: AeroTerms):
        B = num_drones
        self.terms = terms
        self.k = np.full(B, drone.thrust_coeff)  # (B,) N/(rad/s)^2, the plant's (randomizable)
        self.k_nominal = float(drone.thrust_coeff)  # what the inner loop / ESC assumes
        self.tau = np.full(B, drone.motor_tau)  # (B,) s
        self.kappa = np.full(B, drone.yaw_torque_coeff)  # (B,) N m / N
        self.r = drone.rotor_positions.copy()  # (4, 3) m
        self.spin = drone.rotor_spin.copy()  # (4,)
        self.omega_max = np.full(B, drone.omega_max)
        a = drone.aero
        self.drag_lin = np.tile(a.drag_linear, (B, 1))  # (B, 3)
        self.drag_quad = np.tile(a.drag_quadratic, (B, 1))  # (B, 3)
        self.inflow = np.full(B, a.inflow_coeff)  # (B,) 1/m
        self.h_force = np.full(B, a.h_force_coeff)  # (B,)

    def motor_step(self, omega_rotor: np.ndarray, omega_cmd: np.ndarray, dt: float) -> np.ndarray:
        """Exact first-order lag over dt: (B, 4) rad/s -> (B, 4) rad/s."""
        alpha = 1.0 - np.exp(-dt / self.tau)
        return omega_rotor + alpha[:, None] * (omega_cmd - omega_rotor)

    def speed_for_thrust(self, thrust: np.ndarray) -> np.ndarray:
        """Static inverse of the *nominal* thrust map (B, 4) N -> (B, 4) rad/s, clipped to the motor's range: what
        an ESC is asked for. The plant's (possibly randomized) ``k`` is not known to the inner loop, as on a real
        vehicle, so ``thrust_coeff_scale`` x0.8 gives 20 % less thrust at the same command (before 2026-12-16 the
        randomized k was inverted here and the scale had no effect)."""
        omega = np.sqrt(np.maximum(thrust, 0.0) / self.k_nominal)
        return np.minimum(omega, self.omega_max[:, None])

    def wrench(self, omega_rotor: np.ndarray, v_body: np.ndarray, w_body: np.ndarray) -> tuple[np.ndarray, ...]:
        """Body force (B, 3) N, body torque (B, 3) N m and rotor thrusts (B, 4) N for the current state."""
        k = self.k[:, None]
        thrust = k * omega_rotor**2
        if self.terms.inflow:
            # axial speed of each hub: z of v_b + omega x r_i = v_z + w_x r_y - w_y r_x
            v_hub_z = v_body[:, 2:3] + (w_body[:, 0:1] * self.r[None, :, 1] - w_body[:, 1:2] * self.r[None, :, 0])
            thrust = np.maximum(thrust - k * self.inflow[:, None] * omega_rotor * v_hub_z, 0.0)
        total = thrust.sum(axis=1)
        force = np.zeros_like(v_body)
        force[:, 2] = total
        if self.terms.drag_linear:
            force -= self.drag_lin * v_body
        if self.terms.drag_quadratic:
            force -= self.drag_quad * np.abs(v_body) * v_body
        if self.terms.h_force:
            h = self.h_force * omega_rotor.sum(axis=1)
            force[:, :2] -= h[:, None] * v_body[:, :2]
        torque = np.stack(
            [thrust @ self.r[:, 1], -(thrust @ self.r[:, 0]), self.kappa * (thrust @ self.spin)], axis=1
        )
        return force, torque, thrust
