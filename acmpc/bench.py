"""``quadrace bench mpc``: forward and forward+backward time of the MPC layer vs mpc.pytorch.

Same problem generator (:func:`make_problem`, a copy of ``make_problem`` in shared/diffmpc/diffmpc_ref.py)
and settings (AC-MPC's: 5 iterations, eps 0.1, line search 5 x 0.2 = :meth:`MPCSettings.acmpc`) as the
reference harness; float32, 1 thread, mean over whole cycles of 3 problem instances; forward+backward is
``u[0].sum().backward()`` w.r.t. the diagonal cost q and the linear term p, solver built inside the timed call.
"""

from __future__ import annotations

import json
import math
import statistics
import time

import torch

from acmpc.dynamics import MODELS, QuadModel, QuadParams, make_model
from acmpc.solver import DiffMPC, MPCSettings
from quadrace import ConfigError
from quadrace.drone import DroneParams

#: mpc.pytorch 0.0.6 on this machine (float32, RK4, AC-MPC settings, 1 thread), mean ms: (fwd, fwd+bwd)
REFERENCE_MS = {(2, 1): (12.3, 16.8), (2, 64): (20.7, 27.6), (2, 1024): (98.0, 150.0), (5, 1): (23.3, 28.7),
                (5, 1024): (469.0, 534.0), (10, 1): (46.0, 55.0), (10, 64): (121.0, 140.0),
                (10, 1024): (1197.0, 1357.0)}


def bench_model(kind: str) -> QuadModel:
    """``rotor``: the reference problem's constants; ``ctbr``: the 4s drone (there is no ctbr reference)."""
    if kind not in MODELS:
        raise ConfigError(f"unknown MPC model '{kind}' (known: {', '.join(MODELS)})")
    if kind == "rotor":
        return make_model("rotor", QuadParams.reference())
    return make_model("ctbr", DroneParams())


def _quat_from_rpy(rpy: torch.Tensor) -> torch.Tensor:
    r, p, y = rpy[:, 0] * 0.5, rpy[:, 1] * 0.5, rpy[:, 2] * 0.5
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                        cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)


def make_problem(N: int, B: int, seed: int = 0, dtype: torch.dtype = torch.float32, model: QuadModel | None = None,
                 q_min: float = 0.1, q_range: float = 1e3, logit_std: float = 2.0, p_noise: float = 10.0,
                 u_ref_std: float = 0.5) -> dict[str, torch.Tensor]:
    """Random hover-ish problems, the reference harness's generator (identical draws for ``rotor``).

    x0: position U(-1,1) m, roll/pitch U(+-15 deg), yaw U(+-30 deg), velocity N(0,1), rates N(0,0.5^2);
    q (N,B,nt) = q_min + q_range sigmoid(z); p = -q tau_ref + p_noise (sigmoid(z') - 0.5) with tau_ref a
    nearby target at hover input + N(0, u_ref_std^2) (``ctbr``: thrust + 4 N(0, u_ref_std^2), rates N(0, u_ref_std^2)).
    Returns dict(x0 (B,nx), q, p (N,B,nt)); C = q (diagonal), c = p.
    """
    model = model or bench_model("rotor")
    nx, nu = model.nx, model.nu
    nt = nx + nu
    g = torch.Generator().manual_seed(int(seed))
    f64 = torch.float64
    p0 = torch.rand(B, 3, generator=g, dtype=f64) * 2 - 1
    ang = (torch.rand(B, 3, generator=g, dtype=f64) * 2 - 1) * torch.tensor(
        [math.radians(15), math.radians(15), math.radians(30)], dtype=f64)
    v0 = torch.randn(B, 3, generator=g, dtype=f64)
    w0 = 0.5 * torch.randn(B, 3, generator=g, dtype=f64)
    parts = [p0, _quat_from_rpy(ang), v0] + ([w0] if nx == 13 else [])
    x0 = torch.cat(parts, -1)
    zq = logit_std * torch.randn(N, B, nt, generator=g, dtype=f64)
    q = q_min + q_range * torch.sigmoid(zq)
    tau_ref = torch.zeros(N, B, nt, dtype=f64)
    tau_ref[:, :, 0:3] = p0 + (torch.rand(N, B, 3, generator=g, dtype=f64) - 0.5)
    tau_ref[:, :, 3] = 1.0
    tau_ref[:, :, 7:10] = torch.randn(N, B, 3, generator=g, dtype=f64)
    noise = u_ref_std * torch.randn(N, B, nu, generator=g, dtype=f64)
    if model.kind == "ctbr":
        noise[..., 0] *= 4.0
    tau_ref[:, :, nx:] = model.hover_u + noise
    zp = logit_std * torch.randn(N, B, nt, generator=g, dtype=f64)
    p = -q * tau_ref + p_noise * (torch.sigmoid(zp) - 0.5)
    return {"x0": x0.to(dtype), "q": q.to(dtype), "p": p.to(dtype)}


