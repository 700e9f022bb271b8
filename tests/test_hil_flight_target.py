"""The flight-target protocol (hil.flight_target): PX4's Offboard and the in-process target both implement it, and the
flight loop flies a whole flight (take-off, race, brake, land, disarm on the ground) on the in-process one with no
sockets."""

import inspect
import socket

import numpy as np
import pytest

from hil.flight_config import PHASE_BRAKE, PHASE_LAND, PHASE_RACE, PHASE_TAKEOFF, FlightConfig
from hil.flight_target import FlightTarget, TargetError
from hil.offboard import Offboard
from hil.policy_runner import PolicyRunner
from hil.runtime import Flight
from hil.testing import InProcessTarget
from quadrace.drone import load_drone
from quadrace.track import load_track

DRONE = load_drone("4s")


def _protocol_members() -> dict[str, object]:
    """Name -> the protocol's declaration (a function, a property, or ``None`` for a plain attribute)."""
    members: dict[str, object] = {name: None for name in FlightTarget.__annotations__}
    for name, value in vars(FlightTarget).items():
        if not name.startswith("_") and (inspect.isfunction(value) or isinstance(value, property)):
            members[name] = value
    return members


def _signature_problems(name: str, declared, implemented) -> list[str]:
    """Why ``implemented`` cannot stand in for ``declared``: a parameter missing, renamed, of another kind, without
    the default the protocol gives it; an extra parameter without a default."""
    want = list(inspect.signature(declared).parameters.values())[1:]  # without self
    have = list(inspect.signature(implemented).parameters.values())[1:]
    problems = []
    for i, p in enumerate(want):
        q = have[i] if i < len(have) else None
        if q is None or q.name != p.name or q.kind != p.kind:
            problems.append(f"{name}: parameter {i} should be {p}, is {q}")
        elif p.default is not inspect.Parameter.empty and q.default is inspect.Parameter.empty:
            problems.append(f"{name}: {p.name} needs a default")
    for q in have[len(want):]:
        if q.default is inspect.Parameter.empty and q.kind not in (q.VAR_POSITIONAL, q.VAR_KEYWORD):
            problems.append(f"{name}: extra parameter {q.name} without a default")
    return problems


@pytest.mark.parametrize("make", [lambda: Offboard(None), lambda: InProcessTarget(DRONE)],
                         ids=["Offboard", "InProcessTarget"])
def test_implementations_satisfy_the_protocol(make):
    target = make()
    members = _protocol_members()
    assert {"connect", "arm", "disarm", "start_offboard", "send_rates", "estimate", "mode", "read_param_value",
            "set_param", "request_streams", "request_origin", "hold", "land", "clock"} <= set(members)
    problems = []
    for name, declared in members.items():
        impl = getattr(type(target), name, None)
        if declared is None or isinstance(declared, property):  # an attribute or a read-only property
            if not hasattr(target, name):
                problems.append(f"{name}: missing")
            elif declared is None and not callable(getattr(target, name)):
                problems.append(f"{name}: not callable")
        elif not inspect.isfunction(impl):
            problems.append(f"{name}: not a method")
        else:
            problems += _signature_problems(name, declared, impl)
    assert problems == []
    assert isinstance(target, FlightTarget)


def _hover_flight(tmp_path, **cfg):
    track = load_track("hover")
    policy = PolicyRunner("builtin:hover", DRONE, track)
    start = policy.task.start_centre()
    target = InProcessTarget(DRONE, start=(start[0], start[1]), yaw=track.start_yaw)
    out = tmp_path / "f"
    out.mkdir()
    flight = Flight(FlightConfig(hil="px4-sitl", out=str(out), **cfg), DRONE, track, policy, echo=lambda _: None)
    flight.sim_clock = target.clock  # lap times on the simulated clock too
    return flight, target


@pytest.fixture
def no_sockets(monkeypatch, tmp_path):
    monkeypatch.setenv("QUADRACE_STATE_DIR", str(tmp_path / "state"))

    def refuse(*args, **kwargs):
        raise AssertionError("the in-process flight opened a socket")

    monkeypatch.setattr(socket.socket, "__init__", refuse)  # the class stays (ssl subclasses it on import)


