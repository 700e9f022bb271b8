"""Mocap state you can trust (issue 37): non-finite frames and jumps never enter the filter, a stopped stream is
stale state at the control rate (the reader runs in its own thread), absurd finite states are flagged."""

import sys
import threading
import time
import types

import numpy as np
import pytest

from hil.mocap import MocapClient, MocapConfig, MocapFilter
from hil.safety import LAND, Envelope, SafetyMonitor
from hil.state import VehicleState

Q1 = np.array([1.0, 0, 0, 0])
CFG = MocapConfig(url="vicon://x", latency=0.0, pos_noise=0.001, accel_noise=5.0)


def _tracked(n=100):
    v = np.array([3.0, 0.0, 0.0])
    kf = MocapFilter(CFG)
    rng = np.random.default_rng(0)
    for k in range(n):  # 100 Hz
        assert kf.update(0.01 * k, np.array([0, 0, 1.0]) + v * 0.01 * k + rng.normal(0, 0.001, 3), Q1)
    return kf


def _same(a: VehicleState, b: VehicleState) -> None:
    assert a.t == b.t
    np.testing.assert_array_equal(a.p, b.p)
    np.testing.assert_array_equal(a.v, b.v)
    np.testing.assert_array_equal(a.q, b.q)


@pytest.mark.parametrize("p, q", [((np.nan, 0, 1), Q1), ((np.inf, 0, 1), Q1), ((0, 0, 1), (np.nan, 0, 0, 0)),
                                  ((0, 0, 1), (0.0, 0, 0, 0)), ((0, 0), Q1)])
def test_non_finite_frame_is_rejected_and_the_estimate_unchanged(p, q):
    kf = _tracked()
    before = kf.estimate(1.0)
    assert not kf.update(1.0, np.array(p, float), np.array(q, float))
    _same(kf.estimate(1.0), before)
    assert kf.rejected["nonfinite"] == 1
    for k in range(50):  # good frames afterwards: still finite and tracking
        assert kf.update(1.0 + 0.01 * k, np.array([3.0 * (1.0 + 0.01 * k), 0, 1.0]), Q1)
    s = kf.estimate(1.5)
    assert s.finite() and abs(s.v[0] - 3.0) < 0.1


@pytest.mark.parametrize("t, p", [(1.0, (1e300, 0, 1)), (1.0, (0, 0, -2e4)), (1e300, (0, 0, 1))])
def test_a_position_or_time_no_flight_has_is_rejected_before_the_filter(t, p):
    kf = _tracked()
    before = kf.estimate(1.0)
    with np.errstate(all="raise"):  # nothing overflows in the filter
        assert not kf.update(t, np.array(p, float), Q1)
    _same(kf.estimate(1.0), before)
    assert kf.rejected["implausible"] == 1
    fresh = MocapFilter(MocapConfig(url="vicon://x"))
    assert not fresh.update(t, np.array(p, float), Q1) and fresh.estimate(1.0) is None  # not a first frame either


def test_ten_metre_jump_is_rejected_not_176_m_per_s():
    kf = _tracked()
    before = kf.estimate(1.0)
    assert not kf.update(1.0, before.p + np.array([10.0, 0, 0]), Q1)
    _same(kf.estimate(1.0), before)
    assert kf.rejected["speed"] == 1 and np.linalg.norm(kf.estimate(1.0).v) < 4.0
    # a jump small enough for the speed limit but far outside the filter's uncertainty: the innovation gate
    assert not kf.update(1.0, before.p + np.array([0.3, 0, 0]), Q1)
    assert kf.rejected["innovation"] == 1
    assert kf.update(1.0, before.p + np.array([0.03, 0, 0]), Q1)  # the true next position passes


def test_persistent_jump_resets_the_filter_after_max_rejects():
    kf = _tracked()
    t = 1.0
    for _ in range(CFG.max_rejects):
        assert not kf.update(t, np.array([10.0, 10.0, 1.0]), Q1)
        t += 0.01
    assert kf.resets == 1 and kf.estimate(t) is None  # stale -> the envelope lands meanwhile
    assert kf.update(t, np.array([10.0, 10.0, 1.0]), Q1)
    np.testing.assert_allclose(kf.estimate(t).p, [10.0, 10.0, 1.0])


