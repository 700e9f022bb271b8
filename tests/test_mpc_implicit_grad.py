"""Implicit gradients of the MPC layer: reference exact/Gauss-Newton gradients, gradcheck (with and without
active bounds), states, x0, dense C."""

import json
from pathlib import Path

import pytest
import torch

from acmpc.bench import make_problem
from acmpc.dynamics import QuadParams, make_model
from acmpc.solver import DiffMPC, MPCSettings
from quadrace.drone import DroneParams

f64 = torch.float64
CASES = json.loads((Path(__file__).parent / "data" / "diffmpc_reference.json").read_text())["cases"]
IDS = [f"{c['family']}-N{c['N']}" for c in CASES]


@pytest.fixture(scope="module")
def ref_model():
    return make_model("rotor", QuadParams.reference())


def _rel(a, b):
    return float((a - b).norm() / b.norm())


def _grads(model, case, gradient, dtype=f64):
    mpc = DiffMPC(model, case["N"], MPCSettings.tight(), gradient=gradient)
    q = torch.tensor(case["q"], dtype=dtype, requires_grad=True)
    p = torch.tensor(case["p"], dtype=dtype, requires_grad=True)
    sol = mpc(torch.tensor(case["x0"], dtype=dtype), q, p)
    sol.u[0].sum().backward()
    return q.grad, p.grad, mpc


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_reference_gradients(case, ref_model):
    gq, gp, mpc = _grads(ref_model, case, "exact")
    assert _rel(gq, torch.tensor(case["grad_q_exact"])) < 1e-4
    assert _rel(gp, torch.tensor(case["grad_p_exact"])) < 1e-4
    assert mpc.stats["grad_gn_fallback"] == 0
    gq, gp, _ = _grads(ref_model, case, "gn")
    assert _rel(gq, torch.tensor(case["grad_q_gn"])) < 1e-4
    assert _rel(gp, torch.tensor(case["grad_p_gn"])) < 1e-4
    if case["N"] == 10:  # exact and GN differ measurably at the longer horizon (the point of "exact")
        assert _rel(torch.tensor(case["grad_p_gn"]), torch.tensor(case["grad_p_exact"])) > 1e-3


@pytest.mark.parametrize("case", [CASES[1], CASES[5]], ids=[IDS[1], IDS[5]])
def test_reference_gradients_float32(case, ref_model):
    """float32 tensors (float64 inside): within 1e-3 relative of the exact gradients (measured ~1e-5)."""
    gq, gp, _ = _grads(ref_model, case, "exact", torch.float32)
    assert gq.dtype == torch.float32
    assert _rel(gq.double(), torch.tensor(case["grad_q_exact"])) < 1e-3
    assert _rel(gp.double(), torch.tensor(case["grad_p_exact"])) < 1e-3


def _tiny(model, N, B, seed, u_ref_std):
    pr = make_problem(N, B, seed=seed, dtype=f64, model=model, u_ref_std=u_ref_std, q_range=50.0)
    return pr["x0"], pr["q"], pr["p"]


@pytest.mark.parametrize("kind,u_ref_std", [("rotor", 0.3), ("rotor", 8.0), ("ctbr", 0.3), ("ctbr", 8.0),
                                            ("ctbr_loop", 0.3), ("ctbr_loop", 8.0), ("ctbr_lag", 0.3),
                                            ("ctbr_lag", 8.0)])
