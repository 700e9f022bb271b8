"""Forward of the MPC layer: reference optimum, flags, warm start, dense/diagonal cost, batching, ctbr."""

import json
from pathlib import Path

import pytest
import torch

from acmpc.bench import make_problem
from acmpc.dynamics import QuadParams, make_model
from acmpc.solver import DiffMPC, MPCSettings
from quadrace.drone import DroneParams

f64 = torch.float64
REF = json.loads((Path(__file__).parent / "data" / "diffmpc_reference.json").read_text())
CASES = REF["cases"]
IDS = [f"{c['family']}-N{c['N']}" for c in CASES]


def _t(v, dtype=f64):
    return torch.tensor(v, dtype=dtype)


@pytest.fixture(scope="module")
def ref_model():
    return make_model("rotor", QuadParams.reference(), dt=0.02, integrator="rk4")


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_reference_optimum_float64(case, ref_model):
    mpc = DiffMPC(ref_model, case["N"], MPCSettings.tight())
    sol = mpc(_t(case["x0"]), _t(case["q"]), _t(case["p"]))
    ok = torch.tensor(case["exact_ok"])
    assert ok.any()
    err = (sol.u - _t(case["u_exact"])).abs().amax(dim=(0, 2))
    assert float(err[ok].max()) < 1e-5, err
    assert bool(sol.converged.all()) and not bool(sol.failed.any())
    tight = MPCSettings.tight()  # converged = stationary or a last Newton step below u_tol (absolute units)
    assert bool(((sol.residual <= tight.tol) | (sol.step <= tight.u_tol)).all())
    assert torch.equal(sol.active, torch.tensor(case["active_mask"]))
    # the predicted states are the rollout of u
    x = sol.x[0]
    for t in range(case["N"] - 1):
        x = ref_model.step(x, sol.u[t])
        assert torch.allclose(sol.x[t + 1], x, atol=1e-12)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_reference_optimum_float32(case, ref_model):
    """float32 in/out (float64 inside): u within 2e-4 N of the exact optimum (measured ~1e-5)."""
    mpc = DiffMPC(ref_model, case["N"], MPCSettings(max_iter=100, tol=1e-6))
    f32 = torch.float32
    sol = mpc(_t(case["x0"], f32), _t(case["q"], f32), _t(case["p"], f32))
    assert sol.u.dtype == f32 and sol.x.dtype == f32
    err = (sol.u.double() - _t(case["u_exact"])).abs().max()
    assert float(err) < 2e-4
    assert bool(sol.converged.all())


def test_dense_cost_equals_diagonal(ref_model):
    pr = make_problem(5, 6, seed=3, dtype=f64)
    mpc = DiffMPC(ref_model, 5, MPCSettings.tight())
    a = mpc(pr["x0"], pr["q"], pr["p"])
    Cd = torch.diag_embed(pr["q"])
    # an antisymmetric part does not change the cost 0.5 tau'C tau
    skew = torch.randn(Cd.shape, dtype=f64, generator=torch.Generator().manual_seed(0))
    b = mpc(pr["x0"], Cd + (skew - skew.transpose(-1, -2)), pr["p"])
    assert torch.allclose(a.u, b.u, atol=1e-9) and torch.allclose(a.x, b.x, atol=1e-9)


def test_dense_coupled_cost_is_optimal(ref_model):
    """A dense PD C with x-u coupling: the returned u satisfies first-order optimality (autograd check)."""
    N, B = 4, 3
    pr = make_problem(N, B, seed=4, dtype=f64)
    g = torch.Generator().manual_seed(1)
    L = 0.3 * torch.randn(N, B, 17, 17, dtype=f64, generator=g)
    C = torch.diag_embed(pr["q"]) + L @ L.transpose(-1, -2)
    sol = DiffMPC(ref_model, N, MPCSettings.tight())(pr["x0"], C, pr["p"])
    assert bool(sol.converged.all())
    u = sol.u.clone().requires_grad_(True)
    x, J = pr["x0"], 0.0
    for t in range(N):
        tau = torch.cat([x, u[t]], -1)
        J = J + (0.5 * tau.unsqueeze(-2) @ C[t] @ tau.unsqueeze(-1)).sum() + (pr["p"][t] * tau).sum()
        if t < N - 1:
            x = ref_model.step(x, u[t])
    (gu,) = torch.autograd.grad(J, u)
    lo, hi = ref_model.u_lower, ref_model.u_upper
    gp = torch.where(((u <= lo) & (gu > 0)) | ((u >= hi) & (gu < 0)), 0.0, gu)
    assert float(gp.abs().max()) < 1e-7


