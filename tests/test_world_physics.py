"""Physics of the simulator: hover, free fall, rate loop, drag, motor lag (fixed seeds, tiny scenes)."""

import numpy as np
import pytest

from quadrace.drone import load_drone
from quadrace.sim import RegionForce, Simulator
from quadrace.track import load_track

DRONE = load_drone()
HOVER_TRACK = load_track("hover")


def make_sim(model="nominal", n=1):
    sim = Simulator(DRONE, HOVER_TRACK, n, model)
    sim.set_state(np.arange(n), np.tile([0.0, 0.0, 5.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)))
    return sim


def hover_action(n=1):
    return np.tile([DRONE.gravity, 0.0, 0.0, 0.0], (n, 1))


def test_hover_thrust_holds_altitude_nominal():
    sim = make_sim()
    zs = []
    for _ in range(100):  # 2 s at 50 Hz
        sim.step(hover_action())
        zs.append(sim.state().p[0, 2])
    assert np.max(np.abs(np.array(zs) - 5.0)) < 0.01


def test_free_fall_matches_g():
    sim = make_sim()
    sim.set_state(np.array([0]), np.array([[0, 0, 5.0]]), np.array([[1.0, 0, 0, 0]]), rotor_speed=np.zeros((1, 4)))
    steps = 25  # 0.5 s
    for _ in range(steps):
        sim.step(np.array([[0.0, 0.0, 0.0, 0.0]]))
    t = steps * sim.control_dt
    st = sim.state()
    assert st.v[0, 2] == pytest.approx(-DRONE.gravity * t, rel=1e-6)
    # semi-implicit Euler: z error O(g t dt)
    assert st.p[0, 2] == pytest.approx(5.0 - 0.5 * DRONE.gravity * t**2, abs=DRONE.gravity * t * sim.physics_dt)


@pytest.mark.parametrize("axis,rate", [(0, 5.0), (1, -6.0), (2, 3.0)])
def test_rate_step_response_settles(axis, rate):
    sim = make_sim()
    a = hover_action()
    a[0, 1 + axis] = rate
    trace = []
    for _ in range(20):  # 0.4 s
        sim.step(a)
        trace.append(sim.state().omega[0, axis])
    trace = np.array(trace)
    assert abs(trace[-1] - rate) < 0.05 * abs(rate)  # settled within 5 %
    assert np.all(np.abs(trace[-5:] - rate) < 0.05 * abs(rate))
    assert np.max(np.abs(trace)) < 1.3 * abs(rate)  # bounded overshoot
    assert abs(trace[0]) < abs(rate)  # not instantaneous: motor lag + P loop


@pytest.mark.parametrize("model,decelerates", [("nominal", False), ("realistic", True)])
def test_drag_decelerates_in_realistic_only(model, decelerates):
    sim = make_sim(model)
    sim.set_state(np.array([0]), np.array([[0, 0, 5.0]]), np.array([[1.0, 0, 0, 0]]), v=np.array([[5.0, 0, 0]]))
    for _ in range(25):
        sim.step(hover_action())
    vx = sim.state().v[0, 0]
    if decelerates:
        # dv/dt = -(0.26 v + 0.005 v^2) / 0.752 from 5 m/s gives 4.14 m/s after 0.5 s (no separate H-force:
        # the identified linear drag holds the rotor drag)
        assert 4.05 < vx < 4.25
    else:
        assert vx == pytest.approx(5.0, abs=1e-9)


def test_inflow_climb_reduces_thrust():
    sim = make_sim("realistic")
    w = np.full((1, 4), 1000.0)
    f_still, _, _ = sim.aero.wrench(w, np.zeros((1, 3)), np.zeros((1, 3)))
    f_climb, _, _ = sim.aero.wrench(w, np.array([[0, 0, 3.0]]), np.zeros((1, 3)))
    f_desc, _, _ = sim.aero.wrench(w, np.array([[0, 0, -3.0]]), np.zeros((1, 3)))
    assert f_climb[0, 2] < f_still[0, 2] < f_desc[0, 2]