def test_gradcheck(kind, u_ref_std):
    """Finite differences of the solution map (u and x, w.r.t. x0, q, p) = the exact implicit gradient."""
    model = make_model(kind, QuadParams.reference() if kind == "rotor" else DroneParams())
    N, B = 3, 2
    # seed 11 draws a ctbr_lag problem whose thrust bound is active even at u_ref_std 0.3 (its T state starts
    # off hover): seed 12 keeps the "no active bound" case for it
    x0, q, p = _tiny(model, N, B, seed=12 if kind == "ctbr_lag" else 11, u_ref_std=u_ref_std)
    mpc = DiffMPC(model, N, MPCSettings.tight(), gradient="exact")
    sol = mpc(x0, q, p)
    n_act = int(sol.active.sum())
    if u_ref_std > 1:
        assert n_act >= 2  # the saturating family really has active bounds
    else:
        assert n_act == 0
    w = torch.randn(N, B, model.nx + model.nu, dtype=f64, generator=torch.Generator().manual_seed(0))

    def f(x0_, q_, p_):
        s = mpc(x0_, q_, p_)
        return torch.cat([s.u, s.x], -1) * w  # all outputs, weighted so that none is trivial

    inputs = tuple(t.clone().requires_grad_(True) for t in (x0, q, p))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gn_differs_from_finite_differences():
    """The Gauss-Newton option is an approximation: gradcheck would fail where curvature matters."""
    model = make_model("rotor", QuadParams.reference())
    N = 10
    pr = make_problem(N, 2, seed=12, dtype=f64)
    outs = {}
    for grad in ("exact", "gn"):
        p = pr["p"].clone().requires_grad_(True)
        sol = DiffMPC(model, N, MPCSettings.tight(), gradient=grad)(pr["x0"], pr["q"], p)
        sol.u[0].sum().backward()
        outs[grad] = p.grad
    d = torch.randn(pr["p"].shape, dtype=f64, generator=torch.Generator().manual_seed(1))
    h = 1e-5
    mpc = DiffMPC(model, N, MPCSettings.tight())
    fd = (mpc(pr["x0"], pr["q"], pr["p"] + h * d).u[0].sum() - mpc(pr["x0"], pr["q"], pr["p"] - h * d).u[0].sum())
    fd = float(fd) / (2 * h)
    err_exact = abs(float((outs["exact"] * d).sum()) - fd) / abs(fd)
    err_gn = abs(float((outs["gn"] * d).sum()) - fd) / abs(fd)
    assert err_exact < 1e-5 and err_gn > 10 * err_exact


def test_dense_C_gradient_matches_diagonal():
    model = make_model("rotor", QuadParams.reference())
    N, B = 4, 3
    pr = make_problem(N, B, seed=13, dtype=f64)
    q = pr["q"].clone().requires_grad_(True)
    sol = DiffMPC(model, N, MPCSettings.tight())(pr["x0"], q, pr["p"])
    (sol.u.sum() + sol.x[-1].sum()).backward()
    C = torch.diag_embed(pr["q"]).requires_grad_(True)
    sol2 = DiffMPC(model, N, MPCSettings.tight())(pr["x0"], C, pr["p"])
    (sol2.u.sum() + sol2.x[-1].sum()).backward()
    assert torch.allclose(torch.diagonal(C.grad, dim1=-2, dim2=-1), q.grad, atol=1e-10)
    assert torch.allclose(C.grad, C.grad.transpose(-1, -2))


def test_no_grad_path_and_grad_path_agree():
    model = make_model("rotor", QuadParams.reference())
    pr = make_problem(5, 4, seed=14, dtype=f64)
    mpc = DiffMPC(model, 5, MPCSettings.tight())
    with torch.no_grad():
        a = mpc(pr["x0"], pr["q"], pr["p"])
    b = mpc(pr["x0"], pr["q"].requires_grad_(True), pr["p"])
    assert torch.equal(a.u, b.u.detach()) and b.u.requires_grad and not a.u.requires_grad


def test_second_derivatives_are_refused_not_wrong():
    """The adjoint solve is not differentiated itself: create_graph=True must raise (it gave 28 % off FD)."""
    model = make_model("rotor", QuadParams.reference())
    pr = make_problem(3, 2, seed=15, dtype=f64)
    p = pr["p"].clone().requires_grad_(True)
    sol = DiffMPC(model, 3, MPCSettings.tight())(pr["x0"], pr["q"], p)
    (g,) = torch.autograd.grad(sol.u[0].sum(), p, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable|does not require grad|twice"):
        torch.autograd.grad(g.sum(), p)