def test_a_whole_flight_on_the_in_process_target(tmp_path, no_sockets):
    """Take-off to the hover point, the race phase (5 s hold), brake, descend, the target's Land, disarmed on the
    ground by its land detector; the parameters the flight set are put back."""
    flight, target = _hover_flight(tmp_path)
    before = dict(target.params)
    r = flight.run(target)
    phases = {int(row[1]) for row in flight.log.rows}
    assert {PHASE_TAKEOFF, PHASE_RACE, PHASE_BRAKE, PHASE_LAND} <= phases
    assert r.trigger is None and r.landed and not target.armed and target.p[2] == 0.0
    assert 4.5 < target.max_altitude < 5.5 and r.hold_error_m["max"] < 0.1
    assert r.hover_thrust == pytest.approx(r.hover_thrust_theory, abs=0.01)
    assert target.modes == ["OFFBOARD", "AUTO_LAND"]
    assert target.commands == ["arm", "offboard", "land", "disarmed by land detector"]  # never a disarm command
    assert r.setpoints_sent == target.setpoints_sent > 50 * 10
    assert {k: target.params[k] for k in before} == before and "COM_OBL_RC_ACT" in r.params_restored


def test_a_cut_setpoint_stream_holds_then_lands_the_in_process_target(tmp_path, no_sockets):
    """The race-end logic through the protocol: setpoints cut in the race phase -> the target's offboard-loss
    failsafe (the flight's COM_OBL_RC_ACT 5) holds it -> the flight sees the target took over and commands no
    setpoint; once the target's estimate says it has stopped, Land; disarmed on the ground by its land detector."""
    flight, target = _hover_flight(tmp_path, force_ending=("link", 1.0))
    r = flight.run(target)
    assert r.trigger.startswith("px4_mode") and r.landed and not target.armed and target.p[2] == 0.0
    assert target.modes == ["OFFBOARD", "AUTO_HOLD", "AUTO_LAND"]
    assert target.commands == ["arm", "offboard", "land", "disarmed by land detector"]
    assert any("AUTO_HOLD: stopped at" in n for n in r.notes)


def test_the_autopilot_s_own_land_is_left_alone(tmp_path, no_sockets, monkeypatch):
    """With Land as the offboard-loss action the flight commands nothing after the takeover: no Land of its own,
    the autopilot lands and disarms."""
    import hil.runtime

    real = hil.runtime.px4_params_for
    monkeypatch.setattr(hil.runtime, "px4_params_for", lambda *a, **k: {**real(*a, **k), "COM_OBL_RC_ACT": 4})
    flight, target = _hover_flight(tmp_path, force_ending=("link", 1.0))
    r = flight.run(target)
    assert r.landed and target.modes == ["OFFBOARD", "AUTO_LAND"]
    assert target.commands == ["arm", "offboard", "disarmed by land detector"]


def test_the_in_process_target_keeps_the_autopilot_rules():
    t = InProcessTarget(DRONE, deny_arm="no heading")
    t.connect()
    with pytest.raises(TargetError, match="no heading"):
        t.arm(retry_for=0.0)
    assert t.status_texts() == ["Preflight Fail: no heading"]
    t.deny_arm = None
    t.arm()
    with pytest.raises(TargetError, match="no setpoint stream"):
        t.start_offboard()  # OFFBOARD needs >= 1 s of setpoints first
    t.request_streams()
    t.stream_idle(1.1, thrust=0.4)  # c = 0.4 * 34 / 0.752 = 18 m/s^2: it climbs
    t.start_offboard()
    assert t.wait_mode(lambda m: m.offboard and m.armed, 1.0, keep_streaming=0.4)
    t.stream_idle(0.5, thrust=0.4)
    assert t.estimate().p[2] > 0.5 and t.mode().on_ground is False
    assert t.disarm() is False and t.armed  # no disarm in the air unless forced
    t.pump(0.6)  # the stream stops: offboard loss -> Land -> disarmed after touchdown
    assert t.mode().landing
    assert t.wait_mode(lambda m: not m.armed, 20.0) and t.mode().on_ground
    with pytest.raises(TargetError, match="refusing setpoint"):
        t.send_rates(np.array([np.nan, 0.0, 0.0]), 0.5)