def test_motor_lag_time_constant_from_step():
    sim = make_sim()
    w0 = sim.rotor_speed[0, 0]
    w1 = w0 + 500.0
    target = w0 + (1 - np.exp(-1)) * (w1 - w0)
    t = 0.0
    while sim.rotor_speed[0, 0] < target:
        sim.step_rotor_commands(np.full((1, 4), w1), substeps=1)
        t += sim.physics_dt
    assert t == pytest.approx(DRONE.motor_tau, abs=sim.physics_dt)


def test_region_force_gust_pushes_only_inside_region():
    sim = make_sim(n=2)
    sim.set_state(np.arange(2), np.array([[0, 0, 9.0], [0, 0, 5.0]]), np.tile([1.0, 0, 0, 0], (2, 1)))
    sim.disturbances = [RegionForce(force=(11.5, 0.0, 0.0), box_min=(-np.inf, -np.inf, 8.0),
                                    box_max=(np.inf, np.inf, 10.0))]
    for _ in range(5):
        sim.step(hover_action(2))
    v = sim.state().v
    assert v[0, 0] == pytest.approx(11.5 / DRONE.mass * 0.1, rel=0.02)
    assert abs(v[1, 0]) < 1e-9


def test_latency_delays_response():
    sims = {}
    for lat in (0.0, 0.04):
        sim = make_sim("realistic")
        sim.set_latency(np.array([lat]))
        a = hover_action()
        a[0, 1] = 5.0
        sim.step(a)
        sim.step(a)
        sims[lat] = sim.state().omega[0, 0]
    assert sims[0.0] > 1.0
    assert abs(sims[0.04]) < 1e-6  # 40 ms = two control steps of pure delay


def test_uniform_and_per_drone_latency_lines_agree():
    """The delay line reads one row when every drone has the same latency and gathers per drone otherwise: drones
    with the same latency fly the same in both cases, the one with more lags further."""
    rates = {}
    for lats in ((0.02, 0.02, 0.02), (0.02, 0.02, 0.06)):
        sim = make_sim("realistic", n=3)
        sim.set_latency(np.array(lats))
        a = hover_action(3)
        for k in range(6):
            a[:, 1] = 2.0 + k  # a changing command, so a wrong row shows
            sim.step(a)
        rates[lats] = sim.state().omega[:, 0]
    uniform, mixed = rates.values()
    np.testing.assert_array_equal(uniform[:2], mixed[:2])
    assert uniform[0] == uniform[2] and abs(mixed[2] - uniform[2]) > 0.1


def test_mass_randomization_changes_plant_only():
    sim = make_sim(n=2)
    from quadrace.sim import Randomization

    sim.randomize(np.array([1]), Randomization(mass_scale=1.2))
    for _ in range(25):
        sim.step(hover_action(2))
    p = sim.state().p
    assert abs(p[0, 2] - 5.0) < 0.01
    assert p[1, 2] < 4.9  # 20 % heavier with nominal-mass inner loop sinks


def test_every_randomization_field_changes_the_randomized_drones_plant_and_no_other():
    """Each field of ``Randomization`` is read by ``Simulator.randomize``: set alone on drone 1, it changes that
    drone's plant (``snapshot``) and leaves drone 0's nominal. A field added without this is caught here."""
    import dataclasses

    from quadrace.sim import Randomization

    values = {"mass_scale": 1.2, "inertia_scale": 1.2, "thrust_coeff_scale": 1.2, "drag_scale": 0.5,
              "inflow_scale": 0.5, "rate_gain_scale": 1.2, "motor_tau": 0.05, "latency": 0.04}
    assert set(values) == {f.name for f in dataclasses.fields(Randomization)}

    def per_drone(sim) -> dict[str, np.ndarray]:
        st = sim.snapshot()
        ids = sim.world.body_ids
        return {"mass": st["body_mass"][ids], "inertia": st["body_inertia"][ids], "k": st["aero_k"],
                "drag_lin": st["aero_drag_lin"], "drag_quad": st["aero_drag_quad"],
                "inflow": st["aero_inflow_scale"], "tau": st["aero_tau"], "delay": st["delay_steps"],
                "rate_gain": st["rate_loop"]["gain"]}

    nominal = per_drone(make_sim("realistic", n=2))
    for name, value in values.items():
        sim = make_sim("realistic", n=2)
        sim.randomize(np.array([1]), Randomization(**{name: value}))
        now = per_drone(sim)
        changed = [key for key in now if not np.array_equal(np.asarray(now[key])[1], np.asarray(nominal[key])[1])]
        assert changed, f"Randomization.{name} changed nothing"
        for key in now:
            np.testing.assert_array_equal(np.asarray(now[key])[0], np.asarray(nominal[key])[0], err_msg=name)


