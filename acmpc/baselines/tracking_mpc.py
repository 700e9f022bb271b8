"""Tracking MPC: the batched iLQR of ``acmpc.solver`` with a time-indexed tracking cost on the CTBR model.

Model (``settings.model``, ``acmpc.dynamics``): 'rotor' (default, as AC-MPC's default MPC): x = [p, q (wxyz),
v, omega] (13), u = rotor thrusts (4, N); 'ctbr': x = [p, q, v] (10), u = [T (N), wx, wy, wz (rad/s)]; or
'ctbr_loop': x = [p, q, v, omega] (13), u = [T (N), omega_cmd (rad/s)] through the world's P rate loop (its
first input is the world's command as it is); or 'ctbr_lag': 'ctbr_loop' with the motors' lag, x += [T, tau] (17),
whose lag states are not measured: the controller predicts them from the commands it sent (``lag_state``);
dt = ``settings.dt``, ``settings.horizon`` cost stages. The same model mismatch as AC-MPC's MPC: no drag, no
motor lag (but 'ctbr_lag', which models the lag; its lag states are predicted, not measured). Measured
(docs/baselines.md): 'ctbr_lag' with ``coast`` flies the 90 % SplitS reference from 100 % of the 0.5 m cube's
starts within 0.3 % of its lap; from Table I's 3 m starts it recovers worse than 'rotor' (the default). The
rotor model's first input is handed to the world through its CTBR interface by inverting the world's known P
rate loop (``rotor_to_ctbr``). Measured on the SplitS reference, nominal world: the 'ctbr'
model (body rates reached instantly) oscillates against the world's 50 ms rate loop and hits gate 1 with every
weight set tried; 'rotor' knows omega is a state.

Cost per stage t (the LSQ tracking cost of uzh-rpg/rpg_mpc; state weights from its SplitS set in our units, input
weights retuned here, see ``TrackingWeights``;
docs/baselines.md)::

    (tau_t - r_t)' W_t (tau_t - r_t),  tau = [x; u],  r_t = reference at t_now + t dt,
    W_t = diag(Q_p, Q_q (4), Q_v, R_T, R_w) with Q * exp(-t/N s_x), R * exp(-t/N s_u)

which is the solver's 0.5 tau' C tau + c' tau with C = 2 W, c = -C r. The reference quaternion's sign is
flipped per stage when it points away from the measured one (q and -q are the same attitude). The reference
advances with time (``clock='time'``, the default: the paper's "tracking"): a drone that falls behind is not
re-planned. ``clock='progress'`` (an option) moves each drone's reference time to the nearest reference point
instead (``reference_time``), so a drone that falls behind follows the path rather than the clock. Warm start: the
previous solution shifted by one control period. A failed solve (non-finite inputs, numerical breakdown)
returns the solver's clamped warm start and is counted in ``stats``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from acmpc.baselines.reference import Reference
from acmpc.dynamics import MODELS, QuadParams, make_model, rate_is_state
from acmpc.solver import DiffMPC, MPCSettings
from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.rate_controller import rate_loop_lead
from quadrace.rotations import cross


@dataclass(frozen=True)
class TrackingWeights:
    """Q_p (1/m^2), Q_q (per quaternion component), Q_v (s^2/m^2), Q_w (s^2/rad^2, rotor model), R_T (1/N^2:
    collective thrust for ctbr, each rotor's for rotor), R_w (s^2/rad^2, ctbr); s_x, s_u: exponential decay of
    the state / input weights over the horizon; r_terminal: input weight of the last stage.

    State weights and s_x are rpg_mpc's SplitS set. Changed here (measured, docs/baselines.md): its input decay
    s_u = 10 leaves the late stages' inputs almost free (weight e^-9.5 R), the problem then has near-non-unique
    solutions and rounding noise of 1e-16 changed the thrust command by 6 m/s^2 within 20 steps (62 % of the
    solves unconverged after 10 iterations); with s_u = 0, R_T = 3 and Q_w = 1 the solves converge (>= 99 %),
    results agree to 1e-14 batched or one at a time, and SplitS success (80 % thrust reference, 64 starts) went
    from 67 % to 98 %."""

    q_pos: tuple[float, float, float] = (1000.0, 1000.0, 100.0)
    q_att: float = 1000.0
    q_vel: float = 0.1
    q_rate: float = 1.0
    r_thrust: float = 3.0
    r_rate: tuple[float, float, float] = (1.0, 1.0, 10.0)
    scale_x: float = 0.1
    scale_u: float = 0.0
    r_terminal: float = 1e-3


CLOCKS = ("time", "progress")


@dataclass(frozen=True)
class TrackingSettings:
    model: str = "rotor"  # 'rotor' (13 states, rotor thrusts), 'ctbr' (10 states, collective + rates) or
    # 'ctbr_loop' (13 states, collective + rate commands through the world's rate loop) or 'ctbr_lag' (17:
    # ctbr_loop + the motors' lag, whose two lag states the controller predicts from its own commands)
    dt: float = 0.05  # s, MPC step
    horizon: int = 20  # cost stages (horizon - 1 steps: 0.95 s)
    iterations: int = 10  # iLQR iterations per control step (warm-started; measured: 3 flies far worse)
    # Upper bound of the MPC's collective thrust as a fraction of 4 f_max: the world's mixer clips each rotor,
    # so a collective command at the limit leaves no differential thrust for the rate loop (no torque).
    thrust_fraction: float = 1.0
    # s: the command sent is the plan's input this far ahead (linear between the first two stages), a lead for
    # lags the model does not have (motor lag: tau_m = 33 ms on the 4s drone). Off by default (Table I was
    # measured without); `quadrace eval --mpc-lead 0.033,0.01` took the 90 % SplitS reference from 58 / 42 % to
    # 95 / 77 % (64 starts, two seeds) and the 80 % one from 100 to 97 % (docs/baselines.md).
    thrust_lead: float = 0.0
    rate_lead: float = 0.0
    # Reference clock. 'time' (default): the reference time is the episode time, as the paper's tracking MPC.
    # 'progress': each drone's reference time advances to the reference point nearest the drone (searched over
    # [tau, tau + clock_rate x elapsed]), so a drone that falls behind is waited for instead of chasing a point
    # that runs away from it (a time-optimal reference leaves no thrust to catch up with).
    clock: str = "time"
    clock_rate: float = 2.0  # progress clock: the reference time advances at most this much faster than time
    # After the reference's end: False holds its last point (the MPC brakes into the finish gate), True flies
    # on through it under the last thrust and attitude held (``Reference.sample(coast=True)``).
    coast: bool = False
    weights: TrackingWeights = field(default_factory=TrackingWeights)

    def validate(self) -> TrackingSettings:
        if self.model not in MODELS:
            raise ConfigError(f"tracking MPC: model must be one of {MODELS}, got {self.model!r}")
        if self.clock not in CLOCKS:
            raise ConfigError(f"tracking MPC: clock must be one of {CLOCKS}, got {self.clock!r}")
        if not 1.0 <= self.clock_rate <= 10.0:
            raise ConfigError(f"tracking MPC: clock_rate must be in [1, 10], got {self.clock_rate}")
        if not 0.3 <= self.thrust_fraction <= 1.0:
            raise ConfigError(f"tracking MPC: thrust_fraction must be in [0.3, 1], got {self.thrust_fraction}")
        for name in ("thrust_lead", "rate_lead"):
            if not 0.0 <= getattr(self, name) <= self.dt:
                raise ConfigError(f"tracking MPC: {name} must be in [0, dt = {self.dt}] s, got {getattr(self, name)}")
        if not self.dt > 0 or self.horizon < 2 or self.iterations < 1:
            raise ConfigError(f"tracking MPC: need dt > 0, horizon >= 2, iterations >= 1; got dt {self.dt}, "
                              f"horizon {self.horizon}, iterations {self.iterations}")
        return self


def settings_from_options(lead: str | None, model: str | None, thrust_fraction: float | None,
                          clock: str | None = None, coast: bool = False) -> TrackingSettings | None:
    """The command-line options ``--mpc-lead 'THRUST,RATES'`` (s), ``--mpc-model``, ``--mpc-thrust-fraction``,
    ``--mpc-clock``, ``--mpc-coast`` of ``quadrace eval`` / ``fly`` / ``study table1`` -> validated
    TrackingSettings, or None when none is given (the defaults)."""
    if lead is None and model is None and thrust_fraction is None and clock is None and not coast:
        return None
    thrust = rates = 0.0
    if lead is not None:
        try:
            thrust, rates = (float(v) for v in lead.split(","))
        except ValueError:
            raise ConfigError(f"--mpc-lead must be 'THRUST,RATES' in seconds, e.g. 0.033,0.01; got {lead!r}") from None
    return TrackingSettings(model=model or "rotor", thrust_lead=thrust, rate_lead=rates,
                            thrust_fraction=1.0 if thrust_fraction is None else thrust_fraction,
                            clock=clock or "time", coast=bool(coast)).validate()


def stage_weights(s: TrackingSettings) -> np.ndarray:
    """(N, nt) diagonal of W_t per stage (nt = 14 ctbr, 17 rotor and ctbr_loop, 21 ctbr_lag: its lag states
    [T, tau] carry no weight, they follow the inputs)."""
    w = s.weights
    N = s.horizon
    frac = np.arange(N) / N
    qx = [w.q_pos, np.full(4, w.q_att), np.full(3, w.q_vel)]
    if rate_is_state(s.model):
        qx.append(np.full(3, w.q_rate))
    if s.model == "ctbr_lag":
        qx.append(np.zeros(4))
    ru = np.full(4, w.r_thrust) if s.model == "rotor" else np.concatenate([[w.r_thrust], w.r_rate])
    qx = np.concatenate(qx)
    W = np.concatenate([qx[None] * np.exp(-frac * w.scale_x)[:, None], ru[None] * np.exp(-frac * w.scale_u)[:, None]],
                       axis=1)
    W[-1, qx.shape[0]:] = w.r_terminal
    return W


class TrackingMPC:
    """Batched tracking controller for B drones.

    ``reset(idx)``: those drones start their reference clock at 0 and the hover warm start.
    ``act(state (B, 13), t (B,) s since each drone's start) -> (B, 4)`` world action [c (m/s^2), wx, wy, wz].
    ``accel`` (B, 3): optional world-frame disturbance acceleration for the prediction (an adaptive element's
    estimate; ``reference_stages``).
    """

    def __init__(self, reference: Reference, drone: DroneParams, batch: int, control_dt: float,
                 settings: TrackingSettings | None = None):
        self.ref, self.drone, self.B = reference, drone, int(batch)
        self.settings = (settings or TrackingSettings()).validate()
        self.control_dt = float(control_dt)
        params = QuadParams.from_drone(drone)
        params = dataclasses.replace(params, thrust_max=params.thrust_max * self.settings.thrust_fraction)
        self.model = make_model(self.settings.model, params, dt=self.settings.dt)
        self.mpc = DiffMPC(self.model, self.settings.horizon,
                           MPCSettings(max_iter=self.settings.iterations, tol=1e-6, ls_max_iter=5))
        N = self.settings.horizon
        W = torch.as_tensor(stage_weights(self.settings))
        self.C = (2.0 * W)[:, None, :].expand(N, self.B, W.shape[1]).contiguous()
        self._J = np.asarray(drone.inertia, dtype=float)
        self._alloc = np.asarray(drone.allocation, dtype=float)
        self._lead = rate_loop_lead(drone, self.control_dt)  # (3,) the P rate loop's one-period inverse
        self._rates = np.asarray(drone.rate_limits, dtype=float)
        self.u = self.model.hover_u.expand(N, self.B, 4).clone()
        # ctbr_lag: the predicted lag states [T (N), tau (N m)] (B, 4), and the same model over one control period
        self._hover_lag = np.array([drone.mass * drone.gravity, 0.0, 0.0, 0.0])
        self.lag_state = np.tile(self._hover_lag, (self.B, 1))
        self._lag_model = (make_model("ctbr_lag", params, dt=self.control_dt) if self.settings.model == "ctbr_lag"
                           else None)
        self.tau = np.zeros(self.B)  # s, each drone's reference time (the progress clock's state)
        self._t_last = np.zeros(self.B)  # s, episode time of each drone's last call
        self.stats = {"steps": 0, "failed": 0, "unconverged": 0}

    def reset(self, idx: np.ndarray | None = None) -> None:
        idx = np.arange(self.B) if idx is None else np.asarray(idx)
        self.u[:, torch.as_tensor(idx)] = self.model.hover_u
        self.lag_state[idx] = self._hover_lag  # the world places drones with the rotors at hover speed
        self.tau[idx] = 0.0
        self._t_last[idx] = 0.0

    def reference_time(self, p: np.ndarray, t: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """(B',) s: the reference time each drone tracks from. 'time' clock: ``t`` itself. 'progress' clock: the
        time in [tau, tau + clock_rate (t - t_last)] whose reference position is nearest the drone's ``p``
        (B', 3) m (33 candidates), stored as the drones' new tau; ``rows`` (B,) bool as in ``act``."""
        if self.settings.clock == "time":
            return t
        sel = slice(None) if rows is None else np.flatnonzero(rows)
        tau, elapsed = self.tau[sel], np.maximum(t - self._t_last[sel], 0.0)
        cand = tau[None, :] + np.linspace(0.0, self.settings.clock_rate, 33)[:, None] * elapsed[None, :]  # (K, B')
        d2 = np.sum((self.ref.sample(cand)["p"] - p[None]) ** 2, axis=-1)
        new = cand[np.argmin(d2, axis=0), np.arange(cand.shape[1])]
        self.tau[sel], self._t_last[sel] = new, t
        return new

    def reference_stages(self, state: np.ndarray, t: np.ndarray, accel: np.ndarray | None = None) -> np.ndarray:
        """(N, B, nt) tau_ref per stage: [p, q (sign-matched to the measured q), v, T, omega] (ctbr),
        [p, q, v, omega, rotor thrusts] (rotor), [p, q, v, omega, T, omega_cmd] (ctbr_loop: omega_cmd = omega +
        omega' / K, the command that makes the rate loop follow the reference's rates; omega' by a 10 ms
        forward difference of the reference) or [p, q, v, omega, T, tau, T, omega_cmd] (ctbr_lag; tau = the
        reference rotors' torques; the lag states have no weight).

        ``accel`` (B, 3) m/s^2: a world-frame disturbance acceleration d held over the horizon. The model has no
        disturbance input, so the MPC plans in the frame that falls with d: p~ = p - d tau^2 / 2, v~ = v - d tau
        (tau = time ahead) obeys the undisturbed model exactly, so the reference is shifted by the same amounts."""
        N, dt = self.settings.horizon, self.settings.dt
        tau = dt * np.arange(N)
        r = self.ref.sample(t[None, :] + tau[:, None], coast=self.settings.coast)  # (N, B, ...)
        if accel is not None:
            r["p"] = r["p"] - 0.5 * tau[:, None, None] ** 2 * accel[None]
            r["v"] = r["v"] - tau[:, None, None] * accel[None]
        q = r["q"]
        q = np.where((np.sum(q * state[None, :, 3:7], axis=-1) < 0)[..., None], -q, q)
        if self.settings.model == "rotor":
            return np.concatenate([r["p"], q, r["v"], r["omega"], r["thrust"]], axis=-1)
        T = (r["c"] * self.drone.mass)[..., None]
        if self.settings.model in ("ctbr_loop", "ctbr_lag"):
            h = 0.01
            w_next = self.ref.sample(t[None, :] + tau[:, None] + h)["omega"]
            w_cmd = r["omega"] + (w_next - r["omega"]) / (h * np.asarray(self.drone.rate_gain, dtype=float))
            if self.settings.model == "ctbr_lag":
                torque = np.einsum("...j,ij->...i", r["thrust"], self._alloc[1:])
                return np.concatenate([r["p"], q, r["v"], r["omega"], T, torque, T, w_cmd], axis=-1)
            return np.concatenate([r["p"], q, r["v"], r["omega"], T, w_cmd], axis=-1)
        return np.concatenate([r["p"], q, r["v"], T, r["omega"]], axis=-1)

    def solve(self, state: np.ndarray, t: np.ndarray, accel: np.ndarray | None = None,
              rows: np.ndarray | None = None):
        """Solve for the drones ``rows`` (default all; state, t, accel are already those rows' values)."""
        idx = torch.arange(self.B) if rows is None else torch.as_tensor(np.flatnonzero(rows))
        C = self.C if rows is None else self.C[:, idx].contiguous()
        u_init = self.u if rows is None else self.u[:, idx].contiguous()
        tau_ref = torch.as_tensor(self.reference_stages(state, t, accel))
        c = -C * tau_ref
        x0 = torch.as_tensor(self.model_state(state, rows))
        with torch.no_grad():
            sol = self.mpc(x0, C, c, u_init=u_init)
        self.stats["steps"] += 1
        self.stats["failed"] += int(sol.failed.sum())
        self.stats["unconverged"] += int((~sol.converged & ~sol.failed).sum())
        # warm start for the next control step: the solution shifted by control_dt (linear in the stage index)
        frac = min(self.control_dt / self.settings.dt, 1.0)
        u = sol.u
        self.u[:, idx] = torch.cat([(1 - frac) * u[:-1] + frac * u[1:], u[-1:]], 0)
        return sol

    def model_state(self, state: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """(B', nx) float64 initial state of the MPC from the measured (B', 13) [p, q, v, omega]; ctbr_lag appends
        its predicted lag states (the drones ``rows``)."""
        if self.settings.model != "ctbr_lag":
            return np.ascontiguousarray(state[:, : self.model.nx], dtype=np.float64)
        lag = self.lag_state if rows is None else self.lag_state[rows]
        return np.concatenate([np.asarray(state[:, :13], dtype=np.float64), lag], axis=1)

    def _predict_lag(self, state: np.ndarray, action: np.ndarray, rows: np.ndarray | None) -> None:
        """ctbr_lag: move the lag states one control period on under the action sent (B', 4) [c, omega_cmd]:
        an open-loop motor model of the controller's own commands (the same in sim, SITL and real flight; its
        error decays with tm since every step ends at the command's response)."""
        x = torch.as_tensor(self.model_state(state, rows))
        u = torch.as_tensor(np.concatenate([action[:, :1] * self.drone.mass, action[:, 1:]], axis=1))
        lag = self._lag_model.step(x, u)[:, 13:17].numpy()
        bad = ~np.isfinite(lag).all(axis=1)  # a non-finite measurement would stick in the lag states for good
        if bad.any():
            lag[bad] = self._hover_lag
            self.stats["lag_resets"] = self.stats.get("lag_resets", 0) + int(bad.sum())
        if rows is None:
            self.lag_state[:] = lag
        else:
            self.lag_state[rows] = lag

    def act(self, state: np.ndarray, t: np.ndarray, accel: np.ndarray | None = None,
            rows: np.ndarray | None = None, thrust_map=None) -> np.ndarray:
        """(B, 4) world actions; with ``rows`` (B,) bool only those drones are solved (finished episodes cost
        nothing) and the others get the hover command. ``thrust_map``: (B,) -> (B,) applied to the collective
        thrust c before the command is sent (the L1 element's compensation), so that ctbr_lag's lag prediction
        uses the command the world really gets."""
        if rows is not None and not rows.all():
            out = np.tile(np.array([self.drone.gravity, 0.0, 0.0, 0.0]), (self.B, 1))
            if rows.any():
                out[rows] = self._act(state[rows], t[rows], None if accel is None else accel[rows], rows)
        else:
            out, rows = self._act(state, t, accel, None), None
        if thrust_map is not None:
            out[:, 0] = thrust_map(out[:, 0])
        if self._lag_model is not None and (rows is None or rows.any()):
            self._predict_lag(state if rows is None else state[rows], out if rows is None else out[rows], rows)
        return out

    def _act(self, state: np.ndarray, t: np.ndarray, accel: np.ndarray | None, rows: np.ndarray | None):
        sol = self.solve(state, self.reference_time(state[:, :3], t, rows), accel, rows)
        u_thrust, u_rates = self.planned_input(sol.u, self.settings.thrust_lead), self.planned_input(
            sol.u, self.settings.rate_lead)
        if self.settings.model in ("ctbr", "ctbr_loop", "ctbr_lag"):
            return np.concatenate([u_thrust[:, :1] / self.drone.mass, u_rates[:, 1:]], axis=1)
        out = self.rotor_to_ctbr(u_rates, state[:, 10:13])
        out[:, 0] = u_thrust.sum(-1) / self.drone.mass  # the allocation's thrust row is the rotors' sum
        return out

    def planned_input(self, u: torch.Tensor, lead: float) -> np.ndarray:
        """(B, nu): the plan u (N, B, nu) at ``lead`` s after now, linear between the first two stages."""
        w = lead / self.settings.dt
        return ((1.0 - w) * u[0] + w * u[1]).numpy() if w > 0 else u[0].numpy()

    def rotor_to_ctbr(self, f: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """Rotor thrusts f (B, 4) N -> the world's action [c, omega_cmd] (B, 4).

        The world's inner loop (``quadrace.rate_controller``) is a P rate loop, omega' = K (omega_cmd - omega)
        (plus gyroscopic feed-forward), so over one control period T the rate moves by
        (omega_cmd - omega)(1 - exp(-K T)). The MPC's plan moves it by alpha T with alpha = J^-1 (tau(f) -
        omega x J omega); equating the two gives omega_cmd = omega + alpha T / (1 - exp(-K T)). Motor lag is
        not inverted. Rates are clipped to the drone's limits (then the rotation is smaller than planned)."""
        # (B, 4) [T, tau]; an elementwise product + row sum, not a BLAS matmul whose rounding depends on B
        wrench = (f[:, None, :] * self._alloc[None]).sum(-1)
        J, T = self._J, self.control_dt
        alpha = (wrench[:, 1:] - cross(omega, J * omega)) / J
        w_cmd = np.clip(omega + alpha * T * self._lead, -self._rates, self._rates)
        return np.concatenate([wrench[:, :1] / self.drone.mass, w_cmd], axis=1)
