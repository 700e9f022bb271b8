"""MPC dynamics: analytic Jacobians (torch and C++) vs autograd and finite differences, second-order terms,
parameters from the drone config."""


import numpy as np
import pytest
import torch

from acmpc import _native
from acmpc.dynamics import QuadParams, make_model
from quadrace import ConfigError
from quadrace.drone import DroneParams

f64 = torch.float64


def _state(model, B, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, model.nx, generator=g, dtype=f64)
    x[:, 3:7] = x[:, 3:7] / x[:, 3:7].norm(dim=-1, keepdim=True)
    u = model.hover_u + 0.5 * torch.randn(B, model.nu, generator=g, dtype=f64)
    return x, u


MODELS = [("rotor", "rk4"), ("rotor", "euler"), ("ctbr", "rk4"), ("ctbr", "euler"), ("ctbr_loop", "rk4"),
          ("ctbr_loop", "euler"), ("ctbr_lag", "rk4"), ("ctbr_lag", "euler")]


@pytest.mark.parametrize("kind,integ", MODELS)
def test_jacobians_match_autograd_and_fd(kind, integ):
    m = make_model(kind, DroneParams(), integrator=integ)
    x, u = _state(m, 5, 0)
    A, Bm = m.jacobians(x, u)
    f1 = lambda xx, uu: m.step(xx, uu)  # noqa: E731
    Aj = torch.func.vmap(torch.func.jacrev(f1, argnums=0))(x, u)
    Bj = torch.func.vmap(torch.func.jacrev(f1, argnums=1))(x, u)
    assert torch.allclose(A, Aj, atol=1e-12) and torch.allclose(Bm, Bj, atol=1e-12)
    # central finite differences, independent of autograd
    h = 1e-6
    for j in range(m.nx):
        e = torch.zeros(m.nx, dtype=f64)
        e[j] = h
        fd = (m.step(x + e, u) - m.step(x - e, u)) / (2 * h)
        assert torch.allclose(A[..., j], fd, atol=1e-7), j
    for j in range(m.nu):
        e = torch.zeros(m.nu, dtype=f64)
        e[j] = h
        fd = (m.step(x, u + e) - m.step(x, u - e)) / (2 * h)
        assert torch.allclose(Bm[..., j], fd, atol=1e-7), j


@pytest.mark.parametrize("kind,integ", MODELS)
def test_native_step_jacobian_and_hessian(kind, integ):
    """The C++ core agrees with the torch model (step, [A B]) and with autograd's Hessian of lam' f."""
    m = make_model(kind, QuadParams.reference() if kind == "rotor" else DroneParams(), integrator=integ)
    B, nt = 4, m.nx + m.nu
    x, u = _state(m, B, 1)
    lam = torch.randn(B, m.nx, dtype=f64, generator=torch.Generator().manual_seed(2))
    p = np.ascontiguousarray(m.native_params())
    xn, F, H = map(torch.from_numpy, _native.core.dynamics(m.native_model, p, x.numpy(), u.numpy(), lam.numpy()))
    assert xn.shape == (B, m.nx) and F.shape == (B, m.nx, nt) and H.shape == (B, nt, nt)
    A, Bm = m.jacobians(x, u)
    assert torch.allclose(xn, m.step(x, u), atol=1e-13)
    assert torch.allclose(F, torch.cat([A, Bm], -1), atol=1e-11)

    def phi(z, lam1):
        return (lam1 * m.step(z[: m.nx], z[m.nx:])).sum()

    Hj = torch.func.vmap(torch.func.hessian(phi))(torch.cat([x, u], -1), lam)
    assert torch.allclose(H, Hj, atol=1e-10), (H - Hj).abs().max()
    assert H.abs().max() > 1e-3  # the dynamics do have curvature