def _timeit(fn, min_repeats: int, budget_s: float, multiple: int) -> float:
    """Mean ms over whole cycles of `multiple` calls, at least min_repeats, until budget_s is spent."""
    ts: list[float] = []
    t_start = time.perf_counter()
    while True:
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        if len(ts) >= min_repeats and len(ts) % multiple == 0 and time.perf_counter() - t_start > budget_s:
            break
    return 1e3 * statistics.mean(ts)


def bench_one(model: QuadModel, N: int, B: int, settings: MPCSettings, budget_s: float = 1.0,
              n_problems: int = 3, gradient: str = "exact") -> dict:
    probs = [make_problem(N, B, seed=1000 * k + N, model=model) for k in range(n_problems)]
    state = {"k": 0, "iters": [], "conv": []}

    def fwd():
        pr = probs[state["k"] % n_problems]
        state["k"] += 1
        with torch.no_grad():
            sol = DiffMPC(model, N, settings, gradient=gradient)(pr["x0"], pr["q"], pr["p"])
        state["iters"].append(float(sol.iters.double().mean()))
        state["conv"].append(float(sol.converged.double().mean()))

    def fwd_bwd():
        pr = probs[state["k"] % n_problems]
        state["k"] += 1
        q = pr["q"].clone().requires_grad_(True)
        p = pr["p"].clone().requires_grad_(True)
        sol = DiffMPC(model, N, settings, gradient=gradient)(pr["x0"], q, p)
        sol.u[0].sum().backward()

    for _ in range(n_problems):  # warm up (first call builds/loads the native core)
        fwd()
        fwd_bwd()
    state.update(k=0, iters=[], conv=[])
    reps = 3 * n_problems
    fwd_ms = _timeit(fwd, reps, budget_s, n_problems)
    iters, conv = list(state["iters"]), list(state["conv"])
    state["k"] = 0
    fb_ms = _timeit(fwd_bwd, reps, budget_s, n_problems)
    ref = REFERENCE_MS.get((N, B)) if model.kind == "rotor" else None
    return {"N": N, "B": B, "fwd_ms": fwd_ms, "fwd_bwd_ms": fb_ms,
            "ref_fwd_ms": ref[0] if ref else None, "ref_fwd_bwd_ms": ref[1] if ref else None,
            "speedup_fwd": ref[0] / fwd_ms if ref else None, "speedup_fwd_bwd": ref[1] / fb_ms if ref else None,
            "mean_iters": statistics.mean(iters), "converged_frac": statistics.mean(conv)}


