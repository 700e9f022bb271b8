"""Body-rate inner loops and control allocation (batched numpy), run at the physics rate.

Input: collective mass-normalized thrust c (m/s^2) and body-rate commands (rad/s, FLU) - the PX4 offboard
modality. Output: per-rotor thrust commands (N), saturated to [thrust_min, thrust_max].

``RateController`` (the default, what policies are trained with):

    tau_des = J K (omega_cmd - omega) + omega x J omega        (P rate loop with gyroscopic feed-forward)
    f       = A^-1 [m c, tau_des]                               (A = DroneParams.allocation)
    f       = clip(f, thrust_min, thrust_max)

``PX4RateController`` (``EnvConfig.rate_loop = PX4RateLoop(...)``): PX4's multicopter rate controller as it runs
on the vehicle, so a policy can be trained and evaluated against the loop it will fly on: the gyro through a
2nd-order Butterworth low-pass (``IMU_GYRO_CUTOFF``), the D term on the derivative of the filtered rate through its
own low-pass (``IMU_DGYRO_CUTOFF``), gains in PX4's units (``MC_*RATE_P/I/D/FF/K``, normalized torque, converted
to N m by ``px4_torque_units``), PX4's integrator (rate-dependent i-factor, ``MC_*_INT_LIM``, no integration into
saturation), no gyroscopic feed-forward, and the loop run every ``hold`` physics steps (2.5 ms x hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.rotations import cross


def px4_torque_units(drone: DroneParams) -> np.ndarray:
    """N m per unit of PX4's normalized torque setpoint (roll, pitch, yaw) on ``drone``.

    PX4's multirotor allocator (``ControlAllocationPseudoInverse``, ``normalize_rpy``) scales the pseudo-inverse
    of the rotor effectiveness (rotor thrust = u * CT, CT = thrust_max): roll and pitch columns by one common
    factor sqrt(|col|^2 / (n_nonzero / 2)) (the larger of the two), yaw by its largest entry; so PX4's rate-loop
    gains are in normalized torque, not N m. 4s frame: 1.803, 1.803, 0.748 N m. (Body FLU here; the magnitudes
    are those of PX4's FRD matrix.)"""
    r = drone.rotor_positions
    E = drone.thrust_max * np.stack([r[:, 1], -r[:, 0], drone.yaw_torque_coeff * drone.rotor_spin])
    mix = np.linalg.pinv(E)  # (n, 3) actuator per N m
    nz = np.maximum((np.abs(mix) > 1e-3).sum(axis=0), 1)
    rp = max(float(np.sqrt(np.sum(mix[:, j] ** 2) / (nz[j] / 2.0))) for j in (0, 1))
    return np.array([1.0 / rp, 1.0 / rp, 1.0 / float(np.abs(mix[:, 2]).max())])


def rate_loop_lead(drone: DroneParams, dt: float) -> np.ndarray:
    """(3,) factor ``1 / (1 - exp(-K dt))`` per body axis of :class:`RateController`'s P loop (gain K =
    ``drone.rate_gain``, 1/s): over one control period dt (s) that loop moves the rate (omega_cmd - omega)
    (1 - exp(-K dt)) of the way, so ``omega_cmd = omega + lead (omega_target - omega)`` reaches omega_target after
    dt (4s drone, 50 Hz: 3.03, 3.03, 5.52). Used by the AC-MPC rate map ``rate_loop_inverse`` (``acmpc.policy``)
    and the tracking MPC's ``rotor_to_ctbr``."""
    return 1.0 / (1.0 - np.exp(-np.asarray(drone.rate_gain, dtype=float) * dt))


def _allocate(wrench: np.ndarray, alloc_inv_T: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    f = np.einsum("bi,bij->bj", wrench, alloc_inv_T)
    return np.clip(f, lo[:, None], hi[:, None])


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
        tau = J * self.gain * (omega_cmd - omega) + cross(omega, Jw)
        wrench = np.concatenate([(self.mass * c)[:, None], tau], axis=1)  # (B, 4)
        return _allocate(wrench, self.alloc_inv_T, self.thrust_min, self.thrust_max)

    def reset(self, idx: np.ndarray) -> None:
        """Nothing to forget (a P loop); ``PX4RateController`` clears its filters and integrator here."""

    def state(self) -> dict:
        """What can change (for ``Simulator.snapshot``): the P gains (randomized by ``rate_gain_scale``)."""
        return {"gain": self.gain.copy()}

    def load(self, st: dict) -> None:
        """Inverse of ``state`` (snapshots from before the gains were randomized hold none: nominal)."""
        if "gain" in st:
            self.gain[:] = st["gain"]


@dataclass(frozen=True)
class PX4RateLoop:
    """PX4's rate-loop parameters, per axis (roll, pitch, yaw), PX4's names and units. ``None`` gains: the P that
    matches our training loop (J rate_gain / px4_torque_units, what ``hil.px4_params`` sets on our SITL bridge)."""

    P: tuple[float, float, float] | None = None  # MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P (normalized torque
    I: tuple[float, float, float] = (0.0, 0.0, 0.0)  # per rad/s); PX4 defaults: 0.15 / 0.15 / 0.2, I 0.2 / 0.2 / 0.1,
    D: tuple[float, float, float] = (0.0, 0.0, 0.0)  # D 0.003 / 0.003 / 0
    FF: tuple[float, float, float] = (0.0, 0.0, 0.0)
    K: tuple[float, float, float] = (1.0, 1.0, 1.0)
    int_lim: tuple[float, float, float] = (0.3, 0.3, 0.3)  # MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM
    gyro_cutoff_hz: float | None = 40.0  # IMU_GYRO_CUTOFF (PX4 default 40 Hz); None = no filter
    dgyro_cutoff_hz: float | None = 30.0  # IMU_DGYRO_CUTOFF (D-term input)
    hold: int = 1  # physics steps per loop update (1 = 400 Hz; PX4 SITL runs 250 Hz, hardware up to 800 Hz)

    def validate(self) -> PX4RateLoop:
        for name in ("P", "I", "D", "FF", "K", "int_lim"):
            v = getattr(self, name)
            if v is None and name == "P":
                continue
            a = np.asarray(v, dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ConfigError(f"rate_loop.{name} must be 3 finite numbers >= 0, got {v!r}")
        for name in ("gyro_cutoff_hz", "dgyro_cutoff_hz"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and 0 < v < 200):  # below Nyquist of the 400 Hz loop
                raise ConfigError(f"rate_loop.{name} must be in (0, 200) Hz or null, got {v!r}")
        if not (isinstance(self.hold, int) and 1 <= self.hold <= 8):
            raise ConfigError(f"rate_loop.hold must be an integer in [1, 8] physics steps, got {self.hold!r}")
        return self


class _Butterworth2:
    """PX4's LowPassFilter2p (2nd-order Butterworth biquad, direct form II), batched over (B, 3)."""

    def __init__(self, sample_hz: float, cutoff_hz: float | None, shape: tuple[int, ...]):
        self.on = cutoff_hz is not None
        self.d1, self.d2 = np.zeros(shape), np.zeros(shape)
        if not self.on:
            return
        fr = sample_hz / cutoff_hz
        ohm = np.tan(np.pi / fr)
        c = 1.0 + 2.0 * np.cos(np.pi / 4.0) * ohm + ohm * ohm
        self.b0 = ohm * ohm / c
        self.b1, self.b2 = 2.0 * self.b0, self.b0
        self.a1 = 2.0 * (ohm * ohm - 1.0) / c
        self.a2 = (1.0 - 2.0 * np.cos(np.pi / 4.0) * ohm + ohm * ohm) / c

    def reset(self, idx: np.ndarray, value: np.ndarray) -> None:
        """Settle the filter of rows ``idx`` at ``value`` (k, 3), as PX4's reset(sample) does."""
        if self.on:
            d = value / (self.b0 + self.b1 + self.b2)
            self.d1[idx], self.d2[idx] = d, d

    def apply(self, x: np.ndarray) -> np.ndarray:
        if not self.on:
            return x
        d0 = x - self.d1 * self.a1 - self.d2 * self.a2
        y = d0 * self.b0 + self.d1 * self.b1 + self.d2 * self.b2
        self.d2, self.d1 = self.d1, d0
        return y


class PX4RateController(RateController):
    """PX4's rate loop on ``drone`` (see the module doc); same call as ``RateController``."""

    def __init__(self, drone: DroneParams, num_drones: int, loop: PX4RateLoop, physics_dt: float):
        super().__init__(drone, num_drones)
        loop = loop.validate()
        B, hz = num_drones, 1.0 / (physics_dt * loop.hold)
        self.units = px4_torque_units(drone)  # (3,) N m per normalized torque
        P = np.asarray(loop.P if loop.P is not None else drone.inertia * drone.rate_gain / self.units, dtype=float)
        K = np.asarray(loop.K, dtype=float)
        self.kp, self.ki, self.kd = K * P, K * np.asarray(loop.I, float), K * np.asarray(loop.D, float)
        self.kff = K * np.asarray(loop.FF, float)
        self.int_lim = np.asarray(loop.int_lim, dtype=float)
        self.dt, self.hold = physics_dt * loop.hold, loop.hold
        self.gyro = _Butterworth2(hz, loop.gyro_cutoff_hz, (B, 3))
        self.dgyro = _Butterworth2(hz, loop.dgyro_cutoff_hz, (B, 3))
        self.integral = np.zeros((B, 3))
        self.prev_rate = np.zeros((B, 3))
        self.torque_n = np.zeros((B, 3))
        self.count = 0

    def reset(self, idx: np.ndarray) -> None:
        self.integral[idx] = 0.0
        self.prev_rate[idx] = 0.0
        self.torque_n[idx] = 0.0
        zero = np.zeros((len(np.atleast_1d(idx)), 3))
        self.gyro.reset(idx, zero)
        self.dgyro.reset(idx, zero)

    def state(self) -> dict:
        g, dg = self.gyro, self.dgyro
        return {"integral": self.integral.copy(), "prev_rate": self.prev_rate.copy(), "torque_n": self.torque_n.copy(),
                "count": self.count, "gyro": (g.d1.copy(), g.d2.copy()), "dgyro": (dg.d1.copy(), dg.d2.copy())}

    def load(self, st: dict) -> None:
        if not st:  # a snapshot of a run flown with our loop: start this one fresh
            return
        self.integral[:], self.prev_rate[:], self.torque_n[:] = st["integral"], st["prev_rate"], st["torque_n"]
        self.count = int(st["count"])
        self.gyro.d1[:], self.gyro.d2[:] = st["gyro"]
        self.dgyro.d1[:], self.dgyro.d2[:] = st["dgyro"]

    def rotor_thrusts(self, c: np.ndarray, omega_cmd: np.ndarray, omega: np.ndarray) -> np.ndarray:
        if self.count % self.hold == 0:  # a loop update; between them the last torque is held
            rate = self.gyro.apply(omega)
            accel = self.dgyro.apply((rate - self.prev_rate) / self.dt)
            self.prev_rate = rate
            err = omega_cmd - rate
            u = self.kp * err + self.integral - self.kd * accel + self.kff * omega_cmd
            self.torque_n = np.clip(u, -1.0, 1.0)
            # PX4 RateControl::updateIntegral: smaller gain for large errors (400 deg/s scale), no integration
            # further into a saturated output, clamp to the limit
            i_factor = np.maximum(0.0, 1.0 - (err / np.radians(400.0)) ** 2)
            step = i_factor * self.ki * err * self.dt
            saturated = ((u >= 1.0) & (step > 0)) | ((u <= -1.0) & (step < 0))
            self.integral = np.clip(self.integral + np.where(saturated, 0.0, step), -self.int_lim, self.int_lim)
        self.count += 1
        tau = self.torque_n * self.units
        wrench = np.concatenate([(self.mass * c)[:, None], tau], axis=1)
        return _allocate(wrench, self.alloc_inv_T, self.thrust_min, self.thrust_max)
