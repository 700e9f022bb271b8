"""Model-based baselines: time-optimal planner, reference files, tracking MPC, L1 adaptive element, harness."""

import math
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from acmpc.baselines.l1_adaptive import L1Adaptive, L1Settings
from acmpc.baselines.reference import Reference, drone_hash, track_hash
from acmpc.controllers import TrackingController
from acmpc.evaluate import fly_episodes
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.env import EnvConfig, QuadRaceVectorEnv
from quadrace.rotations import quat_from_axis_angle, quat_to_matrix
from quadrace.track import load_track

TOY = """name: toy2
task: racing
laps: 1
time_limit: 6.0
gates:
  - {pos: [4.0, 0.0, 2.0], yaw_deg: 0}
  - {pos: [8.0, 2.0, 2.5], yaw_deg: 30}
start: {pos: [0.0, 0.0, 2.0], yaw_deg: 0}
world_box: {min: [-3, -5, 0], max: [12, 6, 6]}
"""


@pytest.fixture(scope="module")
def drone():
    return load_drone("4s")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    p = tmp_path_factory.mktemp("tracks") / "toy2.yaml"
    p.write_text(TOY)
    return load_track(p)


@pytest.fixture(scope="module")
def toy_plan(toy, drone):
    pytest.importorskip("casadi")
    from acmpc.baselines.planner import PlanSettings, plan

    return plan(toy, drone, PlanSettings(nodes=10))


