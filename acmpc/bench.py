"""``quadrace bench mpc``: forward and forward+backward time of the MPC layer vs mpc.pytorch.

Same problem generator (:func:`make_problem`, the one the recorded mpc.pytorch table was timed on) and settings
(AC-MPC's: 5 iterations, eps 0.1, line search 5 x 0.2 = :meth:`MPCSettings.acmpc`) as the reference harness;
float32, 1 thread, mean over whole cycles of 3 problem instances; forward+backward is ``u[0].sum().backward()``
w.r.t. the diagonal cost q and the linear term p, solver built inside the timed call.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import statistics
import time

import numpy as np
import torch

from acmpc.dynamics import MODELS, QuadModel, QuadParams, make_model
from acmpc.solver import DiffMPC, MPCSettings
from quadrace import ConfigError
from quadrace.drone import DroneParams

#: Recorded mpc.pytorch 0.0.6 times (float32, RK4, AC-MPC settings, 1 thread), mean ms: (fwd, fwd+bwd), measured
#: on the project's 2-core CPU machine on :func:`make_problem`'s problems. Used only when mpc.pytorch is not
#: installed, and labelled so: a ratio against a number timed on another machine state is not a measurement.
REFERENCE_SOURCE = "recorded, project 2-core CPU"
REFERENCE_MS = {(2, 1): (12.3, 16.8), (2, 64): (20.7, 27.6), (2, 1024): (98.0, 150.0), (5, 1): (23.3, 28.7),
                (5, 1024): (469.0, 534.0), (10, 1): (46.0, 55.0), (10, 64): (121.0, 140.0),
                (10, 1024): (1197.0, 1357.0)}


def bench_model(kind: str) -> QuadModel:
    """``rotor``: the reference problem's constants; ``ctbr`` / ``ctbr_loop`` / ``ctbr_lag``: the 4s drone (no
    reference for them)."""
    if kind not in MODELS:
        raise ConfigError(f"unknown MPC model '{kind}' (known: {', '.join(MODELS)})")
    if kind == "rotor":
        return make_model("rotor", QuadParams.reference())
    return make_model(kind, DroneParams())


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
    nearby target at hover input + N(0, u_ref_std^2) (the ctbr models: thrust + 4 N(0, u_ref_std^2), rates
    N(0, u_ref_std^2)).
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
    parts = [p0, _quat_from_rpy(ang), v0] + ([w0] if nx >= 13 else [])
    if model.kind == "ctbr_lag":  # lag states: thrust near hover, small torques (N m)
        parts += [model.hover_u[:1] + 2.0 * torch.randn(B, 1, generator=g, dtype=f64),
                  0.05 * torch.randn(B, 3, generator=g, dtype=f64)]
    x0 = torch.cat(parts, -1)
    zq = logit_std * torch.randn(N, B, nt, generator=g, dtype=f64)
    q = q_min + q_range * torch.sigmoid(zq)
    tau_ref = torch.zeros(N, B, nt, dtype=f64)
    tau_ref[:, :, 0:3] = p0 + (torch.rand(N, B, 3, generator=g, dtype=f64) - 0.5)
    tau_ref[:, :, 3] = 1.0
    tau_ref[:, :, 7:10] = torch.randn(N, B, 3, generator=g, dtype=f64)
    noise = u_ref_std * torch.randn(N, B, nu, generator=g, dtype=f64)
    if model.kind != "rotor":  # u[0] is the collective thrust: four rotors' worth of noise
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


def mpc_pytorch():
    """(mpc.mpc module, GradMethods, QuadCost) of an installed mpc.pytorch, or None. Its deprecation warnings
    (Tensor.lu, uint8 masks) are silenced so they stay out of the timings."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from mpc import mpc as mpc_mod
            from mpc.mpc import GradMethods, QuadCost
    except ImportError:
        return None
    return mpc_mod, GradMethods, QuadCost


class _NativeDynamics(torch.nn.Module):
    """mpc.pytorch's dynamics interface (forward(x, u) -> x_next, grad_input(x, u) -> (A, B)) on the same C++ step
    and Jacobian our solver uses: mpc.pytorch's time is then its solver's, not a slow model's (the torch model
    of acmpc.dynamics takes ~2 ms per step at B = 1, which would inflate the ratio)."""

    def __init__(self, model: QuadModel):
        super().__init__()
        from acmpc import _native

        self.core, self.enum, self.nx = _native.core, model.native_model, model.nx
        self.params = np.ascontiguousarray(model.native_params())

    def _step(self, x, u):
        xn, F, _ = self.core.dynamics(self.enum, self.params, np.ascontiguousarray(x.detach().double().numpy()),
                                      np.ascontiguousarray(u.detach().double().numpy()), None)
        return torch.from_numpy(xn).to(x.dtype), torch.from_numpy(F).to(x.dtype)

    def forward(self, x, u):
        return self._step(x, u)[0]

    def grad_input(self, x, u):
        F = self._step(x, u)[1]
        return F[..., : self.nx], F[..., self.nx:]


