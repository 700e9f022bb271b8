"""The MPC's active set (the inputs its implicit gradient holds at a bound) and its float32 residual.

An input within u_tol of a bound that is free at the optimum must not be held there: the held gradient would
miss its whole response. And in float32 the residual must be the projected gradient of the returned tensor.
"""

import json
from pathlib import Path

import pytest
import torch

from acmpc.dynamics import QuadParams, make_model
from acmpc.solver import DiffMPC, MPCSettings

f64 = torch.float64
PPO = MPCSettings(max_iter=5, tol=1e-3, u_tol=1e-2)  # the trainer's defaults (mpc_max_iter, mpc_tol, mpc_u_tol)
CASES = json.loads((Path(__file__).parent / "data" / "diffmpc_reference.json").read_text())["cases"]


@pytest.fixture(scope="module")
def model():
    return make_model("rotor", QuadParams.reference())


def _near_bound_problem(model, u_free: float, N: int = 3):
    """Hover start, small state weights, input weights 100 around hover except rotor 0 at t = 0, whose target is
    u_free N (0 < u_free < u_tol: near its lower bound 0 N, free at the optimum). Returns x0 (1, nx), q, p (N, 1,
    nt)."""
    nx, nu = model.nx, model.nu
    x0 = model.hover_state(1)
    q = torch.full((N, 1, nx + nu), 1e-2, dtype=f64)
    q[:, :, nx:] = 100.0
    u_ref = model.hover_u.expand(N, 1, nu).clone()
    u_ref[0, 0, 0] = u_free
    tau_ref = torch.cat([x0.expand(N, 1, nx), u_ref], -1)
    return x0, q, -q * tau_ref


def _cost_grad(model, x0, q, p, u):
    """(J, dJ/du (N, nu)) of problem 0 at u (N, 1, nu) in float64, by autograd through the torch dynamics."""
    u = u.detach().double().clone().requires_grad_(True)
    x, J = x0.double(), 0.0
    for t in range(u.shape[0]):
        tau = torch.cat([x, u[t]], -1)
        J = J + (0.5 * q[t] * tau * tau + p[t] * tau).sum()
        if t < u.shape[0] - 1:
            x = model.step(x, u[t])
    (g,) = torch.autograd.grad(J, u)
    return float(J.detach()), g[:, 0]


def test_input_near_a_bound_but_free_at_the_optimum_is_released(model):
    """Rotor 0 at t = 0 ends 4e-3 N above its bound (within u_tol = 1e-2) with dJ/du ~ 0: free. Its implicit
    gradient d u_00 / d p_00 is then -1/q (= finite differences of the solution map), not 0 (held)."""
    x0, q, p = _near_bound_problem(model, u_free=4e-3)
    mpc = DiffMPC(model, 3, PPO)
    pp = p.clone().requires_grad_(True)
    sol = mpc(x0, q, pp)
    u00 = float(sol.u[0, 0, 0].detach())
    assert bool(sol.converged.all()) and 0.0 < u00 < PPO.u_tol, u00
    assert not bool(sol.active[0, 0, 0]), "free at the optimum but held at its bound"
    sol.u[0, 0].sum().backward()
    h = 1e-6
    fd = torch.zeros_like(p)
    tight = DiffMPC(model, 3, MPCSettings.tight())
    for t in range(3):
        for i in range(model.nx + model.nu):
            d = torch.zeros_like(p)
            d[t, 0, i] = h
            fd[t, 0, i] = (tight(x0, q, p + d).u[0, 0].sum() - tight(x0, q, p - d).u[0, 0].sum()) / (2 * h)
    assert abs(float(fd[0, 0, model.nx]) + 1.0 / 100.0) < 1e-4  # the free input's own response: -1/q
    rel = float((pp.grad - fd).norm() / fd.norm())
    assert rel < 1e-3, rel


def test_input_at_its_bound_with_an_outward_multiplier_is_held(model):
    """The same problem with a target below the bound (-0.5 N): rotor 0 sits at 0 N, dJ/du > 0 pushes it
    outward: held, and its gradient is 0 (finite differences agree: the bound does not move)."""
    x0, q, p = _near_bound_problem(model, u_free=-0.5)
    pp = p.clone().requires_grad_(True)
    sol = DiffMPC(model, 3, PPO)(x0, q, pp)
    assert float(sol.u[0, 0, 0].detach()) == 0.0 and bool(sol.active[0, 0, 0])
    sol.u[0, 0, 0].backward()
    assert float(pp.grad.abs().max()) == 0.0


@pytest.mark.parametrize("seed,b", [(18, 480), (19, 493)])
def test_converged_gradients_point_the_right_way_at_training_settings(seed, b, model):
    """Two held-out problems at N = 10 (``make_problem``, cost weights up to 1e5) where, at the trainer's solver
    settings in float32, a thrust ends ~6e-3 N above its bound with dJ/du ~ +4 (the iterate's error, not a
    multiplier: the optimum has it free): the implicit gradient d sum(u_0) / dp of the converged solve is within
    cosine 0.999 of the tight float64 solve's (it was 0.58 with that thrust held)."""
    from acmpc.bench import make_problem

    pr = make_problem(10, 1024, seed=seed, model=model, dtype=f64, q_range=1e5)
    x0, q, p = pr["x0"][b : b + 1], pr["q"][:, b : b + 1], pr["p"][:, b : b + 1]
    grads = []
    for s, dt in ((PPO, torch.float32), (MPCSettings.tight(), f64)):
        pp = p.to(dt).clone().requires_grad_(True)
        sol = DiffMPC(model, 10, s)(x0.to(dt), q.to(dt), pp)
        sol.u[0].sum().backward()
        assert bool(sol.converged.all())
        grads.append(pp.grad.double().flatten())
    cos = float(torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0))
    assert cos > 0.999, cos


def test_float32_residual_is_that_of_the_returned_tensor(model):
    """float32 solves: the reported residual equals max |dJ/du| over the non-held inputs of the returned u itself
    (recomputed in float64 from it), the cost is its cost, and x is its rollout."""
    f32 = torch.float32
    case = next(c for c in CASES if c["family"] == "saturating" and c["N"] == 5)
    x0, q, p = (torch.tensor(case[k], dtype=f32) for k in ("x0", "q", "p"))
    sol = DiffMPC(model, 5, MPCSettings(max_iter=50, tol=1e-9, u_tol=1e-9))(x0, q, p)
    assert bool(sol.active.any())  # the saturating family: some inputs held
    for b in range(x0.shape[0]):
        xb, qb, pb = x0[b : b + 1].double(), q[:, b : b + 1].double(), p[:, b : b + 1].double()
        J, gu = _cost_grad(model, xb, qb, pb, sol.u[:, b : b + 1])
        assert abs(float(sol.cost[b]) - J) <= 1e-9 * abs(J)
        free = ~sol.active[:, b]
        res = float(gu[free].abs().max()) if free.any() else 0.0
        assert abs(float(sol.residual[b]) - res) <= 1e-6 * max(1.0, res), (b, float(sol.residual[b]), res)
        x = xb
        for t in range(4):
            x = model.step(x, sol.u[t, b : b + 1].double())
            assert torch.allclose(sol.x[t + 1, b : b + 1].double(), x, rtol=1e-6, atol=1e-6)