def test_per_drone_randomization_arrays_equal_one_at_a_time():
    from quadrace.sim import Randomization

    scales = np.array([0.8, 1.0, 1.3])
    batched, single = make_sim(n=3), make_sim(n=3)
    batched.randomize(np.arange(3), Randomization(mass_scale=scales, inertia_scale=scales, drag_scale=scales,
                                                  thrust_coeff_scale=scales, motor_tau=scales * 0.03))
    for i in range(3):
        single.randomize(np.array([i]), Randomization(mass_scale=scales[i], inertia_scale=scales[i],
                                                      drag_scale=scales[i], thrust_coeff_scale=scales[i],
                                                      motor_tau=scales[i] * 0.03))
    ids = batched.world.body_ids
    np.testing.assert_allclose(batched.m.body_mass[ids], single.m.body_mass[ids])
    np.testing.assert_allclose(batched.m.body_inertia[ids], single.m.body_inertia[ids])
    np.testing.assert_allclose(batched.aero.drag_lin, single.aero.drag_lin)
    np.testing.assert_allclose(batched.aero.k, single.aero.k)
    np.testing.assert_allclose(batched.aero.tau, single.aero.tau)
    np.testing.assert_allclose(batched.m.body_mass[ids], DRONE.mass * scales)


@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_thrust_map_randomization_changes_the_plant_not_the_inner_loop(scale):
    """The inner loop keeps the nominal thrust map (as an ESC does): x0.8 -> 20 % less thrust at the same command;
    rotor speed never exceeds the motor's maximum (x0.8 at full command used to ask 2,608 rad/s of 2,333)."""
    from quadrace.sim import Randomization

    sim = Simulator(DRONE, load_track("hover"), 2, "nominal")
    sim.set_state(np.arange(2), np.array([[0.0, 0, 5], [3.0, 0, 5]]), np.tile([1.0, 0, 0, 0], (2, 1)))
    sim.randomize(np.array([1]), Randomization(thrust_coeff_scale=scale))
    for c in (DRONE.gravity, DRONE.accel_max):
        cmd = np.tile([c, 0.0, 0.0, 0.0], (2, 1))
        omega = sim.aero.speed_for_thrust(sim.ctrl.rotor_thrusts(cmd[:, 0], cmd[:, 1:], np.zeros((2, 3))))
        assert np.all(omega <= DRONE.omega_max + 1e-9)
        np.testing.assert_allclose(omega[0], omega[1])  # same command, same ESC speed
        _, _, thrust = sim.aero.wrench(omega, np.zeros((2, 3)), np.zeros((2, 3)))
        assert thrust[1].sum() == pytest.approx(scale * thrust[0].sum(), rel=1e-9)


def test_realistic_with_drag_and_inflow_scaled_to_zero_is_the_nominal_world():
    """drag_scale = inflow_scale = 0 (latency 0) turns the realistic plant into the nominal one (so a profile whose
    ranges reach 0 holds the nominal world); inflow x0.5 gives half the inflow model's thrust change."""
    from quadrace.sim import Randomization

    track = load_track("circle")
    nominal = Simulator(DRONE, track, 2, "nominal")
    realistic = Simulator(DRONE, track, 2, "realistic")
    realistic.randomize(np.arange(2), Randomization(drag_scale=0.0, inflow_scale=0.0, latency=0.0))
    rng = np.random.default_rng(4)
    for sim in (nominal, realistic):
        sim.set_state(np.arange(2), np.array([[0.0, 0, 5], [3.0, 0, 5]]), np.tile([1.0, 0, 0, 0], (2, 1)),
                      v=np.array([[12.0, 0, 0], [0, 8.0, 1.0]]))
    for _ in range(50):
        a = np.tile([DRONE.gravity, 0.0, 0.0, 0.0], (2, 1)) + rng.normal(size=(2, 4)) * [3.0, 1.0, 1.0, 0.3]
        nominal.step(a)
        realistic.step(a)
    np.testing.assert_allclose(realistic.state().p, nominal.state().p, atol=1e-9)
    np.testing.assert_allclose(realistic.state().v, nominal.state().v, atol=1e-9)
    half = Simulator(DRONE, track, 1, "realistic")
    omega, v = np.full((1, 4), 1500.0), np.array([[0.0, 0.0, 6.0]])  # climbing at 6 m/s
    _, _, full = half.aero.wrench(omega, v, np.zeros((1, 3)))
    half.randomize(np.array([0]), Randomization(inflow_scale=0.5))
    _, _, halved = half.aero.wrench(omega, v, np.zeros((1, 3)))
    static = DRONE.thrust_coeff * 1500.0**2
    assert full[0, 0] < 0.9 * static  # climbing costs thrust
    assert halved[0, 0] == pytest.approx(static + 0.5 * (full[0, 0] - static), rel=1e-12)


