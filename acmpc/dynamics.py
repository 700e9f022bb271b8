"""Discrete quadrotor models for the MPC: ``rotor`` (13 states, 4 rotor thrusts), ``ctbr`` (10 states,
collective thrust + body rates), ``ctbr_loop`` (13 states, collective thrust + body-rate commands through the
world's rate loop) and ``ctbr_lag`` (17 states: ``ctbr_loop`` with the motors' lag), explicit RK4 or Euler, with
analytic Jacobians.

Conventions (docs/conventions.md): world z-up, body FLU, quaternion w-x-y-z rotating body -> world, v in the
world frame, omega in the body frame, SI units.

- ``rotor``: x = [p(3), q(4), v(3), omega(3)], u = rotor thrusts f (4, N) in the params' rotor order;
  p' = v, q' = 0.5 q (x) [0, omega], v' = R(q) [0, 0, sum f] / m - g e_z, omega' = J^-1 (tau - omega x J omega),
  [sum f, tau_x, tau_y, tau_z] = allocation @ f.
- ``ctbr``: x = [p(3), q(4), v(3)], u = [T (N, collective), wx, wy, wz (rad/s)]; the same without omega'.
- ``ctbr_loop``: x as ``rotor``, u = [T, omega_cmd (3)]; omega' = K (omega_cmd - omega) (the world's P rate loop
  with its gyroscopic feed-forward, rotors instant).
- ``ctbr_lag``: x = [p, q, v, omega, T (N), tau (3, N m)] (17), u = [T_cmd, omega_cmd]: the world's command
  through its rate loop and the rotors' first-order lag tm (``motor_tau``). The mixer is linear and all rotors lag
  alike, so the wrench lags the loop's commanded wrench: T' = (T_cmd - T) / tm, tau' = (J K (omega_cmd - omega) +
  omega x J omega - tau) / tm, omega' = J^-1 (tau - omega x J omega). (The world lags rotor speed and thrust =
  k Omega^2; a first-order thrust lag with the same tm is its linearization. Rotor saturation is not modelled.)

The quaternion is not re-normalized inside a step (f is a plain smooth map; the MPC horizon is short).
Parameters come from :class:`QuadParams`, built from ``quadrace.drone.DroneParams`` (the one source of truth)
or from the constants of the differentiable-MPC reference problem (:meth:`QuadParams.reference`).
The same equations are implemented in C++ (``acmpc/csrc/diffmpc.cpp``) for the solver; tests check that the
two agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from acmpc.mpc_models import MODELS, model_row  # noqa: F401 - MODELS: the table's names, re-exported
from quadrace import ConfigError
from quadrace.drone import DroneParams

INTEGRATORS = ("rk4", "euler")


def rate_is_state(kind: str) -> bool:
    """Whether the model's state holds the body rates (x[10:13]): all but ctbr, whose rates are inputs."""
    return model_row(kind).rates_in_state