def mpc_bench(model: str, horizons: list[int], batches: list[int], as_json: bool,
              budget_s: float = 1.0) -> list[dict]:
    """Time the MPC layer for each (N, B); print a table (or one JSON list) and return the rows.

    Rows: N, B, fwd_ms, fwd_bwd_ms (mean ms, float32, 1 thread), the reference's ms and the speedups
    (reference / ours; None where the reference table has no entry), mean iterations, converged fraction.
    """
    m = bench_model(model)
    if any(n < 1 for n in horizons) or any(b < 1 for b in batches):
        raise ConfigError(f"horizons and batches must be >= 1, got {horizons}, {batches}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rows = []
        for N in horizons:
            for B in batches:
                r = bench_one(m, N, B, MPCSettings.acmpc(), budget_s=budget_s)
                rows.append(r)
                if not as_json:
                    if len(rows) == 1:
                        print(_header())
                    print(_fmt_row(r), flush=True)
    finally:
        torch.set_num_threads(threads)
    if as_json:
        print(json.dumps(rows))
    else:
        print(f"model={model}, float32, 1 thread, settings=acmpc (max 5 iters, eps 0.1, line search 5 x 0.2); "
              "x = reference (mpc.pytorch) / ours")
    return rows


def _header() -> str:
    h = (f"{'N':>3} {'B':>5} | {'fwd ms':>8} {'ref':>7} {'x':>6} | {'fwd+bwd ms':>10} {'ref':>7} {'x':>6} | "
         f"{'iters':>5} {'conv':>5}")
    return h + "\n" + "-" * len(h)


def _fmt_row(r: dict) -> str:
    def f(v, w, p):
        return f"{v:>{w}.{p}f}" if v is not None else f"{'-':>{w}}"

    return (f"{r['N']:>3} {r['B']:>5} | "
            f"{f(r['fwd_ms'], 8, 3)} {f(r['ref_fwd_ms'], 7, 1)} {f(r['speedup_fwd'], 6, 0)} | "
            f"{f(r['fwd_bwd_ms'], 10, 3)} {f(r['ref_fwd_bwd_ms'], 7, 1)} {f(r['speedup_fwd_bwd'], 6, 0)} | "
            f"{r['mean_iters']:>5.2f} {r['converged_frac']:>5.2f}")


def _solve_with_grad(m: QuadModel, N: int, pr: dict, s: MPCSettings, dtype: torch.dtype):
    """Solve in ``dtype``; return the solution and d(sum u_0)/dp flattened per problem (B, N * nt)."""
    p = pr["p"].to(dtype).clone().requires_grad_(True)
    sol = DiffMPC(m, N, s)(pr["x0"].to(dtype), pr["q"].to(dtype), p)
    sol.u[0].sum().backward()
    B = p.shape[1]
    return sol, p.grad.double().permute(1, 0, 2).reshape(B, -1)


def accuracy_check(model: str = "rotor", horizons: tuple[int, ...] = (2, 5, 10), batch: int = 1024,
                   settings: MPCSettings | None = None, q_range: float = 1e5, seed: int = 0) -> list[dict]:
    """How honest is ``converged`` at the training settings? Held-out problems vs a tight float64 solve.

    For each horizon: ``batch`` problems of :func:`make_problem` (cost weights up to ``q_range``, the cost map's
    ``q_max``), solved in float32 at ``settings`` (default: the trainer's, ``TrainConfig`` mpc_max_iter / mpc_tol /
    mpc_u_tol) and with :meth:`MPCSettings.tight` in float64 (the optimum u*). Row: converged fraction, mean
    iterations, max |u - u*| (N or rad/s) over the flagged-converged and the other problems, the u_tol the flag
    promises, and the worst cosine between the implicit gradient d(sum u_0)/dp of a converged solve and the
    optimum's (1 = same direction; < 0 = pointing the wrong way).
    """
    from acmpc.config import TrainConfig

    if settings is None:
        cfg = TrainConfig()
        settings = MPCSettings(max_iter=cfg.mpc_max_iter, tol=cfg.mpc_tol, u_tol=cfg.mpc_u_tol)
    m = bench_model(model)
    rows = []
    for N in horizons:
        pr = make_problem(N, batch, seed=seed + 7 + N, model=m, dtype=torch.float64, q_range=q_range)

        ref, g_ref = _solve_with_grad(m, N, pr, MPCSettings.tight(), torch.float64)
        sol, g = _solve_with_grad(m, N, pr, settings, torch.float32)
        err = (sol.u.detach().double() - ref.u.detach()).abs().amax(dim=(0, 2))
        ok = sol.converged & ref.converged
        cos = torch.nn.functional.cosine_similarity(g, g_ref, dim=1)
        rows.append({"N": N, "B": batch, "converged_frac": float(sol.converged.double().mean()),
                     "mean_iters": float(sol.iters.double().mean()), "u_tol": settings.u_tol,
                     "max_err_converged": float(err[ok].max()) if ok.any() else None,
                     "max_err_unconverged": float(err[~sol.converged].max()) if (~sol.converged).any() else None,
                     "min_grad_cos_converged": float(cos[ok].min()) if ok.any() else None,
                     "ref_converged_frac": float(ref.converged.double().mean())})
    return rows
