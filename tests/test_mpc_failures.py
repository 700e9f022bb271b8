"""Failure handling of the MPC layer: extreme weights, far x0, NaN/inf inputs, non-convergence, memory."""

import gc
import math
import resource
import warnings

import pytest
import torch

from acmpc.bench import make_problem
from acmpc.dynamics import QuadParams, make_model
from acmpc.solver import DiffMPC, MPCSettings

f64 = torch.float64


@pytest.fixture(scope="module")
def model():
    return make_model("rotor", QuadParams.reference())


def _check_outputs(model, sol):
    assert torch.isfinite(sol.u).all() and torch.isfinite(sol.x).all()
    lo, hi = model.u_lower.to(sol.u), model.u_upper.to(sol.u)
    assert bool(((sol.u >= lo) & (sol.u <= hi)).all())


def _grads(model, N, x0, q, p, settings=None, dtype=f64):
    mpc = DiffMPC(model, N, settings or MPCSettings())
    x0 = x0.to(dtype).clone().requires_grad_(True)
    q = q.to(dtype).clone().requires_grad_(True)
    p = p.to(dtype).clone().requires_grad_(True)
    sol = mpc(x0, q, p)
    (sol.u.sum() + sol.x.sum()).backward()
    return mpc, sol, x0.grad, q.grad, p.grad


@pytest.mark.parametrize("dtype", [torch.float32, f64])
def test_extreme_weights(model, dtype):
    """Weights log-uniform in [1e-3, 1e6] and large linear terms: finite, in bounds, counted."""
    N, B = 10, 64
    g = torch.Generator().manual_seed(0)
    pr = make_problem(N, B, seed=1, dtype=f64)
    q = 10 ** (-3 + 9 * torch.rand(N, B, 17, generator=g, dtype=f64))
    p = (10 ** (-3 + 9 * torch.rand(N, B, 17, generator=g, dtype=f64))) * torch.randn(N, B, 17, generator=g,
                                                                                     dtype=f64)
    mpc, sol, gx, gq, gp = _grads(model, N, pr["x0"], q, p, dtype=dtype)
    _check_outputs(model, sol)
    for t in (gx, gq, gp):
        assert torch.isfinite(t).all()
    assert mpc.stats["problems"] == B
    assert mpc.stats["failed"] == int(sol.failed.sum())
    assert mpc.stats["unconverged"] == int((~sol.converged & ~sol.failed).sum())
    assert float(sol.converged.double().mean()) > 0.5  # most still converge


def test_far_initial_states(model):
    N, B = 5, 8
    pr = make_problem(N, B, seed=2, dtype=f64)
    x0 = pr["x0"].clone()
    x0[:, 0:3] *= 1e4  # 10 km away
    x0[:, 7:10] = 80.0  # m/s
    x0[:, 10:13] = 40.0  # rad/s
    x0[1, 3:7] = torch.tensor([0.0, 1.0, 0.0, 0.0])  # upside down
    _, sol, gx, gq, gp = _grads(model, N, x0, pr["q"], pr["p"])
    _check_outputs(model, sol)
    assert torch.isfinite(gx).all() and torch.isfinite(gq).all() and torch.isfinite(gp).all()
    assert torch.isfinite(sol.residual).all()
    assert bool(sol.active.any())  # far away, the inputs saturate


@pytest.mark.parametrize("where", ["x0", "q", "p", "u_init"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nonfinite_inputs_are_flagged(model, where, bad):
    N, B = 5, 4
    pr = make_problem(N, B, seed=3, dtype=f64)
    x0, q, p = pr["x0"].clone(), pr["q"].clone(), pr["p"].clone()
    u_init = model.hover_u.expand(N, B, 4).clone()
    if where == "x0":
        x0[1, 5] = bad
    else:  # one entry of problem 1 at t = 2
        {"q": q, "p": p, "u_init": u_init}[where][2, 1, 3] = bad
    mpc = DiffMPC(model, N, MPCSettings())
    xs, qs, ps = (t.clone().requires_grad_(True) for t in (x0, q, p))
    sol = mpc(xs, qs, ps, u_init=u_init)
    (sol.u.sum() + sol.x.sum()).backward()
    _check_outputs(model, sol)
    for t in (xs.grad, qs.grad, ps.grad):
        assert torch.isfinite(t).all()
    if where == "u_init":  # a bad warm start is replaced by hover: not a failure
        assert not bool(sol.failed.any()) and bool(sol.converged.all())
        return
    assert sol.failed.tolist() == [False, True, False, False]
    assert not bool(sol.converged[1]) and math.isinf(float(sol.residual[1]))
    assert mpc.stats["failed"] == 1
    # failed problem: hover (the clamped warm start), zero gradients; the others are untouched
    assert torch.allclose(sol.u[:, 1], model.hover_u.expand(N, 4))
    assert float(xs.grad[1].abs().max()) == 0 and float(qs.grad[:, 1].abs().max()) == 0
    assert float(ps.grad[:, 1].abs().max()) == 0
    assert float(ps.grad[:, 0].abs().max()) > 0
    clean = DiffMPC(model, N, MPCSettings())(pr["x0"][[0]], pr["q"][:, [0]], pr["p"][:, [0]])
    assert torch.equal(clean.u[:, 0], sol.u[:, 0])


def test_nonconvergence_is_counted_not_failed(model):
    N, B = 10, 16
    pr = make_problem(N, B, seed=4, dtype=f64, u_ref_std=6.0)
    mpc = DiffMPC(model, N, MPCSettings(max_iter=1, tol=1e-10))
    sol = mpc(pr["x0"], pr["q"], pr["p"])
    _check_outputs(model, sol)
    assert not bool(sol.failed.any())
    assert mpc.stats["unconverged"] == int((~sol.converged).sum()) > 0
    assert bool((sol.iters <= 1).all())
    # detach_unconverged: their gradients are zero
    mpc = DiffMPC(model, N, MPCSettings(max_iter=1, tol=1e-10, detach_unconverged=True))
    p = pr["p"].clone().requires_grad_(True)
    sol = mpc(pr["x0"], pr["q"], p)
    sol.u.sum().backward()
    assert float(p.grad[:, ~sol.converged].abs().max()) == 0.0


def _n_tensors():
    with warnings.catch_warnings():  # isinstance on some deprecated torch module objects warns
        warnings.simplefilter("ignore")
        return sum(1 for o in gc.get_objects() if isinstance(o, torch.Tensor))


def test_memory_flat_over_many_calls(model):
    """10^4 forward+backward calls (B = 4, N = 2): resident memory and live tensors do not grow."""
    mpc = DiffMPC(model, 2, MPCSettings.acmpc())
    pr = make_problem(2, 4, seed=5)
    q = pr["q"].clone().requires_grad_(True)

    def call():
        sol = mpc(pr["x0"], q, pr["p"])
        sol.u[0].sum().backward()
        q.grad = None

    for _ in range(500):
        call()
    gc.collect()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB (high-water mark: growth shows)
    n0 = _n_tensors()
    for _ in range(10_000):
        call()
    gc.collect()
    growth_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    n1 = _n_tensors()
    assert growth_mb < 5.0, growth_mb
    assert n1 <= n0 + 2