def test_batch_is_independent(ref_model):
    """Each problem's answer does not depend on the others in the batch."""
    pr = make_problem(5, 4, seed=5, dtype=f64)
    mpc = DiffMPC(ref_model, 5, MPCSettings.tight())
    full = mpc(pr["x0"], pr["q"], pr["p"])
    for b in (0, 3):
        one = mpc(pr["x0"][b:b + 1], pr["q"][:, b:b + 1], pr["p"][:, b:b + 1])
        assert torch.equal(one.u[:, 0], full.u[:, b]) and int(one.iters[0]) == int(full.iters[b])


def test_warm_start_reduces_iterations(ref_model):
    """Rollout use: re-solving from the previous solution (a nearby problem) needs fewer iterations."""
    N, B = 10, 16
    pr = make_problem(N, B, seed=6, dtype=f64)
    mpc = DiffMPC(ref_model, N, MPCSettings(max_iter=100, tol=1e-10))
    cold = mpc(pr["x0"], pr["q"], pr["p"])
    x1 = cold.x[1]  # the next state, then the previous solution shifted by one step
    q1 = torch.cat([pr["q"][1:], pr["q"][-1:]])
    p1 = torch.cat([pr["p"][1:], pr["p"][-1:]])
    warm_u = torch.cat([cold.u[1:], cold.u[-1:]])
    cold1 = mpc(x1, q1, p1)
    warm1 = mpc(x1, q1, p1, u_init=warm_u)
    assert bool(cold1.converged.all() and warm1.converged.all())
    assert float(warm1.iters.double().mean()) < float(cold1.iters.double().mean())
    assert torch.allclose(warm1.u, cold1.u, atol=1e-6)
    # warm start at the optimum: converged with zero iterations
    again = mpc(pr["x0"], pr["q"], pr["p"], u_init=cold.u)
    assert int(again.iters.max()) <= 1


def test_converged_flag_is_honest(ref_model):
    """With too few iterations the flag is False and the residual says why; it agrees with the distance."""
    N = 10
    pr = make_problem(N, 32, seed=7, dtype=f64, u_ref_std=6.0)
    exact = DiffMPC(ref_model, N, MPCSettings.tight())(pr["x0"], pr["q"], pr["p"])
    short = DiffMPC(ref_model, N, MPCSettings(max_iter=1, tol=1e-8))(pr["x0"], pr["q"], pr["p"])
    far = (short.u - exact.u).abs().amax(dim=(0, 2)) > 1e-4
    assert bool(far.any())
    assert not bool(short.converged[far].any())
    assert bool((short.residual[~short.converged] > 1e-8).all())
    assert not bool(short.failed.any())


@pytest.mark.parametrize("kind", ["ctbr", "ctbr_loop", "ctbr_lag"])
def test_ctbr_model_tracks_and_respects_bounds(kind):
    m = make_model(kind, DroneParams())
    N, B = 10, 8
    pr = make_problem(N, B, seed=8, dtype=f64, model=m, u_ref_std=3.0)
    sol = DiffMPC(m, N, MPCSettings.tight())(pr["x0"], pr["q"], pr["p"])
    assert bool(sol.converged.all())
    assert bool(((sol.u >= m.u_lower) & (sol.u <= m.u_upper)).all())
    assert bool(sol.active.any())  # some rates/thrust saturate in this family


