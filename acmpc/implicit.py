"""Implicit-differentiation backward of the MPC layer (an ``autograd.Function``; never unrolled).

At the solution tau* = (x*, u*) with costates lam (lam_{N-1} = (C tau + c)_x, lam_t = (C tau + c)_x +
A_t' lam_{t+1}) and the active set fixed (``MPCSolution.active``: inputs held at a bound by their multiplier's sign,
:mod:`acmpc.solver`), the KKT
conditions are differentiated (Amos et al. 2018). For a loss L with incoming gradients (dL/dx, dL/du) =: g,
one LQR with the same dynamics Jacobians F_t = [A_t B_t], zero initial state, linear term g and stage
Hessians

    H_t = C_t + sum_i lam_{t+1,i} d2 f_i/d tau_t^2      ("exact", the Hessian of the Lagrangian)
    H_t = C_t                                           ("gn", Gauss-Newton, what mpc.pytorch uses)

(active inputs held at zero) gives its trajectory d_tau and value gradient v_0 at t = 0, and then

    dL/dc_t = d_tau_t,   dL/dC_t = d_tau_t tau_t'  (symmetrized; diagonal C: d_tau_t * tau_t),
    dL/dx0  = v_0.

The second-order dynamics term of an RK4 step is summed over its four stages with second-order adjoints
(csrc/diffmpc.cpp, ``step_hess``). If the exact Hessian is not positive definite on the free inputs (e.g. an
unconverged iterate), that problem falls back to Gauss-Newton (counted in ``mpc.stats['grad_gn_fallback']``);
failed problems (and unconverged ones with ``detach_unconverged``) get zero gradients.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable


class MPCFunction(torch.autograd.Function):
    """apply(x0, C, c, u_init, mpc) -> (u, x, converged, failed, iters, residual, cost, active, step)."""

    @staticmethod
    def forward(ctx, x0, C, c, u_init, mpc):
        core = mpc._core
        x0d, Cd, cd = x0.detach().contiguous(), C.detach().contiguous(), c.detach().contiguous()
        u, x, conv, failed, iters, res, cost, act, step = core.solve(x0d, Cd, cd, u_init)
        skip = failed | ~conv if mpc.settings.detach_unconverged else failed
        ctx.save_for_backward(Cd, cd, u, x, act, skip)
        ctx.mpc = mpc
        ctx.mark_non_differentiable(conv, failed, iters, res, cost, act, step)
        return u, x, conv, failed, iters, res, cost, act, step

    @staticmethod
    @once_differentiable  # the adjoint solve is not itself differentiated: create_graph=True raises, not lies
    def backward(ctx, gu, gx, *_):
        Cd, cd, u, x, act, skip = ctx.saved_tensors
        mpc = ctx.mpc
        gu = None if gu is None else gu.to(cd.dtype).contiguous()
        gx = None if gx is None else gx.to(cd.dtype).contiguous()
        dtau, dx0, flags = mpc._core.backward(x, u, Cd, cd, act, skip, gx, gu)
        counts = flags.bincount(minlength=3).tolist()  # one pass: 0 ok, 1 GN fallback, 2 zeroed
        mpc.stats["grad_gn_fallback"] += counts[1]
        mpc.stats["grad_zeroed"] += counts[2]
        dC = dc = dx0_out = None
        if ctx.needs_input_grad[1]:
            tau = torch.cat([x, u], -1)
            if Cd.dim() == 3:
                dC = dtau * tau
            else:
                outer = dtau.unsqueeze(-1) * tau.unsqueeze(-2)
                dC = 0.5 * (outer + outer.transpose(-1, -2))
        if ctx.needs_input_grad[2]:
            dc = dtau
        if ctx.needs_input_grad[0]:
            dx0_out = dx0
        return dx0_out, dC, dc, None, None