# ---------------------------------------------------------------- rotor inflow (blade element + momentum theory)
def _rotor():
    from quadrace.aero import AeroTerms, RotorAero

    return RotorAero(DRONE, 1, AeroTerms.for_model("realistic"))


def _T(aero, omega, v_c, v_e, iterations=None):
    k = np.array([[DRONE.thrust_coeff]])
    return aero.rotor.thrust(k, np.array([[omega]]), np.array([[v_c]]), np.array([[v_e]]),
                             iterations=iterations)


def test_rotor_thrust_at_rest_is_the_hover_map_and_obeys_momentum_theory():
    aero = _rotor()
    for omega in (300.0, 1086.0, 2300.0):
        T, vi = _T(aero, omega, 0.0, 0.0, iterations=30)
        assert T[0, 0] == pytest.approx(DRONE.thrust_coeff * omega**2, rel=1e-9)
        # the induced velocity closes the momentum equation T = 2 rho A v_i |v_i|
        assert T[0, 0] == pytest.approx(aero.rotor.two_rho_a * vi[0, 0] ** 2, rel=1e-9)
    for v_c, v_e in ((3.0, 0.0), (0.0, 8.0), (5.0, 5.0)):
        T, vi = _T(aero, 1500.0, v_c, v_e, iterations=30)
        s = np.sqrt(v_e**2 + (vi + v_c) ** 2)
        assert T[0, 0] == pytest.approx(aero.rotor.two_rho_a * vi[0, 0] * s[0, 0], rel=1e-8)


def test_rotor_zero_thrust_advance_ratio_and_no_double_counted_z_damping():
    """No thrust in an axial climb at J = J0 (any rotor speed); the rotors' axial damping at hover plus the
    body's linear z drag is the identified 0.42 N/(m/s) (agile_flight's BEM drag set), counted once."""
    aero = _rotor()
    a = DRONE.aero
    for omega in (800.0, 1500.0, 2300.0):
        v0 = a.zero_thrust_advance_ratio * omega * a.prop_diameter / (2 * np.pi)
        assert _T(aero, omega, v0, 0.0, 30)[0][0, 0] == pytest.approx(0.0, abs=1e-9)
        assert _T(aero, omega, 0.98 * v0, 0.0, 30)[0][0, 0] > 0
    wh = np.sqrt(DRONE.mass * DRONE.gravity / 4 / DRONE.thrust_coeff)
    h = 1e-3
    slope = (_T(aero, wh, h, 0.0, 30)[0] - _T(aero, wh, -h, 0.0, 30)[0])[0, 0] / (2 * h)
    assert -4 * slope + a.drag_linear[2] == pytest.approx(0.42, abs=0.005)