def test_hover_is_an_equilibrium_and_params_flow_from_drone():
    d = DroneParams()
    for kind in ("rotor", "ctbr", "ctbr_loop", "ctbr_lag"):
        m = make_model(kind, d)
        x = m.hover_state(2)
        u = m.hover_u.expand(2, -1)
        assert torch.allclose(m.step(x, u), x, atol=1e-12)
        assert bool((m.u_lower <= m.hover_u).all() and (m.hover_u <= m.u_upper).all())
    # changing the world's mass changes the MPC model
    heavy = make_model("rotor", d.replace(mass=1.2))
    assert torch.allclose(heavy.hover_u.sum(), torch.tensor(1.2 * d.gravity, dtype=f64))
    ctbr = make_model("ctbr", d)
    assert ctbr.u_upper.tolist() == [34.0, 10.0, 10.0, 4.0] and ctbr.u_lower.tolist() == [0.0, -10.0, -10.0, -4.0]
    rotor = make_model("rotor", d)
    assert rotor.u_upper.tolist() == [8.5] * 4 and rotor.nx == 13 and ctbr.nx == 10
    # the 4s drone's allocation is the world's
    assert np.allclose(QuadParams.from_drone(d).allocation, d.allocation)


def test_ctbr_loop_is_the_worlds_rate_loop():
    """``ctbr_loop``'s omega' = K (omega_cmd - omega) is the world's P rate loop (gyroscopic feed-forward included):
    the same command from the same state gives the same angular acceleration as ``RateController`` + the rigid
    body, while no rotor saturates; its gains and bounds come from the drone."""
    from quadrace.rate_controller import RateController

    d = DroneParams()
    m = make_model("ctbr_loop", d)
    assert m.params.rate_gain == tuple(d.rate_gain) and m.nx == 13
    assert m.u_upper.tolist() == [4 * d.thrust_max, *d.rate_limits]
    w = np.array([[1.0, -2.0, 0.5]])
    cmd = np.array([[12.0, 3.0, 1.0, -0.5]])  # c (m/s^2), omega_cmd (rad/s)
    ctl = RateController(d, 1)
    f = ctl.rotor_thrusts(cmd[:, 0], cmd[:, 1:], w)
    wrench = f @ d.allocation.T  # [T, tau]
    J = np.asarray(d.inertia)
    wdot_world = (wrench[:, 1:] - np.cross(w, J * w)) / J
    x = m.hover_state(1)
    x[0, 10:13] = torch.as_tensor(w[0])
    u = torch.tensor([[cmd[0, 0] * d.mass, *cmd[0, 1:]]], dtype=f64)
    wdot_model = m.f_cont(x, u)[0, 10:13].numpy()
    assert np.allclose(wrench[0, 0], cmd[0, 0] * d.mass) and np.all(f > d.thrust_min) and np.all(f < d.thrust_max)
    assert np.allclose(wdot_model, wdot_world[0], rtol=1e-9, atol=1e-9), (wdot_model, wdot_world)


def test_reference_params_rotor_order():
    """Reference problem: rotor 0 front-right (+d,-d) spin -1, 2 rear-right spin +1, yaw 0.01."""
    A = QuadParams.reference().allocation
    d = 0.15 / np.sqrt(2)
    assert np.allclose(A[1], [-d, d, -d, d]) and np.allclose(A[2], [-d, d, d, -d])
    assert np.allclose(A[3], 0.01 * np.array([-1, -1, 1, 1]))
    # pure roll torque from differential thrust: left rotors (1, 3) up -> positive roll acceleration
    m = make_model("rotor", QuadParams.reference())
    u = m.hover_u.clone()
    u[[1, 3]] += 0.1
    assert m.f_cont(m.hover_state(1), u[None])[0, 10] > 0


def test_unknown_model_and_integrator():
    with pytest.raises(ConfigError, match="unknown MPC model"):
        make_model("bicycle")
    with pytest.raises(ConfigError, match="unknown integrator"):
        make_model("rotor", integrator="rk45")


