"""Batched rotor, motor and aerodynamic models: ``nominal`` and ``realistic`` (equations in docs/aero.md).

All arrays are batched over drones (B, ...). Body frame FLU, SI units.

nominal:    rotor speed lag  dOmega/dt = (Omega_cmd - Omega) / tau,   T_i = k Omega_i^2,  no drag.
realistic:  nominal plus (each term switchable through ``AeroTerms``)
  - rotor inflow (blade element + Glauert momentum theory, uniform inflow): each rotor sees its hub's air
    velocity v_hub,i = v_b + omega x r_i, split into the climb component v_c = e_z . v_hub,i and the edgewise
    one v_e = |v_hub,i,xy|; thrust  T = Omega^2 B0 (1 + 1.5 mu^2) - Omega C1 (v_i + v_c)  (blade element,
    mu = v_e / (Omega R)) with the induced velocity v_i from  T = 2 rho A v_i sqrt(v_e^2 + (v_i + v_c)^2)
    (momentum theory in forward flight). Climbing lowers thrust, descending raises it, edgewise flow raises
    it (translational lift). B0 and C1: T = k Omega^2 at rest, zero thrust in an axial climb at the
    propeller's zero-thrust advance ratio J0 (docs/aero.md);
  - linear drag, x/y: rotor drag (H-force) and body, identified together; z: the identified value less the
    rotors' axial inflow damping at hover, which the rotor model computes (counting both would count it twice);
  - quadratic (parasitic) body drag:  F = -D_quad |v_b| v_b (elementwise);
  - optional, off in ``realistic``: a separate H-force  F = -c_h (sum_i Omega_i) [v_bx, v_by, 0] (already
    inside the identified linear x/y drag);
  - command latency (handled by ``quadrace.sim``, a delay line of commands).
Forces use the step-averaged rotor speed of the exact motor lag (``motor_step``), not the end-of-step one.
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
    h_force: bool = False  # a separate rotor H-force; off in realistic (the linear x/y drag already holds it)
    latency: bool = False

    @staticmethod
    def for_model(model: str) -> AeroTerms:
        if model == "nominal":
            return AeroTerms()
        if model == "realistic":
            return AeroTerms(inflow=True, drag_linear=True, drag_quadratic=True, h_force=False, latency=True)
        raise ConfigError(f"unknown aero model '{model}' (known: {', '.join(AERO_MODELS)})")


class RotorInflow:
    """Thrust of a rotor in any inflow: blade element theory (uniform inflow, linear lift) closed with Glauert's
    momentum theory, in the lumped form

        T   = Omega^2 B0 (1 + 1.5 mu^2) - Omega C1 (v_i + v_c),     mu = min(v_e / (Omega R), 0.3)
        T   = 2 rho A v_i sqrt(v_e^2 + (v_i + v_c)^2)

    (v_c: hub velocity along the rotor axis, + = climbing; v_e: edgewise speed; v_i: induced velocity). The two
    constants follow from two facts of the propeller (docs/aero.md): T = k Omega^2 at rest, and no thrust in an
    axial climb at the advance ratio J0 = 2 pi v_c / (Omega D) (where the freestream alone takes the blade to
    zero lift, v_i = 0): B0 / C1 = J0 D / (2 pi). Between the two, momentum theory gives the curve (flat near
    J = 0, steeper towards J0, as measured propeller C_T(J) curves are). A randomized k keeps T = k Omega^2 at
    rest and J0."""

    MU_MAX = 0.3  # the 1.5 mu^2 blade term is a small-mu expansion; held there beyond

    def __init__(self, diameter: float, j0: float, rho: float):
        self.R = 0.5 * diameter
        self.two_rho_a = 2.0 * rho * np.pi * self.R**2  # 2 rho A, kg/m
        self.diameter, self.j0 = diameter, j0

    def constants(self, k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B0, C1, vh) per unit Omega for thrust coefficients k (any shape): B0 N/(rad/s)^2,
        C1 N/(m/s)/(rad/s), vh = hover induced velocity / Omega (m/s per rad/s)."""
        vh = np.sqrt(k / self.two_rho_a)
        zero_lift = self.j0 * self.diameter / (2.0 * np.pi)  # v_c / Omega of zero thrust (m per rad)
        c1 = k / (zero_lift - vh)  # hover: B0 = k + C1 vh  and  B0 = C1 zero_lift
        return c1 * zero_lift, c1, vh

    def thrust(self, k: np.ndarray, omega: np.ndarray, v_c: np.ndarray, v_e: np.ndarray,
               vi0: np.ndarray | None = None, iterations: int | None = None,
               constants: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(rotor thrusts >= 0 in N, induced velocities v_i in m/s), both (..., N), for speeds omega (rad/s) and
        climb / edgewise hub speeds v_c, v_e (m/s), all broadcast together; k (..., 1) or scalar.

        Newton on v_i, each step kept in [0, 4 v_h] and with a slope no flatter than the blade-element one (robust
        in descent, where momentum theory has no unique answer): 4 steps from the hover value, or, warm-started
        from the last physics step's ``vi0``, 1 step (v_i moves little in 2.5 ms; the simulator keeps it).
        ``constants``: ``constants(k)`` computed beforehand."""
        b0, c1, vh = constants if constants is not None else self.constants(k)
        w_r = omega * self.R
        mu2 = np.minimum(v_e / (w_r + 1e-9), self.MU_MAX) ** 2
        blade = omega * omega * b0 * (1.0 + 1.5 * mu2)
        c1w = c1 * omega
        vh_w = vh * omega
        vi = vh_w if vi0 is None else vi0
        ve2 = v_e * v_e + 1e-12
        for _ in range(iterations or (4 if vi0 is None else 1)):
            u = vi + v_c
            s = np.sqrt(ve2 + u * u)
            g = blade - c1w * u - self.two_rho_a * vi * s
            dg = np.minimum(-c1w - self.two_rho_a * (s + vi * u / s), -c1w - 1e-9)
            vi = np.clip(vi - g / dg, 0.0, 4.0 * vh_w + 1e-6)
        return np.maximum(blade - c1w * (vi + v_c), 0.0), vi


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
        # (4, 3): rotor thrusts -> [roll, pitch, yaw / kappa] torque
        self._torque_arms = np.stack([self.r[:, 1], -self.r[:, 0], self.spin], axis=1)
        self.omega_max = np.full(B, drone.omega_max)
        a = drone.aero
        self.drag_lin = np.tile(a.drag_linear, (B, 1))  # (B, 3)
        self.drag_quad = np.tile(a.drag_quadratic, (B, 1))  # (B, 3)
        self.rotor = RotorInflow(a.prop_diameter, a.zero_thrust_advance_ratio, a.air_density)
        _, c1, _ = self.rotor.constants(np.array(drone.thrust_coeff))
        if not np.isfinite(c1) or c1 <= 0:
            raise ConfigError(f"drone '{drone.name}': aero.zero_thrust_advance_ratio {a.zero_thrust_advance_ratio} "
                              "is below the hover inflow ratio of this rotor (prop_diameter, thrust_coeff): the "
                              "propeller could not hover; it must be larger")
        self.h_force = np.full(B, a.h_force_coeff)  # (B,)
        # (B,) blend of the inflow model's thrust with the static map, T = k W^2 + s (T_inflow - k W^2): 1 = the
        # rotor model, 0 = the static map (the nominal world's rotor); randomized to span both worlds
        self.inflow_scale = np.ones(B)
        # the inflow model's warm start (Simulator state), rotor-major for the fused step (quadrace.substep);
        # ``v_induced`` is its (B, 4) m/s view, None until the first physics step
        self._vi, self._vi_on = np.zeros((4, B)), False
        self._consts_for: np.ndarray | None = None  # the k the cached inflow constants belong to
        self._lag_for: tuple[np.ndarray, float] | None = None  # the (tau, dt) of the cached lag factors

    @property
    def v_induced(self) -> np.ndarray | None:
        """(B, 4) m/s induced velocities of the last physics step (a view: writes go to the state), or None."""
        return self._vi.T if self._vi_on else None

    @v_induced.setter
    def v_induced(self, value: np.ndarray | None) -> None:
        self._vi_on = value is not None
        if value is not None:
            np.copyto(self._vi, np.asarray(value, dtype=float).T)

    def _inflow_constants(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B0, C1, vh) (B, 1) for the current (possibly randomized) k, recomputed only when k changed."""
        if self._consts_for is None or not np.array_equal(self._consts_for, self.k):
            self._consts = tuple(c[:, None] for c in self.rotor.constants(self.k))
            self._consts_for = self.k.copy()
        return self._consts

    def motor_step(self, omega_rotor: np.ndarray, omega_cmd: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact first-order lag over dt: (B, 4) rad/s -> (end-of-step speed, mean speed over the step), both
        (B, 4) rad/s. The mean, Omega_cmd + (Omega_0 - Omega_cmd) tau/dt (1 - e^(-dt/tau)), is what the forces of
        the step use (the end speed would lead the motor lag by half a step)."""
        if self._lag_for is None or self._lag_for[1] != dt or not np.array_equal(self._lag_for[0], self.tau):
            decay = np.exp(-dt / self.tau)[:, None]
            self._lag = (decay, (self.tau[:, None] / dt) * (1.0 - decay))
            self._lag_for = (self.tau.copy(), dt)
        decay, mean_factor = self._lag
        gap = omega_rotor - omega_cmd
        return omega_cmd + gap * decay, omega_cmd + gap * mean_factor

    def speed_for_thrust(self, thrust: np.ndarray) -> np.ndarray:
        """Static inverse of the *nominal* thrust map (B, 4) N -> (B, 4) rad/s, clipped to the motor's range: what
        an ESC is asked for. The plant's (possibly randomized) ``k`` is not known to the inner loop, as on a real
        vehicle, so ``thrust_coeff_scale`` x0.8 gives 20 % less thrust at the same command."""
        omega = np.sqrt(np.maximum(thrust, 0.0) / self.k_nominal)
        return np.minimum(omega, self.omega_max[:, None])

    def wrench(self, omega_rotor: np.ndarray, v_body: np.ndarray, w_body: np.ndarray,
               advance: bool = False) -> tuple[np.ndarray, ...]:
        """Body force (B, 3) N, body torque (B, 3) N m and rotor thrusts (B, 4) N for the current state.
        ``advance`` (the simulator's physics step): warm-start the inflow model from ``v_induced`` and keep its
        new value; otherwise the inflow is solved from scratch and nothing is kept."""
        k = self.k[:, None]
        if self.terms.inflow:
            # each hub's body velocity v_b + omega x r_i (r_i in the body x-y plane: r_z = 0)
            r = self.r[None]
            wx, wy, wz = w_body[:, 0:1], w_body[:, 1:2], w_body[:, 2:3]
            hub_x = v_body[:, 0:1] - wz * r[..., 1]
            hub_y = v_body[:, 1:2] + wz * r[..., 0]
            hub_z = v_body[:, 2:3] + wx * r[..., 1] - wy * r[..., 0]
            vi0 = self.v_induced if advance and self.v_induced is not None else None
            thrust, vi = self.rotor.thrust(k, omega_rotor, hub_z, np.sqrt(hub_x**2 + hub_y**2), vi0,
                                           constants=self._inflow_constants())
            if advance:
                self.v_induced = vi
            if np.any(self.inflow_scale != 1.0):
                static = k * omega_rotor**2
                thrust = static + self.inflow_scale[:, None] * (thrust - static)
        else:
            thrust = k * omega_rotor**2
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
        # roll = sum f_i y_i, pitch = -sum f_i x_i, yaw = kappa sum s_i f_i: one (B, 4) @ (4, 3) product
        torque = thrust @ self._torque_arms
        torque[:, 2] *= self.kappa
        return force, torque, thrust