# ------------------------------------------------------------------ planner
def test_planner_solves_a_two_gate_track_within_bounds(toy, toy_plan, drone):
    from acmpc.baselines.planner import PlanSettings
    from acmpc.baselines.point_mass import point_mass_bound

    ref, s = toy_plan, PlanSettings(nodes=10)
    assert ref.meta["ipopt_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert ref.thrust.min() >= drone.thrust_min - 1e-6 and ref.thrust.max() <= drone.thrust_max + 1e-6
    assert np.all(np.abs(ref.omega) <= np.asarray(drone.rate_limits) + 1e-6)
    ends = ref.p[s.nodes:: s.nodes]
    assert np.all(np.linalg.norm(ends - toy.gate_pos, axis=1) <= s.gate_tol + 1e-5)
    np.testing.assert_allclose(ref.p[0], toy.start_pos, atol=1e-9)
    np.testing.assert_allclose(ref.v[0], 0.0, atol=1e-9)
    assert ref.meta["lap_time"] == pytest.approx(ref.duration)
    # the rotor model can only be slower than a point mass with the same total thrust
    bound = point_mass_bound(toy, drone, s)
    assert bound["lap_time"] <= ref.meta["lap_time"] + 1e-6
    assert ref.meta["lap_time"] < 1.3 * bound["lap_time"]  # and not absurdly slower: the NLP really optimized


def test_cpc_formulation_agrees_with_segments_on_a_toy_track(toy, drone):
    pytest.importorskip("casadi")
    from acmpc.baselines.planner import PlanSettings, plan

    cpc = plan(toy, drone, PlanSettings(mode="cpc", nodes=16))  # 4.5 m / 16 nodes < the 0.3 m tolerance
    assert cpc.meta["lap_time"] == pytest.approx(cpc.meta["segments_lap_time"], rel=0.01)
    # every gate is reached within the tolerance at the node where its progress drops, in order
    t_pass = np.cumsum(cpc.meta["segment_times"])
    p_pass = cpc.sample(t_pass)["p"]
    assert np.all(np.linalg.norm(p_pass - toy.gate_pos, axis=1) <= 0.3 + 1e-4)
    assert np.all(np.diff(t_pass) > 0)


def test_planner_reports_an_infeasible_thrust_margin_and_writes_nothing(toy, drone, tmp_path):
    pytest.importorskip("casadi")
    from acmpc.baselines.plan_files import plan_cached
    from acmpc.baselines.planner import PlanError, PlanSettings

    # 20 % of 34 N = 6.8 N < m g = 7.4 N: the drone cannot even hover
    with pytest.raises(PlanError, match="thrust margin 0.2.*no reference written"):
        plan_cached(toy, drone, PlanSettings(nodes=6, thrust_margin=0.2, max_iter=150), tmp_path / "r.npz")
    assert not (tmp_path / "r.npz").exists()


def test_planner_without_casadi_says_how_to_install(monkeypatch, toy, drone):
    from acmpc.baselines import planner

    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi -> ImportError
    with pytest.raises(ConfigError, match=r"pip install 'quadrace\[baselines\]'"):
        planner.plan(toy, drone)


def test_plan_cache_reuses_the_same_settings_only(toy, drone, tmp_path):
    pytest.importorskip("casadi")
    from acmpc.baselines.plan_files import plan_cached
    from acmpc.baselines.planner import PlanSettings

    out = tmp_path / "p.npz"
    a, _, cached_a = plan_cached(toy, drone, PlanSettings(nodes=6), out)
    b, _, cached_b = plan_cached(toy, drone, PlanSettings(nodes=6), out)
    c, _, cached_c = plan_cached(toy, drone, PlanSettings(nodes=6, thrust_margin=0.9), out)
    assert (cached_a, cached_b, cached_c) == (False, True, False)
    assert b.meta["lap_time"] == a.meta["lap_time"] < c.meta["lap_time"]


# ------------------------------------------------------------------ reference files and sampling
def _line_reference(drone, track, T=2.0, K=41, flip_every_other=False):
    """Vertical hover-to-hover move z: 2 -> 2.5 m (cosine profile), level: a dynamically consistent reference."""
    t = np.linspace(0, T, K)
    z = track.target[2] + 0.25 * (1 - np.cos(np.pi * t / T))
    vz = 0.25 * np.pi / T * np.sin(np.pi * t / T)
    az = 0.25 * (np.pi / T) ** 2 * np.cos(np.pi * t / T)
    p = np.tile(track.target, (K, 1))
    p[:, 2] = z
    v = np.zeros((K, 3))
    v[:, 2] = vz
    q = np.tile([1.0, 0, 0, 0], (K, 1))
    if flip_every_other:
        q[1::2] *= -1
    f = np.tile((drone.mass * (drone.gravity + az) / 4)[:, None], (1, 4))
    return Reference(t=t, p=p, q=q, v=v, omega=np.zeros((K, 3)), thrust=f, c=f.sum(1) / drone.mass,
                     meta={"track": track.name, "track_hash": track_hash(track), "drone": drone.name,
                           "drone_hash": drone_hash(drone)})


def test_reference_sampling_interpolates_and_holds_the_ends(drone):
    track = load_track("hover")
    ref = _line_reference(drone, track)
    s = ref.sample(ref.t)
    np.testing.assert_allclose(s["p"], ref.p, atol=1e-12)
    mid = ref.sample(np.array([0.5 * (ref.t[3] + ref.t[4])]))
    np.testing.assert_allclose(mid["p"][0], 0.5 * (ref.p[3] + ref.p[4]), atol=1e-12)
    np.testing.assert_allclose(ref.sample(np.array([-1.0, 99.0]))["p"], ref.p[[0, -1]], atol=1e-12)
    assert ref.sample(np.zeros((5, 7)))["q"].shape == (5, 7, 4)


def test_reference_coasts_through_its_end_under_its_held_inputs_only_when_asked(drone):
    """After the end, coast flies on under the last thrust and attitude held: v grows by the acceleration those
    inputs give (c R(q) e_z - g e_z), p integrates v (a path the held inputs really fly; a constant-velocity
    coast under a tilted, full-thrust attitude was not, and the ctbr models flew into the finish gate's frame)."""
    track = load_track("hover")
    ref = _line_reference(drone, track)
    ref.v[-1] = [3.0, 0.0, 1.0]  # a finish gate passed at speed, tilted, accelerating
    ref.q[-1] = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), 0.6)
    ref.c[-1] = 30.0
    acc = 30.0 * np.array([np.sin(0.6), 0.0, np.cos(0.6)]) - np.array([0.0, 0.0, drone.gravity])
    np.testing.assert_allclose(ref.end_acceleration(), acc, atol=1e-12)
    after = np.array([ref.t[-1], ref.t[-1] + 0.5])
    held, coast = ref.sample(after), ref.sample(after, coast=True)
    np.testing.assert_allclose(held["p"], ref.p[[-1, -1]], atol=1e-12)
    np.testing.assert_allclose(coast["p"][1], ref.p[-1] + 0.5 * ref.v[-1] + 0.125 * acc, atol=1e-12)
    np.testing.assert_allclose(coast["v"][1], ref.v[-1] + 0.5 * acc, atol=1e-12)
    np.testing.assert_allclose(coast["p"][0], ref.p[-1], atol=1e-12)
    h = 1e-4  # p' = v along the coast
    t2 = ref.t[-1] + np.array([0.3 - h, 0.3 + h, 0.3])
    c2 = ref.sample(t2, coast=True)
    np.testing.assert_allclose((c2["p"][1] - c2["p"][0]) / (2 * h), c2["v"][2], atol=1e-8)
    for k in ("q", "omega", "thrust", "c"):  # the inputs and attitude are held
        np.testing.assert_allclose(coast[k], held[k], atol=1e-12)
    inside = ref.sample(ref.t[:5], coast=True)
    np.testing.assert_allclose(inside["p"], ref.p[:5], atol=1e-12)


