"""The point-mass lower bound on a track's lap time (CasADi + IPOPT, ``quadrace[baselines]``): the same race
as ``acmpc.baselines.planner`` for a point mass with bounded thrust acceleration, no attitude and no rate limit."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from acmpc.baselines.planner import PlanError, PlanSettings, _casadi, _gate_constraints, _targets, initial_guess
from quadrace.drone import DroneParams
from quadrace.track import Track


def point_mass_bound(track: Track, drone: DroneParams, settings: PlanSettings | None = None) -> dict[str, Any]:
    """The same race for a point mass whose thrust acceleration |a + g e_z| <= thrust_margin * 4 f_max / m
    (no attitude, no rate limit): a lower bound on the lap time of the full model (and its initial guess).
    Returns lap_time, segment_times, p (S*N+1, 3), v, solve_time_s, status."""
    ca = _casadi()
    s = (settings or PlanSettings()).validate()
    if s.periodic:
        raise PlanError("the point-mass bound is computed for the race from rest, not for a periodic lap")
    gates, gate_x = _targets(track)
    S, N = gates.shape[0], s.nodes
    a_max = s.thrust_margin * 4 * drone.thrust_max / drone.mass
    opti = ca.Opti()
    P, V, A, T = opti.variable(3, S * N + 1), opti.variable(3, S * N + 1), opti.variable(3, S * N), opti.variable(S)
    opti.subject_to(P[:, 0] == track.start_pos)
    opti.subject_to(V[:, 0] == 0)
    g = ca.DM([0, 0, drone.gravity])
    for k in range(S):
        h = T[k] / N
        for j in range(k * N, (k + 1) * N):
            opti.subject_to(P[:, j + 1] == P[:, j] + h * V[:, j] + 0.5 * h * h * (A[:, j] - g))
            opti.subject_to(V[:, j + 1] == V[:, j] + h * (A[:, j] - g))
        _gate_constraints(ca, opti, s, k, P[:, (k + 1) * N], V[:, (k + 1) * N], gates, gate_x)
    for j in range(S * N):
        opti.subject_to(ca.sumsqr(A[:, j]) <= a_max**2)
    opti.subject_to(P[2, :] >= s.z_min)
    opti.subject_to(opti.bounded(0.02, T, 30.0))
    opti.minimize(ca.sum1(T))
    guess = initial_guess(track, drone, s)
    opti.set_initial(P, guess["X"][0:3])
    opti.set_initial(V, guess["X"][7:10])
    opti.set_initial(A, np.tile(g.full(), (1, S * N)))
    opti.set_initial(T, guess["T"])
    opti.solver("ipopt", {"print_time": False, "ipopt.sb": "yes"}, {"print_level": 0, "max_iter": s.max_iter})
    t0 = time.perf_counter()
    try:
        sol = opti.solve()
    except RuntimeError:
        raise PlanError(f"track '{track.name}': the point-mass bound did not solve "
                        f"(IPOPT: {opti.stats().get('return_status')})") from None
    Tv = np.atleast_1d(np.asarray(sol.value(T), dtype=float))
    return {"lap_time": float(Tv.sum()), "segment_times": Tv.tolist(), "p": np.asarray(sol.value(P)).T,
            "v": np.asarray(sol.value(V)).T, "solve_time_s": time.perf_counter() - t0,
            "status": str(opti.stats()["return_status"])}