class FakeMocap:
    """motioncapture stand-in: ``waitForNextFrame`` blocks until the test releases a frame."""

    def __init__(self):
        self.frames: list[tuple] = []
        self.cv = threading.Condition()
        self.rigidBodies: dict = {}

    def push(self, p):
        with self.cv:
            self.frames.append(p)
            self.cv.notify()

    def waitForNextFrame(self):
        with self.cv:
            while not self.frames:
                self.cv.wait()
            p = self.frames.pop(0)
        rot = types.SimpleNamespace(w=1.0, x=0.0, y=0.0, z=0.0)
        self.rigidBodies = {"quad": types.SimpleNamespace(position=p, rotation=rot)}


def test_stopped_stream_does_not_block_the_tick_and_is_stale_within_the_limit(monkeypatch):
    fake = FakeMocap()
    monkeypatch.setitem(sys.modules, "motioncapture",
                        types.SimpleNamespace(connect=lambda backend, opts: fake))
    client = MocapClient(MocapConfig(url="vicon://10.0.0.1", latency=0.0))
    for k in range(5):
        fake.push((0.01 * k, 0.0, 1.0))
        time.sleep(0.01)
    time.sleep(0.05)
    assert client.poll() and client.frames == 5 and client.filter.accepted == 5
    fake.push((float("nan"), 0.0, 1.0))
    time.sleep(0.05)
    assert not client.poll() and client.filter.rejected["nonfinite"] == 1
    # the stream stops: every control tick still returns at once, and the state ages into stale_state
    env, period = Envelope(), 0.02
    mon, stale_at = SafetyMonitor(env), None
    t_last = client.filter.t
    for tick in range(12):
        t0 = time.perf_counter()
        client.poll()
        assert time.perf_counter() - t0 < 0.005
        now = t_last + (tick + 1) * period
        trig = mon.check(now, client.filter.estimate(now), True, 0.0, period, now)
        if trig is not None:
            stale_at = tick + 1
            assert trig.cause == "stale_state"
            break
    # the first tick at/past max_state_age (0.1 s = 5 ticks at 50 Hz), not whenever the stream returns
    assert stale_at in (5, 6)
    assert client.alive and client.health()["rejected"]["nonfinite"] == 1
    client.close()
    fake.push((0.0, 0.0, 1.0))  # lets the reader's wait return so it ends


@pytest.mark.parametrize("v, omega, q, what", [((1e6, 0, 0), (0, 0, 0), Q1, "speed"),
                                               ((61.0, 0, 0), (0, 0, 0), Q1, "speed"),
                                               ((0, 0, 0), (25.0, 0, 0), Q1, "body rates"),
                                               ((0, 0, 0), (0, 0, 9.0), Q1, "body rates"),
                                               ((0, 0, 0), (0, 0, 0), (2.0, 0, 0, 0), "quaternion")])
def test_finite_but_implausible_state_is_flagged(v, omega, q, what):
    s = VehicleState(t=10.0, p=np.array([0, 0, 2.0]), q=np.array(q, float), v=np.array(v, float),
                     omega=np.array(omega, float))
    trig = SafetyMonitor(Envelope()).check(10.0, s, True, 0.0, 0.02, 10.0)
    assert trig is not None and trig.cause == "implausible_state" and trig.action == LAND and what in trig.detail
    fast_ok = VehicleState(t=10.0, p=np.array([0, 0, 2.0]), q=Q1, v=np.array([30.0, 0, 0]),
                           omega=np.array([15.0, -15.0, 6.0]))
    assert SafetyMonitor(Envelope()).check(10.0, fast_ok, True, 0.0, 0.02, 10.0) is None


def test_envelope_rates_follow_the_drone():
    e = Envelope.for_track(np.zeros(3), np.ones(3), rate_limits=np.array([15.0, 15.0, 5.0]))
    assert e.max_omega == (30.0, 30.0, 10.0)
    assert Envelope.for_track(np.zeros(3), np.ones(3)).max_omega == Envelope().max_omega