def test_reference_quaternion_signs_are_made_continuous(drone):
    track = load_track("hover")
    ref = _line_reference(drone, track, flip_every_other=True)  # q and -q alternate: the same attitude
    assert np.all(np.sum(ref.q[1:] * ref.q[:-1], axis=1) > 0)
    s = ref.sample(np.linspace(0, ref.duration, 97))["q"]
    np.testing.assert_allclose(np.linalg.norm(s, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(s[:, 0]), 1.0, atol=1e-12)  # never a degenerate mix of q and -q


def test_tracking_matches_the_reference_quaternion_sign_to_the_drone(drone):
    from acmpc.baselines.tracking_mpc import TrackingMPC

    track = load_track("hover")
    mpc = TrackingMPC(_line_reference(drone, track), drone, 2, 0.02)
    state = np.zeros((2, 13))
    state[:, :3] = track.target
    state[0, 3], state[1, 3] = 1.0, -1.0  # the same attitude, opposite signs
    tau = mpc.reference_stages(state, np.zeros(2))
    assert np.all(tau[:, 0, 3] > 0) and np.all(tau[:, 1, 3] < 0)


def test_progress_clock_waits_for_a_drone_that_falls_behind(drone):
    from acmpc.baselines.tracking_mpc import TrackingMPC, TrackingSettings

    track = load_track("hover")
    ref = _line_reference(drone, track)  # z: 2 -> 2.5 m over 2 s
    state = np.zeros((3, 13))
    state[:, 3] = 1.0
    state[:, :3] = ref.sample(np.array([0.5, 0.5, 1.5]))["p"]  # drones 0, 1 at the reference's t = 0.5 s point
    timed = TrackingMPC(ref, drone, 3, 0.02)
    np.testing.assert_array_equal(timed.reference_time(state[:, :3], np.full(3, 1.0)), np.full(3, 1.0))
    mpc = TrackingMPC(ref, drone, 3, 0.02, TrackingSettings(clock="progress", clock_rate=2.0))
    mpc.tau[:] = [0.4, 0.4, 0.4]
    mpc._t_last[:] = 0.3
    tau = mpc.reference_time(state[:, :3], np.full(3, 1.0))  # window [0.4, 0.4 + 2 x 0.7]
    np.testing.assert_allclose(tau[:2], 0.5, atol=0.7 * 2 / 32 / 2 + 1e-9)  # the nearest of 33 candidates
    assert tau[2] == pytest.approx(1.5, abs=0.05)  # ahead of the clock (1.0 s), within the window: moves on
    later = mpc.reference_time(state[:, :3], np.full(3, 1.02))
    assert np.all(later >= tau) and np.all(later <= tau + 2.0 * 0.02 + 1e-12)  # never back, never faster than x2
    rows = np.array([False, True, False])
    before = mpc.tau.copy()
    mpc.reference_time(state[rows, :3] + 0.1, np.array([1.2]), rows)
    assert mpc.tau[0] == before[0] and mpc.tau[2] == before[2] and mpc.tau[1] >= before[1]
    mpc.reset(np.array([1]))
    assert mpc.tau[1] == 0.0 and mpc._t_last[1] == 0.0
    with pytest.raises(ConfigError, match="clock must be one of"):
        TrackingSettings(clock="wall").validate()


def test_reference_file_round_trip_and_refusals(drone, tmp_path):
    track = load_track("hover")
    ref = _line_reference(drone, track)
    path = ref.save(tmp_path / "r.npz")
    back = Reference.load(path)
    np.testing.assert_array_equal(back.p, ref.p)
    assert back.meta["track_hash"] == track_hash(track)
    back.check_matches(track, drone)
    with pytest.raises(ConfigError, match="planned for track 'hover'.*not for track 'circle'"):
        back.check_matches(load_track("circle"), drone)
    with pytest.raises(ConfigError, match="planned for drone"):
        back.check_matches(track, drone.replace(mass=0.9))
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    with pytest.raises(ConfigError, match="foreign.npz: not a reference file"):
        Reference.load(tmp_path / "foreign.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="junk.npz: not a reference file"):
        Reference.load(tmp_path / "junk.npz")
    with pytest.raises(ConfigError, match="non-finite"):
        Reference(t=ref.t, p=ref.p * np.nan, q=ref.q, v=ref.v, omega=ref.omega, thrust=ref.thrust, c=ref.c)


# ------------------------------------------------------------------ tracking MPC in the world
@pytest.mark.parametrize("model, clock", [("rotor", "time"), ("ctbr", "time"), ("ctbr_loop", "time"),
                                          ("ctbr_lag", "time"), ("rotor", "progress")])
def test_tracking_mpc_follows_a_hover_to_hover_reference(drone, model, clock):
    from acmpc.baselines.tracking_mpc import TrackingSettings

    track = load_track("hover")
    ref = _line_reference(drone, track)
    cfg = EnvConfig(start_cube=0.0, hover_tilt_max=0.0, start_speed_max=0.0, time_limit=3.0)
    env = QuadRaceVectorEnv(track, 2, "nominal", drone, cfg, seed=0)
    batch = fly_episodes(env, TrackingController(ref, TrackingSettings(model=model, clock=clock)), seed=0)
    t = np.arange(batch.traj.shape[0]) * env.sim.control_dt
    err = np.linalg.norm(batch.traj - ref.sample(t)["p"][:, None], axis=-1)
    assert np.nanmax(err) < 0.1, np.nanmax(err)
    assert np.nanmax(np.abs(batch.traj[-1, :, 2] - 2.5 - track.target[2] + 2.0)) < 0.05
    assert batch.failures == 0 and np.all(np.isfinite(batch.actions[: batch.steps]))


def test_rotor_commands_pass_through_the_worlds_rate_loop_unchanged(drone):
    """rotor_to_ctbr inverts the inner loop: the first physics step applies the MPC's rotor thrusts."""
    from acmpc.baselines.tracking_mpc import TrackingMPC
    from quadrace.rate_controller import RateController

    mpc = TrackingMPC(_line_reference(drone, load_track("hover")), drone, 3, 0.02)
    f = np.array([[2.0, 2.0, 2.0, 2.0], [1.0, 3.0, 2.0, 2.0], [3.0, 2.5, 1.0, 2.2]])
    w = np.array([[0.0, 0, 0], [0.2, -0.3, 0.1], [0.3, 0.1, -0.2]])
    a = mpc.rotor_to_ctbr(f, w)
    K, T = np.asarray(drone.rate_gain), 0.02
    # the world's loop uses tau = J K (w_cmd - w) + w x J w; rotor_to_ctbr scales the step by K T / (1 - e^-KT)
    a_exact = a.copy()
    a_exact[:, 1:] = w + (a[:, 1:] - w) * (1 - np.exp(-K * T)) / (K * T)
    np.testing.assert_allclose(RateController(drone, 3).rotor_thrusts(a_exact[:, 0], a_exact[:, 1:], w), f,
                               atol=1e-9)


def test_ctbr_loop_reference_input_is_the_rate_loops_inverse(drone):
    """ctbr_loop: the reference's input is [m c, omega + omega' / K] (what makes the P loop follow the reference's
    rates), its state includes omega, and the first planned input goes to the world as it is."""
    from acmpc.baselines.reference import Reference
    from acmpc.baselines.tracking_mpc import TrackingMPC, TrackingSettings

    base = _line_reference(drone, load_track("hover"))
    t = base.t
    slope = np.array([2.0, -1.0, 0.5])  # rad/s^2
    ref = Reference(t=t, p=base.p, q=base.q, v=base.v, omega=slope[None] * t[:, None], thrust=base.thrust, c=base.c,
                    meta=base.meta)
    mpc = TrackingMPC(ref, drone, 2, 0.02, TrackingSettings(model="ctbr_loop"))
    state = np.tile(np.r_[ref.p[0], 1.0, 0, 0, 0, np.zeros(6)], (2, 1))
    r = mpc.reference_stages(state, np.array([0.1, 0.2]))  # (N, B, 17)
    assert r.shape == (mpc.settings.horizon, 2, 17)
    tau = np.array([0.1, 0.2])[None, :] + mpc.settings.dt * np.arange(mpc.settings.horizon)[:, None]
    assert tau.max() + 0.01 < t[-1]  # inside the reference (it holds its ends)
    np.testing.assert_allclose(r[..., 10:13], slope * tau[..., None], atol=1e-9)
    np.testing.assert_allclose(r[..., 14:17], slope * tau[..., None] + slope / np.asarray(drone.rate_gain), atol=1e-6)
    sol = mpc.solve(state, np.zeros(2))
    a = mpc.act(state, np.zeros(2))
    assert np.all(np.isfinite(a)) and np.all(np.abs(a[:, 1:]) <= np.asarray(drone.rate_limits) + 1e-9)
    np.testing.assert_allclose(a[:, 1:], sol.u[0, :, 1:].numpy(), atol=0.2)  # the plan's own first input (warm)


@pytest.mark.parametrize("model", ["rotor", "ctbr", "ctbr_loop"])
def test_input_lead_sends_the_plan_that_far_ahead(drone, model):
    """thrust_lead / rate_lead (s) pick the plan's input between its first two stages: 0 -> u[0], dt -> u[1],
    each on its own channel (thrust from one lead, rates from the other)."""
    import torch

    from acmpc.baselines.tracking_mpc import TrackingMPC, TrackingSettings

    ref = _line_reference(drone, load_track("hover"))
    state = np.tile(np.r_[ref.p[0], 1.0, 0, 0, 0, np.zeros(6)], (2, 1))
    mpc = TrackingMPC(ref, drone, 2, 0.02, TrackingSettings(model=model))
    dt = mpc.settings.dt
    u = torch.as_tensor(np.random.default_rng(0).uniform(1.0, 3.0, (mpc.settings.horizon, 2, 4)))
    np.testing.assert_allclose(mpc.planned_input(u, 0.0), u[0].numpy())
    np.testing.assert_allclose(mpc.planned_input(u, dt), u[1].numpy())
    np.testing.assert_allclose(mpc.planned_input(u, 0.25 * dt), (0.75 * u[0] + 0.25 * u[1]).numpy())
    plain = TrackingMPC(ref, drone, 2, 0.02, TrackingSettings(model=model))._act(state, np.zeros(2), None, None)
    led = TrackingMPC(ref, drone, 2, 0.02, TrackingSettings(model=model, thrust_lead=dt))._act(
        state, np.zeros(2), None, None)
    np.testing.assert_allclose(led[:, 1:], plain[:, 1:])  # rates untouched by the thrust lead
    with pytest.raises(ConfigError, match="thrust_lead must be in"):
        TrackingSettings(thrust_lead=2 * dt).validate()
    with pytest.raises(ConfigError, match="rate_lead must be in"):
        TrackingSettings(rate_lead=-0.01).validate()


# ------------------------------------------------------------------ L1 adaptive element
def _l1_run(sigma_body, c=9.81, R=None, steps=300, settings=None, compensate=False):
    """Feed the L1 element exact Euler dynamics v+ = v + T (R e_z c_applied + R sigma_body - g e_z)."""
    T = 0.02
    l1 = L1Adaptive(1, T, 45.0, 9.81, settings or L1Settings())
    R = np.eye(3)[None] if R is None else R[None]
    v = np.zeros((1, 3))
    for _ in range(steps):
        l1.update(v, R)
        c_cmd = l1.compensate(np.array([c])) if compensate else np.array([c])
        if not compensate:
            l1.c_prev = c_cmd
        acc = R[0] @ (np.array([0, 0, c_cmd[0]]) + sigma_body) - np.array([0, 0, 9.81])
        v = v + T * acc
    return l1, v


@pytest.mark.parametrize("tilted", [False, True])
def test_l1_estimate_converges_to_the_predicted_value(tilted):
    s = L1Settings()
    R = quat_to_matrix(quat_from_axis_angle(np.array([1.0, 0.5, 0.0]) / math.hypot(1, 0.5), 0.4)) if tilted else None
    sigma = np.array([0.0, 0.0, -2.0])  # m/s^2 along body z
    l1, _ = _l1_run(sigma, R=R, settings=s)
    np.testing.assert_allclose(l1.sigma[0], np.exp(-s.a * 0.02) * sigma, atol=1e-6)  # the Euler predictor's bias


def _hover_under_a_push(drone, force, l1, seconds=3.0):
    """The L1-MPC (``l1``: its settings; None: the plain tracking MPC) holding the hover target in the world (one
    drone, nominal model) while a constant world-frame force ``force`` (N) pushes it. Returns (controller, state)."""
    from acmpc.baselines.l1_mpc import L1MPC
    from quadrace.rotations import quat_from_yaw
    from quadrace.sim import RegionForce, Simulator

    track = load_track("hover")
    sim = Simulator(drone, track, 1, "nominal")
    sim.disturbances = [RegionForce(force=tuple(force))]
    sim.set_state(np.array([0]), track.target[None], quat_from_yaw(track.start_yaw)[None])
    ctl = L1MPC(Reference.hover(track, drone, duration=10.0), drone, 1, sim.control_dt, None, l1)
    for k in range(int(round(seconds / sim.control_dt))):
        st = sim.state()
        a, failed = ctl.act(np.concatenate([st.p, st.q, st.v, st.omega], 1), np.array([k * sim.control_dt]))
        assert failed == 0
        sim.step(a)
    return ctl, sim.state()


@pytest.mark.parametrize("push", [(0, 0, -0.25), (0.15, 0, 0), (0.1, -0.1, -0.2), (0, 0, 0.2)])
def test_l1_estimate_converges_to_a_constant_push_on_the_drone_in_the_world(drone, push):
    """push: the force as a fraction of the drone's weight, world frame. The de-biased estimate, turned into the
    world frame by the drone's attitude, is the push per unit mass (the matched and the unmatched parts)."""
    force = np.array(push) * drone.mass * drone.gravity
    ctl, st = _hover_under_a_push(drone, force, L1Settings(unmatched_ff=True))
    estimate = quat_to_matrix(st.q)[0] @ (ctl.l1.sigma[0] / ctl.l1.bias)
    np.testing.assert_allclose(estimate, force / drone.mass, atol=0.01 * np.linalg.norm(force / drone.mass))


def test_l1_removes_the_offset_a_constant_push_leaves_the_plain_tracking_mpc(drone):
    """Down by a quarter of the weight: the plain MPC (no integral action) sags, L1 on the thrust (mode A) holds
    the altitude; sideways: thrust cannot cancel it (mode A keeps the plain MPC's offset), mode B's estimate fed
    into the MPC's prediction removes most of it."""
    target = load_track("hover").target
    w = drone.mass * drone.gravity

    def offset(force, l1) -> float:
        return float(np.linalg.norm(_hover_under_a_push(drone, force, l1)[1].p[0] - target))

    down = (0.0, 0.0, -0.25 * w)
    assert offset(down, None) > 0.1 and offset(down, L1Settings()) < 0.005
    side = (0.15 * w, 0.0, 0.0)
    plain = offset(side, None)
    assert plain > 0.1 and offset(side, L1Settings()) > 0.5 * plain
    assert offset(side, L1Settings(unmatched_ff=True)) < plain / 3


def test_l1_purely_unmatched_force_is_estimated_not_compensated():
    sigma = np.array([3.0, -1.0, 0.0])  # body x/y: thrust cannot act there
    l1, _ = _l1_run(sigma, compensate=True, settings=L1Settings())
    e = np.exp(-L1Settings().a * 0.02)
    np.testing.assert_allclose(l1.sigma[0, :2], e * sigma[:2], atol=1e-6)
    assert abs(l1.u[0]) < 1e-6 and l1.unmatched_accel() is None  # mode A
    lb, _ = _l1_run(sigma, compensate=True, settings=L1Settings(unmatched_ff=True))
    np.testing.assert_allclose(lb.unmatched_accel()[0], sigma, atol=1e-4)  # mode B: de-biased, world frame


def test_l1_holds_its_filter_while_the_thrust_is_saturated():
    l1 = L1Adaptive(1, 0.02, 20.0, 9.81)
    l1.sigma[:] = [0.0, 0.0, -30.0]  # a huge missing thrust
    c1 = l1.compensate(np.array([19.0]))
    u1 = l1.u.copy()
    c2 = l1.compensate(np.array([19.0]))
    assert c1[0] == c2[0] == 20.0 and l1.saturated[0] and np.array_equal(l1.u, u1)


# ------------------------------------------------------------------ harness
def test_harness_gives_the_same_results_batched_and_one_at_a_time(drone):
    track = load_track("hover")
    ref = Reference.hover(track, drone, duration=2.0)
    cfg = EnvConfig(time_limit=2.0, start_cube=0.3, hover_tilt_max=0.1, start_speed_max=0.1)
    batched = fly_episodes(QuadRaceVectorEnv(track, 3, "nominal", drone, cfg, seed=4), TrackingController(ref), 4)
    for i in range(3):
        env = QuadRaceVectorEnv(track, 1, "nominal", drone, cfg, seed=9)
        one = fly_episodes(env, TrackingController(ref), 9, starts=batched.starts[i:i + 1])
        for k in ("success", "length", "crash"):
            assert one.result[k][0] == batched.result[k][i]
        np.testing.assert_allclose(one.final_p[0], batched.final_p[i], atol=1e-9)
        n = int(np.isfinite(one.actions[:, 0, 0]).sum())
        np.testing.assert_allclose(one.actions[:n, 0], batched.actions[:n, i], atol=1e-9)


def test_harness_refuses_a_reference_for_another_track(drone):
    ref = Reference.hover(load_track("hover"), drone)
    env = QuadRaceVectorEnv("circle", 1, "nominal", drone, seed=0)
    with pytest.raises(ConfigError, match="not for track 'circle'"):
        fly_episodes(env, TrackingController(ref), 0)


def test_cli_plan_and_eval_a_baseline(toy, tmp_path):
    pytest.importorskip("casadi")
    from cli import main

    track_file = tmp_path / "toy2.yaml"
    track_file.write_text(TOY)
    out = tmp_path / "toy.npz"
    r = CliRunner().invoke(main, ["plan", str(track_file), "--out", str(out), "--nodes", "8", "--thrust-margin",
                                  "0.8", "--gate-tol", "0.1"])
    assert r.exit_code == 0, r.output
    assert "lap" in r.output and out.exists()
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--track", str(track_file),
                                  "--episodes", "2", "--start-cube", "0", "--out", str(tmp_path / "ev"), "--json"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "ev" / "eval_mpc.json").exists()
    r = CliRunner().invoke(main, ["eval", "--controller", "l1mpc"])
    assert r.exit_code == 2 and "needs a reference" in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--gust", "1,2@3"])
    assert r.exit_code == 2 and "--gust must be" in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--track", str(track_file),
                                  "--episodes", "2", "--start-cube", "0", "--mpc-lead", "0.033,0.01", "--json"])
    assert r.exit_code == 0, r.output
    assert '"mpc_lead": [0.033, 0.01]' in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--mpc-lead", "0.033"])
    assert r.exit_code == 2 and "--mpc-lead must be" in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--track", str(track_file),
                                  "--episodes", "2", "--start-cube", "0", "--mpc-model", "ctbr_loop",
                                  "--mpc-thrust-fraction", "0.95", "--json"])
    assert r.exit_code == 0, r.output
    assert '"mpc_model": "ctbr_loop"' in r.output and '"mpc_clock": "time"' in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--track", str(track_file),
                                  "--episodes", "2", "--start-cube", "0", "--mpc-clock", "progress", "--mpc-coast",
                                  "--json"])
    assert r.exit_code == 0, r.output
    assert '"mpc_clock": "progress"' in r.output and '"mpc_coast": true' in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--mpc-clock", "wall"])
    assert r.exit_code == 2 and "--mpc-clock" in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--mpc-thrust-fraction",
                                  "0.1"])
    assert r.exit_code == 2 and "thrust_fraction must be in" in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "l1mpc", "--reference", str(out), "--track", str(track_file),
                                  "--episodes", "2", "--start-cube", "0", "--l1-unmatched-ff", "--json"])
    assert r.exit_code == 0, r.output
    assert '"unmatched_ff": true' in r.output
    r = CliRunner().invoke(main, ["eval", "--controller", "mpc", "--reference", str(out), "--l1-unmatched-ff"])
    assert r.exit_code == 2 and "is for --controller l1mpc" in r.output
    r = CliRunner().invoke(main, ["fly", "--hil", "px4-sitl", "--controller", "mpc", "--dry-run"])
    assert r.exit_code == 2 and "go together" in r.output
    r = CliRunner().invoke(main, ["fly", "--hil", "px4-sitl", "--mpc-model", "ctbr_loop", "--dry-run"])
    assert r.exit_code == 2 and "need --controller" in r.output
    r = CliRunner().invoke(main, ["fly", "--hil", "px4-sitl", "--mpc-coast", "--dry-run"])
    assert r.exit_code == 2 and "need --controller" in r.output


