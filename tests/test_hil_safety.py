"""Every envelope trigger (hil.safety) and the mocap Kalman filter."""

import numpy as np
import pytest

from hil.mocap import MocapConfig, MocapFilter, parse_mocap_url
from hil.safety import HOLD, LAND, Envelope, SafetyMonitor
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.rotations import quat_from_axis_angle

P = 0.02


def _s(p=(0, 0, 2.0), q=(1.0, 0, 0, 0), t=10.0):
    return VehicleState(t=t, p=np.array(p, float), q=np.array(q, float), v=np.zeros(3))


def _check(state, airborne=True, lateness=0.0, last_rx=10.0, now=10.0, **kw):
    return SafetyMonitor(Envelope()).check(now, state, airborne, lateness, P, last_rx, **kw)


def test_nominal_state_passes():
    assert _check(_s()) is None


@pytest.mark.parametrize("state, kw, cause, action", [
    (None, {}, "no_state", LAND),
    (_s(p=(np.nan, 0, 1)), {}, "nan", LAND),
    (_s(t=9.85), {}, "stale_state", LAND),  # 150 ms old mocap
    (_s(), {"last_rx": 9.0}, "link_lost", LAND),
    (_s(p=(20.0, 0, 2)), {}, "geofence", HOLD),
    (_s(p=(0, 0, 9.0)), {}, "geofence", HOLD),
    (_s(q=quat_from_axis_angle(np.array([1.0, 0, 0]), np.radians(85))), {}, "tilt", LAND),
    (_s(p=(0, 0, 0.1)), {}, "min_altitude", HOLD),
    (_s(), {"action": np.array([np.nan, 0, 0, 0])}, "nan", LAND),
    (_s(), {"solver_ok": False}, "solver", LAND),
    (_s(), {"lateness": 0.1}, "overrun", LAND),
])
def test_each_trigger(state, kw, cause, action):
    trig = _check(state, **kw)
    assert trig is not None and trig.cause == cause and trig.action == action
    assert cause in str(trig)


def test_min_altitude_only_when_airborne_and_consecutive_overruns():
    assert _check(_s(p=(0, 0, 0.1)), airborne=False) is None
    mon = SafetyMonitor(Envelope(max_overruns=3))
    results = [mon.check(10.0, _s(), True, 0.015, P, 10.0) for _ in range(3)]
    assert results[0] is None and results[1] is None and results[2].cause == "overrun"
    assert mon.check(10.0, _s(), True, 0.0, P, 10.0) is None  # counter resets on a punctual tick


def test_envelope_from_track_box():
    e = Envelope.for_track(np.array([-12, -12, 0.0]), np.array([12, 12, 6.0]), margin=1.0)
    assert e.box_min == (-13.0, -13.0, -1.0) and e.box_max == (13.0, 13.0, 7.0)


def test_mocap_filter_estimates_velocity_and_compensates_latency():
    kf = MocapFilter(MocapConfig(url="vicon://x", latency=0.02, pos_noise=0.001, accel_noise=1.0))
    rng = np.random.default_rng(0)
    v_true = np.array([2.0, -1.0, 0.5])
    for k in range(100):  # 100 Hz mocap
        t = 0.01 * k
        kf.update(t, v_true * t + rng.normal(0, 0.001, 3), np.array([1.0, 0, 0, 0]))
    s = kf.estimate(now=0.99 + 0.01)
    np.testing.assert_allclose(s.v, v_true, atol=0.05)
    np.testing.assert_allclose(s.p, v_true * (1.0 + 0.02), atol=0.01)  # predicted to now + latency
    assert s.t == pytest.approx(0.99)  # staleness is judged on the sample time


def test_mocap_url_and_missing_package():
    assert parse_mocap_url("vicon://10.0.0.1") == ("vicon", "10.0.0.1")
    with pytest.raises(ConfigError, match="BACKEND://HOST"):
        parse_mocap_url("kinect://x")
    pytest.importorskip("pytest")
    try:
        import motioncapture  # noqa: F401
    except ImportError:
        from hil.mocap import MocapClient

        with pytest.raises(ConfigError, match="pip install motioncapture"):
            MocapClient(MocapConfig(url="vicon://127.0.0.1"))