@dataclass(frozen=True)
class QuadParams:
    """Physical constants of the MPC model (SI units, body FLU).

    ``rotor_xy`` (4, 2) rotor positions (m) and ``rotor_spin`` (4,) yaw-reaction signs in the model's rotor
    order; ``yaw_coeff`` N m per N of thrust; thrusts per rotor in [thrust_min, thrust_max] N;
    ``rate_limits`` (3,) rad/s bound the ``ctbr`` / ``ctbr_loop`` body-rate inputs; ``rate_gain`` (3,) 1/s is
    the world's P rate-loop gain (``ctbr_loop``, ``ctbr_lag``); ``motor_tau`` s the rotors' first-order lag
    (``ctbr_lag``).
    """

    mass: float
    inertia: tuple[float, float, float]
    rotor_xy: tuple[tuple[float, float], ...]
    rotor_spin: tuple[float, float, float, float]
    yaw_coeff: float
    thrust_min: float
    thrust_max: float
    rate_limits: tuple[float, float, float]
    gravity: float = 9.81
    rate_gain: tuple[float, float, float] = (20.0, 20.0, 10.0)
    motor_tau: float = 0.033

    @classmethod
    def from_drone(cls, drone: DroneParams) -> QuadParams:
        """The world's drone (PX4 quad-X rotor order, see docs/conventions.md)."""
        return cls(
            mass=float(drone.mass),
            inertia=tuple(float(v) for v in drone.inertia),
            rotor_xy=tuple((float(r[0]), float(r[1])) for r in drone.rotor_positions),
            rotor_spin=tuple(float(s) for s in drone.rotor_spin),
            yaw_coeff=float(drone.yaw_torque_coeff),
            thrust_min=float(drone.thrust_min),
            thrust_max=float(drone.thrust_max),
            rate_limits=tuple(float(v) for v in drone.rate_limits),
            gravity=float(drone.gravity),
            rate_gain=tuple(float(v) for v in drone.rate_gain),
            motor_tau=float(drone.motor_tau),
        )

    @classmethod
    def reference(cls) -> QuadParams:
        """Constants of the differentiable-MPC reference problem (tests/data/diffmpc_reference.json).

        m = 0.75 kg, X layout with d = 0.15/sqrt(2) m, yaw coefficient 0.01, its own rotor order:
        0 front-right (+d,-d) spin -1, 1 rear-left (-d,+d) -1, 2 rear-right (-d,-d) +1, 3 front-left (+d,+d) +1.
        """
        d = 0.15 / math.sqrt(2.0)
        return cls(mass=0.75, inertia=(0.0025, 0.0021, 0.0043),
                   rotor_xy=((d, -d), (-d, d), (-d, -d), (d, d)), rotor_spin=(-1.0, -1.0, 1.0, 1.0),
                   yaw_coeff=0.01, thrust_min=0.0, thrust_max=8.5, rate_limits=(10.0, 10.0, 4.0), gravity=9.81)

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4) A with [T, tau_x, tau_y, tau_z] = A @ f: tau_x = sum y f, tau_y = -sum x f, tau_z = k sum s f."""
        xy = np.asarray(self.rotor_xy, dtype=float)
        return np.stack([np.ones(4), xy[:, 1], -xy[:, 0], self.yaw_coeff * np.asarray(self.rotor_spin, float)])


class QuadModel:
    """Discrete dynamics x_{k+1} = f(x_k, u_k) of one of :data:`MODELS` (batched over leading dims).

    Attributes: ``kind``, ``nx``, ``nu``, ``dt`` (s), ``integrator``, ``params`` (:class:`QuadParams`),
    ``u_lower``/``u_upper``/``hover_u`` (nu,) float64 tensors (``.to(x)`` them as needed).
    """

    def __init__(self, kind: str, params: QuadParams, dt: float = 0.02, integrator: str = "rk4"):
        row = model_row(kind)  # an unknown name: ConfigError naming the known ones
        if integrator not in INTEGRATORS:
            raise ConfigError(f"unknown integrator '{integrator}' (known: {', '.join(INTEGRATORS)})")
        if not dt > 0:
            raise ConfigError(f"dt must be > 0, got {dt}")
        self.kind, self.params, self.dt, self.integrator = kind, params, float(dt), integrator
        f64 = torch.float64
        self._J = torch.tensor(params.inertia, dtype=f64)
        self._alloc = torch.tensor(params.allocation, dtype=f64)
        self._K = torch.tensor(params.rate_gain, dtype=f64)  # ctbr_loop's rate-loop gains (1/s)
        m, g = params.mass, params.gravity
        self.nx, self.nu = row.nx, row.nu
        if kind == "rotor":
            self.u_lower = torch.full((4,), params.thrust_min, dtype=f64)
            self.u_upper = torch.full((4,), params.thrust_max, dtype=f64)
            # hover: the allocation's inverse gives zero torque at T = m g (equal thrusts for a symmetric X)
            self.hover_u = torch.linalg.solve(self._alloc, torch.tensor([m * g, 0.0, 0.0, 0.0], dtype=f64))
        else:
            rl = torch.tensor(params.rate_limits, dtype=f64)
            self.u_lower = torch.cat([torch.tensor([4 * params.thrust_min], dtype=f64), -rl])
            self.u_upper = torch.cat([torch.tensor([4 * params.thrust_max], dtype=f64), rl])
            self.hover_u = torch.tensor([m * g, 0.0, 0.0, 0.0], dtype=f64)
        if not bool(((self.hover_u >= self.u_lower) & (self.hover_u <= self.u_upper)).all()):
            raise ConfigError(f"hover input {self.hover_u.tolist()} is outside the input bounds")

    def __repr__(self) -> str:
        return f"QuadModel({self.kind!r}, nx={self.nx}, nu={self.nu}, dt={self.dt}, {self.integrator})"

    # ------------------------------------------------------------------ native-code parameter block
    def native_params(self) -> np.ndarray:
        """float64 parameter block for the C++ core (layout documented in csrc/diffmpc.cpp)."""
        p = self.params
        out = np.zeros(36)
        out[0], out[1] = p.mass, p.gravity
        out[2:5] = p.inertia
        out[5:21] = p.allocation.reshape(-1)
        out[21] = self.dt
        out[22] = 1.0 if self.integrator == "rk4" else 0.0
        out[23:27] = self.u_lower.numpy()
        out[27:31] = self.u_upper.numpy()
        out[31:34] = p.rate_gain
        out[34] = p.motor_tau
        return out

    @property
    def native_model(self):
        """This model in the native core's enum (``acmpc._native.Model``)."""
        from acmpc import _native

        return _native.model_enum(self.kind)

    def hover_state(self, batch: int = 1, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """(batch, nx) state at rest at the origin, level (``ctbr_lag``: the rotors at hover thrust)."""
        x = torch.zeros(batch, self.nx, dtype=dtype)
        x[:, 3] = 1.0
        if self.kind == "ctbr_lag":
            x[:, 13] = self.params.mass * self.params.gravity
        return x

    # ------------------------------------------------------------------ continuous dynamics
    @staticmethod
    def _re3(q: torch.Tensor) -> torch.Tensor:
        qw, qx, qy, qz = q.unbind(-1)
        return torch.stack([2 * (qw * qy + qx * qz), 2 * (qy * qz - qw * qx),
                            qw * qw - qx * qx - qy * qy + qz * qz], -1)

    @staticmethod
    def _qdot(q: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        qw, qx, qy, qz = q.unbind(-1)
        wx, wy, wz = w.unbind(-1)
        return 0.5 * torch.stack([-qx * wx - qy * wy - qz * wz, qw * wx + qy * wz - qz * wy,
                                  qw * wy - qx * wz + qz * wx, qw * wz + qx * wy - qy * wx], -1)

    def f_cont(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Continuous-time x' (..., nx) for x (..., nx), u (..., nu)."""
        m, g = self.params.mass, self.params.gravity
        q, v = x[..., 3:7], x[..., 7:10]
        gvec = torch.zeros_like(v)
        gvec[..., 2] = -g
        if self.kind == "rotor":
            w = x[..., 10:13]
            J, A = self._J.to(x), self._alloc.to(x)
            wrench = u @ A.T
            vdot = (wrench[..., :1] / m) * self._re3(q) + gvec
            wdot = (wrench[..., 1:] - torch.cross(w, w * J, dim=-1)) / J
            return torch.cat([v, self._qdot(q, w), vdot, wdot], -1)
        if self.kind == "ctbr_lag":
            w, thrust, tau = x[..., 10:13], x[..., 13:14], x[..., 14:17]
            J, K, tm = self._J.to(x), self._K.to(x), self.params.motor_tau
            gyro = torch.cross(w, w * J, dim=-1)
            return torch.cat([v, self._qdot(q, w), (thrust / m) * self._re3(q) + gvec, (tau - gyro) / J,
                              (u[..., :1] - thrust) / tm, (J * K * (u[..., 1:4] - w) + gyro - tau) / tm], -1)
        vdot = (u[..., :1] / m) * self._re3(q) + gvec
        if self.kind == "ctbr_loop":
            w = x[..., 10:13]
            wdot = self._K.to(x) * (u[..., 1:4] - w)
            return torch.cat([v, self._qdot(q, w), vdot, wdot], -1)
        return torch.cat([v, self._qdot(q, u[..., 1:4]), vdot], -1)

    def jac_cont(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Analytic (df/dx (..., nx, nx), df/du (..., nx, nu)) of :meth:`f_cont`."""
        m = self.params.mass
        sh = x.shape[:-1]
        A = x.new_zeros(*sh, self.nx, self.nx)
        Bm = x.new_zeros(*sh, self.nx, self.nu)
        qw, qx, qy, qz = x[..., 3], x[..., 4], x[..., 5], x[..., 6]
        z = torch.zeros_like(qw)
        if self.kind == "rotor":
            wx, wy, wz = x[..., 10], x[..., 11], x[..., 12]
            thrust = u.sum(-1)
        elif self.kind == "ctbr_loop":
            wx, wy, wz = x[..., 10], x[..., 11], x[..., 12]
            thrust = u[..., 0]
        elif self.kind == "ctbr_lag":
            wx, wy, wz = x[..., 10], x[..., 11], x[..., 12]
            thrust = x[..., 13]
        else:
            wx, wy, wz = u[..., 1], u[..., 2], u[..., 3]
            thrust = u[..., 0]
        A[..., 0:3, 7:10] = torch.eye(3, dtype=x.dtype)
        A[..., 3:7, 3:7] = 0.5 * torch.stack([
            torch.stack([z, -wx, -wy, -wz], -1), torch.stack([wx, z, wz, -wy], -1),
            torch.stack([wy, -wz, z, wx], -1), torch.stack([wz, wy, -wx, z], -1)], -2)
        xi = 0.5 * torch.stack([
            torch.stack([-qx, -qy, -qz], -1), torch.stack([qw, -qz, qy], -1),
            torch.stack([qz, qw, -qx], -1), torch.stack([-qy, qx, qw], -1)], -2)  # d q' / d omega (4, 3)
        A[..., 7:10, 3:7] = (2.0 * thrust / m)[..., None, None] * torch.stack([
            torch.stack([qy, qz, qw, qx], -1), torch.stack([-qx, -qw, qz, qy], -1),
            torch.stack([qw, -qx, -qy, qz], -1)], -2)
        re3 = self._re3(x[..., 3:7])
        if self.kind in ("rotor", "ctbr_lag"):
            J = self._J.to(x)
            jx, jy, jz = J[0], J[1], J[2]
            dgyro = torch.stack([  # d (omega x J omega) / d omega (3, 3)
                torch.stack([z, (jz - jy) * wz, (jz - jy) * wy], -1),
                torch.stack([(jx - jz) * wz, z, (jx - jz) * wx], -1),
                torch.stack([(jy - jx) * wy, (jy - jx) * wx, z], -1)], -2)
            A[..., 3:7, 10:13] = xi
            A[..., 10:13, 10:13] = -dgyro / J[:, None]
        if self.kind == "rotor":
            Bm[..., 7:10, :] = (re3 / m)[..., None].expand(*sh, 3, 4)
            Bm[..., 10:13, :] = self._alloc.to(x)[1:] / J[:, None]
        elif self.kind == "ctbr_lag":
            K, tm = self._K.to(x), self.params.motor_tau
            eye3 = torch.eye(3, dtype=x.dtype, device=x.device)
            A[..., 7:10, 13] = re3 / m
            A[..., 10:13, 14:17] = torch.diag(1.0 / J)
            A[..., 13, 13] = -1.0 / tm
            A[..., 14:17, 10:13] = (dgyro - torch.diag(J * K)) / tm
            A[..., 14:17, 14:17] = -eye3 / tm
            Bm[..., 13, 0] = 1.0 / tm
            Bm[..., 14:17, 1:4] = torch.diag(J * K) / tm
        elif self.kind == "ctbr_loop":
            K = torch.diag(self._K.to(x))
            A[..., 3:7, 10:13] = xi
            A[..., 10:13, 10:13] = -K
            Bm[..., 7:10, 0] = re3 / m
            Bm[..., 10:13, 1:4] = K
        else:
            Bm[..., 3:7, 1:4] = xi
            Bm[..., 7:10, 0] = re3 / m
        return A, Bm

    # ------------------------------------------------------------------ discrete map
    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x_{k+1} (..., nx) = f(x_k, u_k) over one dt (differentiable by autograd too)."""
        h = self.dt
        if self.integrator == "euler":
            return x + h * self.f_cont(x, u)
        k1 = self.f_cont(x, u)
        k2 = self.f_cont(x + 0.5 * h * k1, u)
        k3 = self.f_cont(x + 0.5 * h * k2, u)
        k4 = self.f_cont(x + h * k3, u)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    __call__ = step

    def jacobians(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Analytic discrete Jacobians (A = dx+/dx (..., nx, nx), B = dx+/du (..., nx, nu)).

        Exact for the integrator: the chain rule through the RK4 stages k_i = f(x + c_i k_{i-1}, u).
        """
        h = self.dt
        eye = torch.eye(self.nx, dtype=x.dtype, device=x.device)
        if self.integrator == "euler":
            A, Bm = self.jac_cont(x, u)
            return eye + h * A, h * Bm
        xs, k, Kx, Ku = x, None, None, None
        Ax = torch.zeros_like(eye.expand(*x.shape[:-1], self.nx, self.nx))
        Bu = x.new_zeros(*x.shape[:-1], self.nx, self.nu)
        for c, w in ((0.0, 1.0), (0.5, 2.0), (0.5, 2.0), (1.0, 1.0)):
            if k is None:
                Dx, Du = eye, None
            else:
                xs = x + c * h * k
                Dx, Du = eye + c * h * Kx, c * h * Ku
            k = self.f_cont(xs, u)
            Ac, Bc = self.jac_cont(xs, u)
            Kx = Ac @ Dx
            Ku = Bc if Du is None else Ac @ Du + Bc
            Ax = Ax + w * Kx
            Bu = Bu + w * Ku
        return eye + (h / 6.0) * Ax, (h / 6.0) * Bu


def make_model(kind: str, drone: DroneParams | QuadParams | None = None, dt: float = 0.02,
               integrator: str = "rk4") -> QuadModel:
    """Build a model of :data:`MODELS` from the world's drone (default: the 4s drone's defaults).

    ``drone`` may also be a :class:`QuadParams` (e.g. ``QuadParams.reference()`` for the reference problem).
    """
    if drone is None:
        drone = DroneParams()
    params = drone if isinstance(drone, QuadParams) else QuadParams.from_drone(drone)
    return QuadModel(kind, params, dt=dt, integrator=integrator)