def test_tracking_mpc_solves_only_the_active_drones_and_gives_them_the_same_commands(drone):
    from acmpc.baselines.tracking_mpc import TrackingMPC

    track = load_track("hover")
    ref = _line_reference(drone, track)
    rng = np.random.default_rng(0)
    state = np.zeros((3, 13))
    state[:, :3] = track.target + rng.uniform(-0.3, 0.3, (3, 3))
    state[:, 3] = 1.0
    t = np.array([0.0, 0.4, 0.8])
    full = TrackingMPC(ref, drone, 3, 0.02).act(state, t)
    part_mpc = TrackingMPC(ref, drone, 3, 0.02)
    rows = np.array([True, False, True])
    part = part_mpc.act(state, t, rows=rows)
    np.testing.assert_allclose(part[rows], full[rows], atol=1e-12)
    np.testing.assert_allclose(part[1], [drone.gravity, 0, 0, 0])
    assert part_mpc.stats["steps"] == 1


@pytest.mark.parametrize("suffix, model, clock", [("", None, None), (":l1mpc", None, None), ("", "ctbr_loop", None),
                                                 (":l1mpc", "ctbr_loop", None), ("", None, "progress"),
                                                 (":l1mpc", "ctbr_lag", None)])
def test_flight_runtime_flies_a_reference_with_the_tracking_controllers(drone, tmp_path, suffix, model, clock):
    """quadrace fly --controller mpc|l1mpc --reference F [--mpc-model M]: the same controllers behind the HIL
    runtime's act(state)."""
    from acmpc.baselines.tracking_mpc import settings_from_options
    from hil.policy_runner import PolicyRunner
    from hil.state import VehicleState

    track = load_track("hover")
    path = Reference.hover(track, drone).save(tmp_path / "h.npz")
    tracking = settings_from_options(None, model, None, clock)
    runner = PolicyRunner(f"reference:{path}{suffix}", drone, track, tracking=tracking)
    assert runner.controller.mpc.settings.model == (model or "rotor")
    runner.reset()
    env = QuadRaceVectorEnv(track, 1, "nominal", drone, EnvConfig(start_cube=0.6, time_limit=10.0), seed=1)
    env.reset(seed=1)
    for k in range(200):
        a = runner.act(VehicleState.from_sim(env.sim.state(), 100.0 + 0.02 * k))  # any clock origin
        env.step(a[None])
    assert np.linalg.norm(env.sim.qpos[0, :3] - track.target) < 0.05
    assert runner.solver_ok and runner.stats["steps"] == 200
    with pytest.raises(ConfigError, match="not for track 'circle'"):
        PolicyRunner(f"reference:{path}{suffix}", drone, load_track("circle"))
    if tracking is not None:
        with pytest.raises(ConfigError, match="tracking-MPC settings are for"):
            PolicyRunner("builtin:hover", drone, track, tracking=tracking)