def test_settings_acmpc_fast_and_close(ref_model):
    """The paper's settings (5 iterations, eps 0.1) stop early; the answer stays close at N = 2."""
    pr = make_problem(2, 64, seed=9, dtype=torch.float32)
    fast = DiffMPC(ref_model, 2, MPCSettings.acmpc())(pr["x0"], pr["q"], pr["p"])
    exact = DiffMPC(ref_model, 2, MPCSettings.tight())(pr["x0"].double(), pr["q"].double(), pr["p"].double())
    assert int(fast.iters.max()) <= 5
    assert float((fast.u.double() - exact.u).abs().max()) < 1e-2


def test_bad_shapes_raise(ref_model):
    mpc = DiffMPC(ref_model, 3)
    pr = make_problem(3, 2, dtype=f64)
    with pytest.raises(ValueError, match="c must be"):
        mpc(pr["x0"], pr["q"], pr["p"][:2])
    with pytest.raises(ValueError, match="x0 must be"):
        mpc(pr["x0"][:, :10], pr["q"], pr["p"])
    with pytest.raises(ValueError, match="gradient"):
        DiffMPC(ref_model, 3, gradient="unrolled")


def test_converged_means_close_at_training_settings():
    """Held-out problems (cost weights up to the cost map's q_max), float32, the trainer's settings: every solve
    flagged converged is within u_tol of the tight float64 optimum and its gradient points the same way."""
    from acmpc.bench import accuracy_check

    for model in ("rotor", "ctbr", "ctbr_loop"):  # the policy's models (ctbr_lag is the tracking MPC's only)
        for r in accuracy_check(model, horizons=(2, 5), batch=96, seed=3):
            assert r["ref_converged_frac"] == 1.0
            assert r["converged_frac"] > 0.9, r
            assert r["max_err_converged"] <= r["u_tol"], r
            assert r["min_grad_cos_converged"] > 0.99, r


def test_float32_flag_describes_the_returned_tensor(ref_model):
    """A u_tol below float32 resolution cannot be met by a float32 answer: the flag says so, float64 meets it."""
    N = 5
    pr = make_problem(N, 16, seed=11, dtype=f64)
    s = MPCSettings(max_iter=50, tol=0.0, u_tol=1e-9)
    d = DiffMPC(ref_model, N, s)(pr["x0"], pr["q"], pr["p"])
    f = DiffMPC(ref_model, N, s)(pr["x0"].float(), pr["q"].float(), pr["p"].float())
    assert bool(d.converged.all()) and bool((d.step <= 1e-9).all())
    rounding = (f.u.double() - f.u.float().double()).abs()  # 0: the float32 values themselves
    assert float(rounding.max()) == 0.0
    assert bool((f.converged == (f.step <= 1e-9)).all())
    assert not bool(f.converged.any())  # thrusts ~5 N: float32 spacing ~5e-7 N >> 1e-9 N
    assert bool((f.step > 1e-8).all())


@pytest.mark.parametrize("live", [True, False])
def test_bench_mpc_ratio_is_live_when_mpc_pytorch_is_installed_and_labelled_otherwise(live):
    """`quadrace bench mpc`: with mpc.pytorch installed the reference is timed on the same problems in the same
    run; without it (or --recorded) the recorded table is used and named as such, never passed off as live."""
    from acmpc.bench import REFERENCE_SOURCE, bench_model, bench_one, mpc_pytorch

    row = bench_one(bench_model("rotor"), 2, 1, MPCSettings.acmpc(), budget_s=0.0, n_problems=1, live=live)
    assert row["fwd_ms"] > 0 and row["fwd_bwd_ms"] > 0
    if live and mpc_pytorch() is not None:
        assert row["ref_source"] == "mpc.pytorch live" and row["ref_fwd_ms"] > 0
        assert row["speedup_fwd"] == pytest.approx(row["ref_fwd_ms"] / row["fwd_ms"])
    else:
        assert row["ref_source"] == REFERENCE_SOURCE and row["ref_fwd_ms"] == 12.3
