"""Time-optimal reference through a track's gates: a multiple-shooting NLP on the full rotor-level model
(CasADi + IPOPT, the optional extra ``quadrace[baselines]``).

Model (the world's drone, ``assets/drones/``; the same equations as ``acmpc.dynamics`` 'rotor', no drag):
x = [p (3), q (4, wxyz), v (3), omega (3)], u = rotor thrusts f (4, N) in the world's rotor order,
p' = v, q' = 0.5 q (x) [0, omega], v' = R(q) [0, 0, sum f] / m - g e_z, omega' = J^-1 (tau - omega x J omega),
[sum f, tau] = allocation @ f; one RK4 step per node.

Formulation ``segments`` (default; ``docs/baselines.md``): one segment per gate to pass, ``nodes``
nodes each, a free duration T_s per segment (dt_s = T_s / nodes); minimize sum T_s subject to
    x_0 = the track's start at rest (level, start yaw), the dynamics at every node,
    0 <= f <= thrust_margin * f_max, |omega| <= the drone's rate limits, z >= z_min, inside the world box,
    at the last node of segment s: |p - gate_s| <= gate_tol and v . gate_x >= 0 (through it, forward).
Initial guess: straight lines through the gate centres at ``speed_guess``, level attitude, hover thrust.

Not modelled (and so the reference has no margin for them): drag, motor lag, the rate loop, latency. The
solution sits on the thrust limit most of the time (time-optimal = bang-bang): plan a derated variant
(``thrust_margin`` 0.9) for a tracking controller that needs margin.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from acmpc.baselines.reference import Reference, drone_hash, track_hash
from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.rotations import quat_from_yaw
from quadrace.track import Track

MODES = ("segments", "cpc")
INSTALL_HINT = "the planner needs CasADi: pip install 'quadrace[baselines]' (or pip install casadi)"


class PlanError(ConfigError):
    """The NLP has no solution we trust (IPOPT's status and the worst violated gate / bound are named)."""


@dataclass(frozen=True)
class PlanSettings:
    """nodes per segment; thrust_margin: fraction of the rotor thrust limit the plan may use; gate_tol (m):
    radius of the ball around a gate centre the segment must end in; z_min (m): lowest altitude; box_margin
    (m) from the world box faces; speed_guess (m/s) of the straight-line initial guess; max_iter of IPOPT."""

    mode: str = "segments"
    nodes: int = 20
    thrust_margin: float = 1.0
    rate_margin: float = 1.0  # fraction of the drone's body-rate limits the plan may use
    gate_tol: float = 0.3
    z_min: float = 0.2
    box_margin: float = 0.2
    speed_guess: float = 8.0
    max_iter: int = 3000
    periodic: bool = False  # a flying lap: from the last gate through every gate back to it, end state = start

    def validate(self) -> PlanSettings:
        if self.mode not in MODES:
            raise ConfigError(f"plan mode must be one of {MODES}, got {self.mode!r}")
        if not (isinstance(self.nodes, int) and 2 <= self.nodes <= 200):
            raise ConfigError(f"nodes must be an integer in [2, 200], got {self.nodes!r}")
        for name in ("thrust_margin", "rate_margin"):
            if not 0.2 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0.2, 1.0], got {getattr(self, name)}")
        for name in ("gate_tol", "speed_guess"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        return self


def _casadi():
    try:
        import casadi
    except ImportError:
        raise ConfigError(INSTALL_HINT) from None
    return casadi


def _dynamics(ca, drone: DroneParams):
    """CasADi function x' = f(x, u) of the rotor-level model."""
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    q, v, w = x[3:7], x[7:10], x[10:13]
    A = drone.allocation
    J = np.asarray(drone.inertia, dtype=float)
    thrust = ca.sum1(u)
    tau = ca.mtimes(ca.DM(A[1:]), u)
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    re3 = ca.vertcat(2 * (qw * qy + qx * qz), 2 * (qy * qz - qw * qx), qw * qw - qx * qx - qy * qy + qz * qz)
    qdot = 0.5 * ca.vertcat(-qx * w[0] - qy * w[1] - qz * w[2], qw * w[0] + qy * w[2] - qz * w[1],
                            qw * w[1] - qx * w[2] + qz * w[0], qw * w[2] + qx * w[1] - qy * w[0])
    vdot = re3 * thrust / drone.mass - ca.DM([0, 0, drone.gravity])
    Jw = ca.vertcat(J[0] * w[0], J[1] * w[1], J[2] * w[2])
    wdot = (tau - ca.cross(w, Jw)) / ca.DM(J)
    return ca.Function("f", [x, u], [ca.vertcat(v, qdot, vdot, wdot)])


def _rk4(f, x, u, h):
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _targets(track: Track, periodic: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Gate centres (S, 3) and pass directions (S, 3) in flying order, laps included (``periodic``: one lap)."""
    idx = np.arange(track.num_gates if periodic else track.total_gates) % track.num_gates
    return track.gate_pos[idx], track.gate_rot[idx][:, :, 0]


def initial_guess(track: Track, drone: DroneParams, s: PlanSettings) -> dict[str, np.ndarray]:
    """Straight lines start -> gate 1 -> ... at ``speed_guess`` (``periodic``: from the last gate):
    X (13, S*N+1), U (4, S*N), T (S,)."""
    gates, _ = _targets(track, s.periodic)
    pts = np.vstack([gates[-1] if s.periodic else track.start_pos, gates])
    S, N = gates.shape[0], s.nodes
    T = np.maximum(np.linalg.norm(np.diff(pts, axis=0), axis=1) / s.speed_guess, 0.1)
    X = np.zeros((13, S * N + 1))
    q0 = quat_from_yaw(track.start_yaw)
    for k in range(S):
        a, b = pts[k], pts[k + 1]
        frac = np.arange(N) / N
        X[0:3, k * N:(k + 1) * N] = (a[:, None] + (b - a)[:, None] * frac[None])
        X[7:10, k * N:(k + 1) * N] = ((b - a) / T[k])[:, None]
    X[0:3, -1] = pts[-1]
    X[7:10, -1] = X[7:10, -2]
    X[3:7] = q0[:, None]
    U = np.full((4, S * N), drone.mass * drone.gravity / 4)
    return {"X": X, "U": U, "T": T}


def _gate_constraints(ca, opti, s: PlanSettings, k: int, p_end, v_end, gates: np.ndarray, gate_x: np.ndarray):
    d = p_end - gates[k]
    opti.subject_to(ca.dot(d, d) <= s.gate_tol**2)
    opti.subject_to(ca.dot(v_end, gate_x[k]) >= 0)


def plan(track: Track, drone: DroneParams, settings: PlanSettings | None = None,
         verbose: bool = False) -> Reference:
    """Solve the time-optimal NLP of ``track`` for ``drone``; raise :class:`PlanError` if IPOPT does not
    succeed. Returns a :class:`Reference` (one sample per node) whose meta has the lap time, segment times,
    solve time (s), IPOPT status and iterations. ``settings.mode``: 'segments' or 'cpc' (``plan_cpc``)."""
    s = (settings or PlanSettings()).validate()
    if track.task != "racing" or track.num_gates == 0:
        raise ConfigError(f"track '{track.name}' has no gates: the planner plans races (hover needs no plan)")
    if s.mode == "cpc":
        return plan_cpc(track, drone, s, verbose)
    return _plan_segments(track, drone, s, verbose)


def _common_bounds(ca, opti, X, U, track: Track, drone: DroneParams, s: PlanSettings) -> float:
    """Start state (at rest at the track's start, or ``periodic``: the end state), thrust, rate and box bounds
    shared by both formulations. Returns f_max (N per rotor)."""
    if s.periodic:  # a flying lap: it starts where and how it ends (at the last gate, see _plan_segments)
        opti.subject_to(X[:, 0] == X[:, -1])
        # a free start attitude must be a unit quaternion: the model's R(q) e3 scales with |q|^2 (an unnormalized
        # q would multiply the thrust; from rest q0 is fixed and the kinematics keep |q| = 1)
        opti.subject_to(ca.sumsqr(X[3:7, 0]) == 1)
    else:
        opti.subject_to(X[:, 0] == np.concatenate([track.start_pos, quat_from_yaw(track.start_yaw), np.zeros(6)]))
    f_max = s.thrust_margin * drone.thrust_max
    rates = s.rate_margin * np.asarray(drone.rate_limits, dtype=float)
    lo = np.maximum(track.box_min + s.box_margin, [-np.inf, -np.inf, s.z_min])
    hi = track.box_max - s.box_margin
    opti.subject_to(opti.bounded(drone.thrust_min, ca.vec(U), f_max))
    for a in range(3):
        opti.subject_to(opti.bounded(-rates[a], X[10 + a, :], rates[a]))
        opti.subject_to(opti.bounded(lo[a], X[a, :], hi[a]))
    return f_max


def _solve(opti, s: PlanSettings, verbose: bool):
    opti.solver("ipopt", {"print_time": False, "ipopt.sb": "yes"},
                {"print_level": 5 if verbose else 0, "max_iter": s.max_iter, "tol": 1e-7})
    t0 = time.perf_counter()
    try:
        sol = opti.solve()
        ok, val = True, sol.value
    except RuntimeError:
        ok, val = False, opti.debug.value
    stats = opti.stats()
    status = str(stats.get("return_status", "unknown"))
    ok = ok and status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    return ok, val, status, int(stats.get("iter_count", -1)), time.perf_counter() - t0


def plan_cpc(track: Track, drone: DroneParams, s: PlanSettings, verbose: bool = False) -> Reference:
    """CPC-style progress formulation (Foehn et al. 2021, Science Robotics): one total time T on a uniform grid
    of ``nodes`` x gates nodes; per gate j a progress variable lambda_j (1 -> 0) that may only drop by mu_j,k
    at a node within ``gate_tol`` of the gate (complementarity mu (|p - g|^2 - nu) = 0, 0 <= nu <= tol^2), gates
    in order (lambda_j <= lambda_j+1). The gate may be passed at any node, not only at segment ends, so it can
    beat 'segments' slightly; it needs dist / node < tol to be well posed, is ~10-60x slower to solve, and is
    initialized here from the segments solution (resampled onto the uniform grid) so it refines it."""
    ca = _casadi()
    if s.periodic:
        raise ConfigError("the periodic flying lap is planned with --mode segments")
    seg = _plan_segments(track, drone, PlanSettings(**{**asdict(s), "mode": "segments"}), verbose=False)
    gates, _ = _targets(track)
    S, N = gates.shape[0], s.nodes
    K = S * N
    f = _dynamics(ca, drone)
    opti = ca.Opti()
    X, U, T = opti.variable(13, K + 1), opti.variable(4, K), opti.variable()
    lam, mu, nu = opti.variable(S, K + 1), opti.variable(S, K), opti.variable(S, K)
    f_max = _common_bounds(ca, opti, X, U, track, drone, s)
    h = T / K
    opti.subject_to(lam[:, 0] == 1)
    opti.subject_to(lam[:, K] == 0)
    for k in range(K):
        opti.subject_to(X[:, k + 1] == _rk4(f, X[:, k], U[:, k], h))
        opti.subject_to(lam[:, k + 1] == lam[:, k] - mu[:, k])
        for j in range(S):
            d = X[0:3, k + 1] - gates[j]
            opti.subject_to(mu[j, k] * (ca.dot(d, d) - nu[j, k]) == 0)
        if S > 1:
            opti.subject_to(lam[:-1, k + 1] <= lam[1:, k + 1])
    opti.subject_to(opti.bounded(0, ca.vec(mu), 1))
    opti.subject_to(opti.bounded(0, ca.vec(nu), s.gate_tol**2))
    opti.subject_to(opti.bounded(0.02, T, 60.0))
    opti.minimize(T)
    # initial guess: the segments solution on the uniform grid; each gate's progress drops where it passed it
    tg = np.linspace(0.0, seg.duration, K + 1)
    r = seg.sample(tg)
    opti.set_initial(X, np.vstack([r["p"].T, r["q"].T, r["v"].T, r["omega"].T]))
    opti.set_initial(U, r["thrust"][:-1].T)
    opti.set_initial(T, seg.duration)
    t_gate = np.cumsum(seg.meta["segment_times"])
    k_gate = np.clip(np.searchsorted(tg, t_gate) - 1, 0, K - 1)
    lam0, mu0 = np.ones((S, K + 1)), np.zeros((S, K))
    for j in range(S):
        lam0[j, k_gate[j] + 1:] = 0.0
        mu0[j, k_gate[j]] = 1.0
    opti.set_initial(lam, lam0)
    opti.set_initial(mu, mu0)
    opti.set_initial(nu, np.full((S, K), 0.5 * s.gate_tol**2))
    ok, val, status, iters, solve_s = _solve(opti, s, verbose)
    if not ok:
        raise PlanError(f"track '{track.name}': the CPC formulation found no time-optimal path (IPOPT: {status}, "
                        f"{iters} iterations); the segments plan solved ({seg.meta['lap_time']:.3f} s): use "
                        f"--mode segments or more --nodes (need distance per node < gate tol {s.gate_tol} m); "
                        f"no reference written")
    Xv, Uv, Tv = np.asarray(val(X)), np.asarray(val(U)), float(val(T))
    muv = np.asarray(val(mu)).reshape(S, K)
    k_pass = np.argmax(muv, axis=1) + 1  # node where each gate's progress dropped
    t = np.linspace(0.0, Tv, K + 1)
    passes = t[k_pass]
    thrust = np.hstack([Uv, Uv[:, -1:]]).T
    meta: dict[str, Any] = {
        "planner": "time-optimal (cpc)", "track": track.name, "track_hash": track_hash(track), "drone": drone.name,
        "drone_hash": drone_hash(drone), "gravity": float(drone.gravity), "settings": asdict(s), "lap_time": Tv,
        "segment_times": np.diff(np.concatenate([[0.0], passes])).tolist(), "solve_time_s": solve_s,
        "ipopt_status": status, "ipopt_iterations": iters, "segments_lap_time": seg.meta["lap_time"],
        "segments_solve_time_s": seg.meta["solve_time_s"],
        "peak_speed": float(np.linalg.norm(Xv[7:10], axis=0).max()), "f_max": f_max,
        "max_node_spacing": float(np.linalg.norm(np.diff(Xv[0:3], axis=1), axis=0).max()),
    }
    return Reference(t=t, p=Xv[0:3].T, q=Xv[3:7].T, v=Xv[7:10].T, omega=Xv[10:13].T, thrust=thrust,
                     c=thrust.sum(1) / drone.mass, meta=meta)


def _plan_segments(track: Track, drone: DroneParams, s: PlanSettings, verbose: bool) -> Reference:
    ca = _casadi()
    gates, gate_x = _targets(track, s.periodic)
    S, N = gates.shape[0], s.nodes
    f = _dynamics(ca, drone)
    opti = ca.Opti()
    X = opti.variable(13, S * N + 1)
    U = opti.variable(4, S * N)
    T = opti.variable(S)
    f_max = _common_bounds(ca, opti, X, U, track, drone, s)
    for k in range(S):
        h = T[k] / N
        for j in range(k * N, (k + 1) * N):
            opti.subject_to(X[:, j + 1] == _rk4(f, X[:, j], U[:, j], h))
        _gate_constraints(ca, opti, s, k, X[0:3, (k + 1) * N], X[7:10, (k + 1) * N], gates, gate_x)
    opti.subject_to(opti.bounded(0.02, T, 30.0))
    opti.minimize(ca.sum1(T))
    guesses = [lambda: initial_guess(track, drone, s)]
    if s.periodic:  # straight lines solve most flying laps; a U-turn or a loop needs the two-lap guess
        guesses.append(lambda: _periodic_guess(track, drone, s, verbose))
    t_start = time.perf_counter()
    for make_guess in guesses:
        guess = make_guess()
        opti.set_initial(X, guess["X"])
        opti.set_initial(U, guess["U"])
        opti.set_initial(T, guess["T"])
        ok, val, status, iters, _ = _solve(opti, s, verbose)
        if ok:
            break
    solve_s = time.perf_counter() - t_start  # every attempt, the two-lap guess's own solve included
    if not ok:
        raise PlanError(_failure(track, s, status, gates, val(X), val(U), f_max))
    Xv, Uv, Tv = np.asarray(val(X)), np.asarray(val(U)), np.atleast_1d(np.asarray(val(T), dtype=float))
    t = np.concatenate([[0.0], np.cumsum(np.repeat(Tv / N, N))])
    thrust = np.hstack([Uv, Uv[:, -1:]]).T  # the last node holds the last input
    meta: dict[str, Any] = {
        "planner": "time-optimal", "track": track.name, "track_hash": track_hash(track), "drone": drone.name,
        "drone_hash": drone_hash(drone), "gravity": float(drone.gravity), "settings": asdict(s),
        "lap_time": float(Tv.sum()),
        "segment_times": [float(v) for v in Tv], "solve_time_s": solve_s, "ipopt_status": status,
        "ipopt_iterations": iters, "peak_speed": float(np.linalg.norm(Xv[7:10], axis=0).max()),
        "periodic": s.periodic,
    }
    return Reference(t=t, p=Xv[0:3].T, q=Xv[3:7].T, v=Xv[7:10].T, omega=Xv[10:13].T, thrust=thrust,
                     c=thrust.sum(1) / drone.mass, meta=meta)


def _periodic_guess(track: Track, drone: DroneParams, s: PlanSettings, verbose: bool) -> dict[str, np.ndarray]:
    """The flying lap's initial guess: the second lap of the race from rest over two laps (from the first lap's
    last gate to the second's), nearly periodic already; straight lines leave IPOPT infeasible on tracks that
    turn back (a U-turn, the vertical track's loop)."""
    G, N = track.num_gates, s.nodes
    two = _plan_segments(dataclasses.replace(track, laps=2), drone, dataclasses.replace(s, periodic=False), verbose)
    X = np.vstack([two.p.T, two.q.T, two.v.T, two.omega.T])
    return {"X": X[:, G * N:], "U": two.thrust[G * N:-1].T, "T": np.asarray(two.meta["segment_times"][G:])}


def _failure(track: Track, s: PlanSettings, status: str, gates: np.ndarray, X: Any, U: Any, f_max: float) -> str:
    """Name what is wrong at IPOPT's last iterate: the gate missed by the most, else the thrust bound."""
    X, U = np.asarray(X), np.asarray(U)
    ends = X[0:3, s.nodes::s.nodes].T  # (S, 3) segment ends
    miss = np.linalg.norm(ends - gates, axis=1) - s.gate_tol
    k = int(np.argmax(miss))
    msg = f"track '{track.name}': the planner found no time-optimal path (IPOPT: {status})"
    if miss[k] > 1e-3:
        g = k % track.num_gates
        msg += (f"; segment {k + 1} ends {miss[k] + s.gate_tol:.2f} m from gate {g + 1} at "
                f"{np.round(gates[k], 2).tolist()} (tolerance {s.gate_tol} m): is that gate reachable?")
    if s.thrust_margin < 1.0 or np.max(U) > f_max + 1e-3:
        msg += f"; thrust margin {s.thrust_margin} (<= {f_max:.2f} N per rotor) may be too low"
    return msg + "; no reference written"
