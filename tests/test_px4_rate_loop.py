"""PX4's rate loop as an option of the world (quadrace.rate_controller.PX4RateController)."""

import numpy as np
import pytest

from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.rate_controller import PX4RateController, PX4RateLoop, RateController, _Butterworth2, px4_torque_units
from quadrace.sim import Simulator
from quadrace.track import load_track

DRONE = load_drone()


def test_px4_torque_units_of_the_4s_frame():
    np.testing.assert_allclose(px4_torque_units(DRONE), [1.803122, 1.803122, 0.748], rtol=1e-5)


def test_matched_px4_loop_without_filters_is_our_loop_less_the_gyroscopic_term():
    """P = J rate_gain / units (what our SITL bridge sets), no filter, no I/D/FF: the same rotor commands as our
    loop wherever the gyroscopic feed-forward omega x J omega is zero (rotation about one axis)."""
    B = 5
    ours = RateController(DRONE, B)
    px4 = PX4RateController(DRONE, B, PX4RateLoop(gyro_cutoff_hz=None, dgyro_cutoff_hz=None), 0.0025)
    rng = np.random.default_rng(0)
    c = rng.uniform(5, 15, B)
    cmd = rng.uniform(-3, 3, (B, 3))
    omega = np.zeros((B, 3))
    omega[:, 0] = rng.uniform(-2, 2, B)  # one axis: omega x J omega = 0
    np.testing.assert_allclose(px4.rotor_thrusts(c, cmd, omega), ours.rotor_thrusts(c, cmd, omega), rtol=1e-12)


def test_gyro_filter_is_a_unit_gain_butterworth_at_its_cutoff():
    f = _Butterworth2(400.0, 40.0, (1, 3))
    t = np.arange(800) / 400.0
    y = np.array([f.apply(np.full((1, 3), np.sin(2 * np.pi * 40.0 * ti)))[0, 0] for ti in t])
    assert np.max(np.abs(y[400:])) == pytest.approx(1 / np.sqrt(2), rel=0.02)  # -3 dB at the cutoff
    g = _Butterworth2(400.0, 40.0, (1, 3))
    for _ in range(200):
        out = g.apply(np.full((1, 3), 2.0))
    np.testing.assert_allclose(out, 2.0, rtol=1e-9)  # unit DC gain


def _rate_step(loop, steps=25, rate=5.0):
    sim = Simulator(DRONE, load_track("hover"), 1, "nominal")
    if loop is not None:
        sim.use_rate_loop(loop)
    sim.set_state(np.arange(1), np.array([[0.0, 0.0, 5.0]]), np.array([[1.0, 0, 0, 0]]))
    a = np.array([[DRONE.gravity, rate, 0.0, 0.0]])
    trace = []
    for _ in range(steps):
        sim.step(a)
        trace.append(sim.state().omega[0, 0])
    return np.array(trace)


def test_px4_loop_step_response_overshoots_more_than_ours_and_still_settles():
    """The 40 Hz gyro filter's phase lag: the loop sees the rate late, keeps pushing, and overshoots more (ours
    5.48, PX4's 5.69 rad/s for a 5 rad/s roll step); both settle."""
    ours, px4 = _rate_step(None), _rate_step(PX4RateLoop())
    assert np.max(px4) > np.max(ours) + 0.1
    assert np.max(px4) < 1.5 * 5.0
    assert abs(px4[-1] - 5.0) < 0.05 * 5.0 and abs(ours[-1] - 5.0) < 0.05 * 5.0  # settled in 0.5 s
    unfiltered = _rate_step(PX4RateLoop(gyro_cutoff_hz=None, dgyro_cutoff_hz=None))
    np.testing.assert_allclose(unfiltered, ours, atol=1e-9)  # the same loop without the filter (1 axis: no gyro term)


def test_px4_integrator_is_limited_and_restored_exactly():
    loop = PX4RateLoop(I=(5.0, 5.0, 5.0))
    ctrl = PX4RateController(DRONE, 1, loop, 0.0025)
    for _ in range(400):  # a constant 1 rad/s error for 1 s: I x 1 x 1 = 5 >> the 0.3 limit
        ctrl.rotor_thrusts(np.array([9.81]), np.array([[1.0, -1.0, 1.0]]), np.zeros((1, 3)))
    np.testing.assert_allclose(ctrl.integral, [[0.3, -0.3, 0.3]])
    sim = Simulator(DRONE, load_track("hover"), 2, "realistic")
    sim.use_rate_loop(PX4RateLoop(I=(0.2, 0.2, 0.1), D=(0.003, 0.003, 0.0)))
    sim.set_state(np.arange(2), np.array([[0.0, 0.0, 5.0]] * 2), np.array([[1.0, 0, 0, 0]] * 2))
    a = np.array([[12.0, 3.0, -2.0, 1.0], [9.0, -4.0, 1.0, 0.0]])
    for _ in range(5):
        sim.step(a)
    snap = sim.snapshot()
    sim.step(a)
    after = sim.qvel.copy()
    sim.restore(snap)
    sim.step(a)
    np.testing.assert_array_equal(sim.qvel, after)


@pytest.mark.parametrize("bad,match", [(dict(P=(1.0, -1.0, 1.0)), "rate_loop.P"), (dict(gyro_cutoff_hz=250.0), "gyro"),
                                       (dict(hold=0), "hold"), (dict(int_lim=(0.3, 0.3)), "int_lim")])
def test_bad_px4_loop_settings_are_refused(bad, match):
    with pytest.raises(ConfigError, match=match):
        PX4RateLoop(**bad).validate()


def test_training_config_selects_the_px4_loop():
    from acmpc.build import make_env
    from acmpc.config import TrainConfig

    env = make_env(TrainConfig(track="hover", rate_loop="px4"), num_envs=2)
    assert isinstance(env.sim.ctrl, PX4RateController)
    env.reset(seed=0)
    obs, r, *_ = env.step(np.tile(env.hover_action, (2, 1)))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    with pytest.raises(ConfigError, match="rate_loop"):
        TrainConfig(rate_loop="betaflight").validate()