def test_rotor_climb_lowers_descent_and_edgewise_flow_raise_thrust_and_nothing_breaks():
    aero = _rotor()
    T0 = _T(aero, 1500.0, 0.0, 0.0)[0][0, 0]
    assert _T(aero, 1500.0, 4.0, 0.0)[0][0, 0] < T0 < _T(aero, 1500.0, -4.0, 0.0)[0][0, 0]
    assert T0 < _T(aero, 1500.0, 0.0, 5.0)[0][0, 0] < _T(aero, 1500.0, 0.0, 10.0)[0][0, 0]  # translational lift
    # a grid over rotor speed, climb/descent (vortex ring state included) and edgewise speed: finite, >= 0,
    # zero at standstill, never above what the blades give with no inflow at all
    om, vc, ve = np.meshgrid([0.0, 50.0, 1086.0, 2333.0], np.linspace(-40, 40, 41), np.linspace(0, 40, 9))
    k = np.full(om.shape, DRONE.thrust_coeff)
    T, vi = aero.rotor.thrust(k, om, vc, ve)
    b0 = aero.rotor.constants(np.array(DRONE.thrust_coeff))[0]
    assert np.all(np.isfinite(T)) and np.all(T >= 0) and np.all(np.isfinite(vi)) and np.all(vi >= 0)
    assert np.all(T[om == 0] == 0)
    c1 = aero.rotor.constants(np.array(DRONE.thrust_coeff))[1]
    assert np.all(T <= om**2 * b0 * (1 + 1.5 * 0.3**2) + c1 * om * np.maximum(-vc, 0) + 1e-9)


def test_warm_started_inflow_tracks_the_converged_solution_in_flight():
    """One Newton step per physics step from the last one's v_i stays within 1 % of a converged solve."""
    from quadrace.rotations import quat_to_matrix

    sim = make_sim("realistic", n=3)
    sim.set_state(np.arange(3), np.array([[0, 0, 5.0]] * 3), np.array([[1.0, 0, 0, 0]] * 3),
                  v=np.array([[5.0, 0, 0], [0, 0, -4.0], [3.0, 3.0, 3.0]]))
    rng = np.random.default_rng(0)
    worst = 0.0
    for t in range(150):
        a = np.tile([9.81 + 12 * np.sin(t / 15), 0, 0, 0], (3, 1))
        a[:, 1:] = rng.uniform(-3, 3, (3, 3))
        sim.step(a)
        R = quat_to_matrix(sim.qpos[:, 3:7])
        vb = np.matmul(sim.qvel[:, None, :3], R)[:, 0]
        w, r = sim.qvel[:, 3:6], sim.aero.r[None]
        hx, hy = vb[:, 0:1] - w[:, 2:3] * r[..., 1], vb[:, 1:2] + w[:, 2:3] * r[..., 0]
        hz = vb[:, 2:3] + w[:, 0:1] * r[..., 1] - w[:, 1:2] * r[..., 0]
        k = sim.aero.k[:, None]
        exact = sim.aero.rotor.thrust(k, sim.rotor_speed, hz, np.hypot(hx, hy), iterations=30)[0]
        warm = sim.aero.rotor.thrust(k, sim.rotor_speed, hz, np.hypot(hx, hy), vi0=sim.aero.v_induced)[0]
        worst = max(worst, float(np.max(np.abs(warm - exact) / np.maximum(exact, 0.1))))
    assert worst < 0.01


def test_motor_forces_use_the_step_averaged_rotor_speed():
    """The mean of the exact lag over a physics step, not its end value (that led the lag by half a step)."""
    from quadrace.aero import AeroTerms, RotorAero

    aero = RotorAero(DRONE, 1, AeroTerms())
    w0, wc, dt = np.full((1, 4), 1000.0), np.full((1, 4), 2000.0), 0.0025
    end, mean = aero.motor_step(w0, wc, dt)
    ts = np.linspace(0.0, dt, 100_001)
    w_t = wc[0, 0] + (w0[0, 0] - wc[0, 0]) * np.exp(-ts / DRONE.motor_tau)
    assert end[0, 0] == pytest.approx(w_t[-1], rel=1e-12)
    assert mean[0, 0] == pytest.approx(np.trapezoid(w_t, ts) / dt, rel=1e-9)


def test_realistic_top_level_speed_allows_the_papers_21_m_s():
    """The AC-MPC paper flew this drone at 21 m/s; the realistic model must let it (it was 23 m/s at the limit
    with the axial-only inflow of before 2026-12-17)."""
    from quadrace.aero_curves import top_level_speed, trim_level_flight

    top = top_level_speed(DRONE)
    assert 21.0 < top < 40.0
    trim = trim_level_flight(DRONE, 21.0)
    assert np.isfinite(trim.omega) and trim.omega < DRONE.omega_max and 0 < trim.thrust_ratio < 1