def test_native_model_table_agrees_and_bad_arrays_raise():
    """The bindings are typed: unknown models, wrong dtypes, shapes and read-only outputs raise instead of
    reading or writing memory they should not."""
    from acmpc.dynamics import MODELS, QuadParams, make_model

    for kind in MODELS:
        m = make_model(kind, QuadParams.reference())
        assert _native.model_sizes(kind) == (m.nx, m.nu)
    with pytest.raises(ValueError, match="no model 'bicycle'"):
        _native.model_enum("bicycle")
    m = make_model("rotor", QuadParams.reference())
    p = np.ascontiguousarray(m.native_params())
    B = 2
    x, u = np.zeros((B, m.nx)), np.full((B, m.nu), 1.8)
    x[:, 3] = 1.0
    dyn = _native.core.dynamics
    with pytest.raises(TypeError):  # an int where the enum is needed
        dyn(0, p, x, u, None)
    with pytest.raises(TypeError):  # float32 where float64 is needed: no silent copy
        dyn(m.native_model, p, x.astype(np.float32), u, None)
    with pytest.raises(TypeError):  # a strided view is not C-contiguous: refused, not copied
        dyn(m.native_model, p, np.zeros((m.nx, B)).T, u, None)
    with pytest.raises(ValueError, match=r"u: shape \(2, 3\) where \(2, 4\) is needed"):
        dyn(m.native_model, p, x, u[:, :3].copy(), None)
    with pytest.raises(ValueError, match="params: shape"):
        dyn(m.native_model, p[:16].copy(), x, u, None)
    with pytest.raises(ValueError, match="lam: shape"):
        dyn(m.native_model, p, x, u, np.zeros((B + 1, m.nx)))
    f32 = np.float32
    nt = m.nx + m.nu
    with pytest.raises(ValueError, match=r"C: shape \(2, 2, 17, 3\)"):  # neither diagonal nor dense
        _native.core.solve_f32(m.native_model, p, np.zeros(16), x.astype(f32), np.ones((2, B, nt, 3), f32),
                               np.zeros((2, B, nt), f32), None)
    with pytest.raises(ValueError, match="x0: shape"):
        _native.core.solve_f32(m.native_model, p, np.zeros(16), x[:1].astype(f32), np.ones((2, B, nt), f32),
                               np.zeros((2, B, nt), f32), None)
    xn, F, H = dyn(m.native_model, p, x, u, None)  # the same call, well formed, runs
    assert np.isfinite(xn).all() and np.isfinite(F).all() and H is None


def test_ctbr_lag_predicts_the_worlds_response_to_a_command_step():
    """``ctbr_lag`` (rate loop + motor lag) from hover, one command held for 0.16 s, against the nominal world
    (rate loop at 400 Hz, rotor-speed lag, thrust = k Omega^2): its body rates and velocity stay much closer to
    the world's than ``ctbr_loop``'s (rotors instant), and its parameters come from the drone."""
    from quadrace.sim import Simulator
    from quadrace.track import load_track

    d = DroneParams()
    sim = Simulator(d, load_track("hover"), 1, "nominal")
    sim.set_state(np.arange(1), np.array([[0.0, 0.0, 5.0]]), np.array([[1.0, 0, 0, 0]]))
    a = np.array([[16.0, 4.0, -3.0, 1.5]])  # c (m/s^2), omega_cmd (rad/s)
    u = torch.tensor([[a[0, 0] * d.mass, *a[0, 1:]]], dtype=f64)
    models = {k: make_model(k, d, dt=sim.control_dt) for k in ("ctbr_loop", "ctbr_lag")}
    assert models["ctbr_lag"].params.motor_tau == d.motor_tau and models["ctbr_lag"].nx == 17
    xs = {k: m.hover_state(1) for k, m in models.items()}
    err = {k: 0.0 for k in models}
    for _ in range(8):
        sim.step(a)
        s = sim.state()
        for k, m in models.items():
            xs[k] = m.step(xs[k], u)
            err[k] = max(err[k], float(np.abs(xs[k][0, 10:13].numpy() - s.omega[0]).max()),
                         float(np.abs(xs[k][0, 7:10].numpy() - s.v[0]).max()))
    assert err["ctbr_lag"] < 0.25 * err["ctbr_loop"], err
    assert err["ctbr_lag"] < 0.2, err  # rad/s and m/s after a 4 rad/s, 16 m/s^2 step