def test_periodic_flying_lap_ends_as_it_starts(toy, drone):
    """--periodic: from the last gate through every gate back to it; the end state is the start state, the
    start attitude a unit quaternion (an unnormalized one would scale the thrust), bounds and gates kept."""
    pytest.importorskip("casadi")
    from acmpc.baselines.planner import PlanSettings, plan
    from acmpc.baselines.point_mass import point_mass_bound

    s = PlanSettings(nodes=10, periodic=True)
    ref = plan(toy, drone, s)
    assert ref.meta["periodic"] and ref.meta["ipopt_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    for field in ("p", "v", "q", "omega"):
        a = getattr(ref, field)
        assert np.allclose(a[0], a[-1], atol=1e-6), field
    assert abs(np.linalg.norm(ref.q[0]) - 1.0) < 1e-6  # (this toy turns back after gate 2: a slow pass there)
    assert ref.thrust.max() <= drone.thrust_max + 1e-6
    ends = ref.p[s.nodes::s.nodes]  # segment ends: gate 1, gate 2 (= the start)
    assert np.all(np.linalg.norm(ends - toy.gate_pos, axis=1) <= s.gate_tol + 1e-4)
    acc = np.linalg.norm(np.diff(ref.v, axis=0) / np.diff(ref.t)[:, None], axis=1)
    assert acc.max() <= 4 * drone.thrust_max / drone.mass + drone.gravity + 1.0  # physical accelerations
    with pytest.raises(ConfigError, match="point-mass bound"):
        point_mass_bound(toy, drone, s)
    with pytest.raises(ConfigError, match="segments"):
        plan(toy, drone, PlanSettings(nodes=10, periodic=True, mode="cpc"))


def test_ctbr_lag_predicts_its_lag_states_from_the_commands_it_sent(drone):
    """ctbr_lag's thrust and torque states are not measured: the controller moves them one control period on
    under the command the world really got (the L1 element's thrust correction included), only for the drones
    it solved, and a reset puts them back at hover."""
    from acmpc.baselines.tracking_mpc import TrackingMPC, TrackingSettings

    track = load_track("hover")
    mpc = TrackingMPC(_line_reference(drone, track), drone, 2, 0.02, TrackingSettings(model="ctbr_lag"))
    hover = np.array([drone.mass * drone.gravity, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(mpc.lag_state, np.tile(hover, (2, 1)))
    state = np.zeros((2, 13))
    state[:, :3] = track.target
    state[:, 3] = 1.0
    a = mpc.act(state, np.zeros(2), thrust_map=lambda c: c + 2.0)
    T_cmd = drone.mass * a[:, 0]  # the command sent (after the map)
    decay = np.exp(-0.02 / drone.motor_tau)
    # RK4 over 0.02 s = 0.6 tm: within 1e-3 of the exact first-order response
    np.testing.assert_allclose(mpc.lag_state[:, 0], T_cmd + (hover[0] - T_cmd) * decay, rtol=1e-3)
    assert np.all(np.abs(mpc.lag_state[:, 0] - hover[0]) > 0.5)  # the +2 m/s^2 moved it
    before = mpc.lag_state.copy()
    mpc.act(state, np.full(2, 0.02), rows=np.array([True, False]))
    assert not np.allclose(mpc.lag_state[0], before[0]) and np.array_equal(mpc.lag_state[1], before[1])
    mpc.reset(np.array([0]))
    np.testing.assert_allclose(mpc.lag_state[0], hover)
    np.testing.assert_array_equal(mpc.lag_state[1], before[1])
    bad = state.copy()
    bad[1, 10] = np.nan  # a broken rate measurement: the command stays finite, the lag state does not stick at NaN
    a = mpc.act(bad, np.full(2, 0.04))
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(mpc.lag_state)) and mpc.stats["lag_resets"] == 1


def test_bench_tracking_takes_the_mpc_options():
    """quadrace bench tracking --mpc-model ctbr_lag: the option reaches the controller (the row names the model)
    and a bad value is a clear error, exit 2."""
    import json

    from cli import main

    r = CliRunner().invoke(main, ["bench", "tracking", "--batches", "1", "--mpc-model", "ctbr_lag", "--json"])
    assert r.exit_code == 0, r.output
    row = json.loads(r.output.strip().splitlines()[-1])[0]
    assert row["model"] == "ctbr_lag" and row["batch"] == 1 and row["success_rate"] == 1.0 and row["ms_per_step"] > 0
    r = CliRunner().invoke(main, ["bench", "tracking", "--batches", "1", "--mpc-lead", "x"])
    assert r.exit_code == 2 and "--mpc-lead must be" in r.output
