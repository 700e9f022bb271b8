"""Batched box-constrained iLQR (the forward of the differentiable MPC layer).

Problem, per batch element (mpc.pytorch's convention and shapes, time-major)::

    min_u  sum_{t=0}^{N-1} 0.5 tau_t' C_t tau_t + c_t' tau_t,      tau_t = [x_t; u_t]  (nt = nx + nu)
    s.t.   x_0 = x_init,   x_{t+1} = f(x_t, u_t)  for t = 0 .. N-2,   u_lower <= u_t <= u_upper

The horizon ``N`` is mpc.pytorch's ``T``: N cost stages and N-1 dynamics steps (N = 2 is one step;
u_{N-1} only appears in the cost). ``f`` is an :class:`acmpc.dynamics.QuadModel`.

Algorithm (Tassa et al. 2014, control-limited DDP with Gauss-Newton stage Hessians): linearize along the
current trajectory, Riccati backward pass with a projected-Newton box QP per stage (clamped inputs get zero
feedback), forward rollout of the clamped feedback policy with a backtracking line search on the true cost,
Levenberg-Marquardt regularization of Q_uu when a stage QP is not convex or no step decreases the cost.
Converged (absolute units, documented in docs/training.md "MPC convergence") means, for the returned tensor:

- ``residual = max |projected dJ/du_{t,i}|`` over the free inputs (cost units per input unit) ``<= tol``
  (stationary), or
- ``step <= u_tol``: the last iteration was a full (alpha = 1, unregularized) Newton step that moved no input
  by more than ``u_tol`` (input units: N for rotor thrusts, N and rad/s for ctbr) -- the estimate of the
  distance to the optimum that bounds |u - u*| where the gradient test cannot (ill-conditioned costs).

In float32 every iterate is kept representable in float32 (computed in float64, its inputs rounded to the
nearest float32 inside the bounds), so the residual, the active set, the cost and x describe the returned tensor
itself; the rounding of its inputs is added to ``step``.

Active set (the inputs the implicit gradient holds at a bound): an input at a bound is held iff its multiplier,
dJ/du there, pushes it outward; an input strictly inside but within ``u_tol`` of a bound is held iff the stage
box QP of a backward pass at the returned iterate moves it onto the bound with the QP's gradient there (its
multiplier estimate) pushing outward. An input near a bound whose multiplier has the wrong sign moves into the
interior at the optimum: it is free, and holding it would drop its whole response from the gradient.

The hot loop is C++ (``acmpc/csrc/diffmpc.cpp``, float64 inside whatever the tensor dtype); gradients come
from :mod:`acmpc.implicit` (implicit differentiation, never unrolled).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from acmpc import _native
from acmpc.dynamics import QuadModel

GRADIENTS = ("exact", "gn")


@dataclass(frozen=True)
class MPCSettings:
    """Solver settings.

    max_iter: iLQR iterations (each: one backward pass + line search). tol: threshold on the absolute projected
    gradient (cost per input unit); u_tol: threshold on the last full Newton step, per input, in input units
    (N, rad/s) -- see the module doc. step_tol: also stop when the accepted step's 2-norm over the
    whole trajectory is below this (N; mpc.pytorch's ``eps``; 0 disables). ls_decay / ls_max_iter: step
    sizes 1, decay, decay^2, ... (mpc.pytorch's linesearch_decay / max_linesearch_iter). reg_*: LM
    regularization of Q_uu. qp_max_iter: projected-Newton iterations of each stage box QP.
    detach_unconverged: zero the gradients of problems that did not converge (failed ones always are).
    """

    max_iter: int = 50
    tol: float = 1e-9
    u_tol: float = 1e-6
    step_tol: float = 0.0
    ls_decay: float = 0.2
    ls_max_iter: int = 10
    reg_init: float = 0.0
    reg_max: float = 1e10
    reg_factor: float = 10.0
    qp_max_iter: int = 20
    detach_unconverged: bool = False

    @classmethod
    def acmpc(cls) -> MPCSettings:
        """The AC-MPC paper's mpc.pytorch settings: lqr_iter 5, eps 0.1, line search 5 x 0.2."""
        return cls(max_iter=5, step_tol=0.1, ls_decay=0.2, ls_max_iter=5, tol=1e-6, u_tol=1e-3)

    @classmethod
    def tight(cls) -> MPCSettings:
        """Reference accuracy (tests): iterate to the float64 floor."""
        return cls(max_iter=200, tol=1e-10, u_tol=1e-12, ls_max_iter=20)

    def native(self, hover_u: np.ndarray) -> np.ndarray:
        s = np.zeros(16)
        s[:10] = [self.max_iter, self.tol, self.step_tol, self.ls_decay, self.ls_max_iter, self.reg_init,
                  self.reg_max, self.reg_factor, self.qp_max_iter, self.u_tol]
        s[10:14] = hover_u
        return s


@dataclass
class MPCSolution:
    """Output of :class:`DiffMPC` (time-major like the inputs).

    u (N, B, nu) optimal inputs and x (N, B, nx) predicted states (x[0] = x0), both differentiable w.r.t.
    x0, C, c; converged (B,) bool; failed (B,) bool (bad inputs or numerical breakdown: u is then the clamped
    warm start or hover, x its rollout, gradients zero); iters (B,) int32 iLQR iterations; residual (B,)
    absolute projected gradient max |dJ/du| over the inputs not held, at the returned u (cost per input unit;
    inf for failed); step (B,) distance estimate to the optimum in input units (last full Newton step +
    float32 rounding; inf when the last step was damped or none was taken); cost (B,) objective at the
    returned u (nan for failed); active (N, B, nu) bool inputs held at a bound (the active set the gradient
    keeps fixed; the module doc says which).
    """

    u: torch.Tensor
    x: torch.Tensor
    converged: torch.Tensor
    failed: torch.Tensor
    iters: torch.Tensor
    residual: torch.Tensor
    cost: torch.Tensor
    active: torch.Tensor
    step: torch.Tensor


def _np(t: torch.Tensor | None) -> np.ndarray | None:
    """Zero-copy numpy view of a contiguous CPU tensor (the native core writes outputs through it)."""
    return None if t is None else t.detach().numpy()


@dataclass
class _Core:
    """What the C++ core needs about one (model, horizon, settings): cached parameter blocks."""

    model: QuadModel
    horizon: int
    settings: MPCSettings
    exact: bool
    params: np.ndarray = field(init=False)
    sblock: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        native = _native.model_sizes(self.model.kind)
        if native != (self.model.nx, self.model.nu):  # the Python model table and the C++ one must agree
            raise ValueError(f"model {self.model.kind!r}: Python (nx, nu) = ({self.model.nx}, {self.model.nu}), "
                             f"native core {native}")
        self.native = self.model.native_model
        self.params = np.ascontiguousarray(self.model.native_params())
        self.sblock = np.ascontiguousarray(self.settings.native(self.model.hover_u.numpy()))

    def solve(self, x0, C, c, u_init):
        """Tensors already contiguous, same float dtype, CPU. Returns (u, x, conv, failed, iters, res, cost, act,
        step) as tensors."""
        fn = _native.core.solve_f64 if c.dtype == torch.float64 else _native.core.solve_f32
        out = fn(self.native, self.params, self.sblock, _np(x0), _np(C), _np(c), _np(u_init))
        return tuple(map(torch.from_numpy, out))

    def backward(self, x, u, C, c, act, skip, gx, gu):
        """Adjoint LQR at the solution: (dtau (N,B,nt), dx0 (B,nx), flags (B,) uint8 0 ok/1 GN fallback/2 zero)."""
        fn = _native.core.backward_f64 if c.dtype == torch.float64 else _native.core.backward_f32
        out = fn(self.native, self.params, _np(x), _np(u), _np(C), _np(c), _np(act), _np(skip), _np(gx), _np(gu),
                 self.exact)
        return tuple(map(torch.from_numpy, out))


class DiffMPC:
    """Differentiable box-constrained MPC layer.

    ``mpc = DiffMPC(model, horizon=N, settings=MPCSettings(), gradient="exact"|"gn")``;
    ``sol = mpc(x0, C, c, u_init=None)`` with x0 (B, nx), C (N, B, nt) diagonal or (N, B, nt, nt) dense,
    c (N, B, nt), u_init (N, B, nu) warm start (default: hover thrust); float32 or float64. Returns an
    :class:`MPCSolution`; ``sol.u`` and ``sol.x`` are differentiable w.r.t. x0, C and c by implicit
    differentiation of the KKT conditions at the solution with the active set fixed: ``gradient="exact"``
    uses the full Hessian of the Lagrangian (with the dynamics' second-order terms), ``"gn"`` the
    Gauss-Newton one (what mpc.pytorch computes). ``mpc.stats`` counts calls, problems, failed, unconverged
    and gradient fallbacks since construction.
    """

    def __init__(self, model: QuadModel, horizon: int, settings: MPCSettings | None = None,
                 gradient: str = "exact"):
        if gradient not in GRADIENTS:
            raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.model, self.horizon, self.gradient = model, int(horizon), gradient
        self.settings = settings or MPCSettings()
        self._core = _Core(model, self.horizon, self.settings, gradient == "exact")
        self.stats = {"calls": 0, "problems": 0, "failed": 0, "unconverged": 0, "grad_gn_fallback": 0,
                      "grad_zeroed": 0}

    def _check(self, x0, C, c, u_init):
        N, nx, nu = self.horizon, self.model.nx, self.model.nu
        nt = nx + nu
        if x0.dim() != 2 or x0.shape[1] != nx:
            raise ValueError(f"x0 must be (B, {nx}), got {tuple(x0.shape)}")
        B = x0.shape[0]
        if c.shape != (N, B, nt):
            raise ValueError(f"c must be ({N}, {B}, {nt}), got {tuple(c.shape)}")
        if C.shape not in ((N, B, nt), (N, B, nt, nt)):
            raise ValueError(f"C must be ({N}, {B}, {nt}) or ({N}, {B}, {nt}, {nt}), got {tuple(C.shape)}")
        if u_init is not None and u_init.shape != (N, B, nu):
            raise ValueError(f"u_init must be ({N}, {B}, {nu}), got {tuple(u_init.shape)}")

    def __call__(self, x0: torch.Tensor, C: torch.Tensor, c: torch.Tensor,
                 u_init: torch.Tensor | None = None) -> MPCSolution:
        from acmpc.implicit import MPCFunction

        self._check(x0, C, c, u_init)
        device = c.device
        dt = c.dtype if c.dtype in (torch.float32, torch.float64) else torch.float32

        def prep(t):
            return t.detach().to(device="cpu", dtype=dt).contiguous()

        needs_grad = torch.is_grad_enabled() and (x0.requires_grad or C.requires_grad or c.requires_grad)
        if needs_grad:
            u, x, conv, failed, iters, res, cost, act, step = MPCFunction.apply(
                x0.to(device="cpu", dtype=dt), C.to(device="cpu", dtype=dt), c.to(device="cpu", dtype=dt),
                None if u_init is None else prep(u_init), self)
        else:
            u, x, conv, failed, iters, res, cost, act, step = self._core.solve(
                prep(x0), prep(C), prep(c), None if u_init is None else prep(u_init))
        st = self.stats
        st["calls"] += 1
        st["problems"] += int(x0.shape[0])
        nf = int(failed.sum())
        st["failed"] += nf
        st["unconverged"] += int((~conv).sum()) - nf
        if device.type != "cpu":
            u, x = u.to(device), x.to(device)
        return MPCSolution(u=u, x=x, converged=conv, failed=failed, iters=iters, residual=res, cost=cost,
                           active=act, step=step)


__all__ = ["DiffMPC", "MPCSettings", "MPCSolution", "GRADIENTS"]