def _mpc_pytorch_calls(lib, model: QuadModel, N: int, B: int, probs: list[dict], state: dict):
    """fwd / fwd+bwd closures solving the same problems with mpc.pytorch at AC-MPC's settings (what the paper's
    code passes to mpc.MPC: 5 iterations, eps 0.1, line search 5 x 0.2, analytic Jacobians)."""
    import warnings

    mpc_mod, GradMethods, QuadCost = lib
    dt = torch.float32
    dx = _NativeDynamics(model)
    nu = model.nu
    lo = model.u_lower.to(dt).expand(N, B, nu).contiguous()
    hi = model.u_upper.to(dt).expand(N, B, nu).contiguous()
    u0 = model.hover_u.to(dt).expand(N, B, nu).contiguous()

    def solve(q, p, x0):
        ctrl = mpc_mod.MPC(model.nx, nu, N, u_lower=lo, u_upper=hi, u_init=u0, lqr_iter=5, eps=0.1,
                           linesearch_decay=0.2, max_linesearch_iter=5, exit_unconverged=False,
                           detach_unconverged=False, grad_method=GradMethods.ANALYTIC, verbose=-1, n_batch=B)
        return ctrl(x0, QuadCost(torch.diag_embed(q), p), dx)[1]

    def quiet(fn):
        """Its deprecation warnings and pnqp's "[WARNING] ... Did not converge" prints stay out of the output
        (the prints are counted in state["qp_warnings"])."""

        def run():
            out = io.StringIO()
            with warnings.catch_warnings(), contextlib.redirect_stdout(out):
                warnings.simplefilter("ignore")
                fn()
            state["qp_warnings"] = state.get("qp_warnings", 0) + out.getvalue().count("pnqp warning")

        return run

    def fwd():
        pr = probs[state["k"] % len(probs)]
        state["k"] += 1
        with torch.no_grad():
            solve(pr["q"], pr["p"], pr["x0"])

    def fwd_bwd():
        pr = probs[state["k"] % len(probs)]
        state["k"] += 1
        q = pr["q"].clone().requires_grad_(True)
        p = pr["p"].clone().requires_grad_(True)
        solve(q, p, pr["x0"])[0].sum().backward()

    return quiet(fwd), quiet(fwd_bwd)


def bench_one(model: QuadModel, N: int, B: int, settings: MPCSettings, budget_s: float = 1.0,
              n_problems: int = 3, gradient: str = "exact", live: bool = True) -> dict:
    """Our fwd / fwd+bwd times on ``n_problems`` problems; with ``live`` and mpc.pytorch installed, mpc.pytorch's
    on the same problems in the same process, alternating (ratio ``ref_source`` = "mpc.pytorch live"); else the
    recorded table (``ref_source`` says so)."""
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
    lib = mpc_pytorch() if live else None
    if lib is not None:  # same problems, same process, one right after the other
        ref_state = {"k": 0}
        ref_fwd, ref_fwd_bwd = _mpc_pytorch_calls(lib, model, N, B, probs, ref_state)
        ref_fwd()
        ref_fwd_bwd()
    fwd_ms = _timeit(fwd, reps, budget_s, n_problems)
    iters, conv = list(state["iters"]), list(state["conv"])
    state["k"] = 0
    fb_ms = _timeit(fwd_bwd, reps, budget_s, n_problems)
    if lib is not None:
        ref_state["k"] = 0
        ref: tuple[float, float] | None = (_timeit(ref_fwd, reps, budget_s, n_problems),
                                           _timeit(ref_fwd_bwd, reps, budget_s, n_problems))
        source = "mpc.pytorch live"
    else:
        ref = REFERENCE_MS.get((N, B)) if model.kind == "rotor" else None
        source = REFERENCE_SOURCE if ref else None
    return {"N": N, "B": B, "fwd_ms": fwd_ms, "fwd_bwd_ms": fb_ms,
            "ref_fwd_ms": ref[0] if ref else None, "ref_fwd_bwd_ms": ref[1] if ref else None,
            "speedup_fwd": ref[0] / fwd_ms if ref else None, "speedup_fwd_bwd": ref[1] / fb_ms if ref else None,
            "ref_source": source, "mean_iters": statistics.mean(iters), "converged_frac": statistics.mean(conv)}


def mpc_bench(model: str, horizons: list[int], batches: list[int], as_json: bool,
              budget_s: float = 1.0, live: bool = True) -> list[dict]:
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
                r = bench_one(m, N, B, MPCSettings.acmpc(), budget_s=budget_s, live=live)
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
        sources = sorted({r["ref_source"] for r in rows if r["ref_source"]})
        ref = " and ".join(sources) if sources else "none (mpc.pytorch not installed, no recorded entry)"
        print(f"model={model}, float32, 1 thread, settings=acmpc (max 5 iters, eps 0.1, line search 5 x 0.2); "
              f"x = reference (mpc.pytorch) / ours; reference: {ref}")
        if live and mpc_pytorch() is None and sources:
            print("  (a live side-by-side ratio needs mpc.pytorch: pip install --no-deps mpc==0.0.6)")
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
