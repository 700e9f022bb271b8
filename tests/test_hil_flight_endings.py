"""What a flight leaves behind on the vehicle and how it ends: PX4 parameters put back (hil.param_journal), never a
disarm in the air, limits from the policy's flight envelope, the track check, gate clearance, forced endings."""

import json
import struct

import numpy as np
import pytest

from hil.flight_config import FlightConfig
from hil.flight_target import TargetMode
from hil.mavlink_io import MavLink
from hil.offboard import Offboard
from hil.param_journal import ParamChange, ParamJournal, apply_changes, plan_changes, restore
from hil.policy_runner import PolicyRunner
from hil.px4_params import px4_params_for
from hil.runtime import Flight
from hil.testing import ScriptedPx4Offboard
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.track import load_track

DRONE = load_drone("4s")


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    d = tmp_path / "state"
    monkeypatch.setenv("QUADRACE_STATE_DIR", str(d))
    return d


# ---------------------------------------------------------------- the journal on its own
def test_journal_is_written_before_each_change_and_restore_puts_everything_back():
    vehicle = {"A": 1.0, "B": 2.0, "C": 3.0}
    j = ParamJournal("px4-sitl", 1)
    seen_on_disk = []

    def write(name, value):
        seen_on_disk.append(json.loads(j.path.read_text())["params"].get(name))  # the old value is already saved
        vehicle[name] = value

    changes = plan_changes({"A": 1.0, "B": 5.0, "C": 7}, vehicle.__getitem__)
    assert [c.name for c in changes] == ["B", "C"]  # A already has its value: nothing to change
    apply_changes(changes, j, write)
    assert seen_on_disk == [2.0, 3.0] and vehicle == {"A": 1.0, "B": 5.0, "C": 7.0}
    assert ParamJournal.load("px4-sitl", 1).params == {"B": 2.0, "C": 3.0}
    assert restore(j, vehicle.__setitem__, vehicle.__getitem__) == []
    assert vehicle == {"A": 1.0, "B": 2.0, "C": 3.0} and not j.path.exists()


def test_a_parameter_that_does_not_take_keeps_the_file():
    vehicle = {"B": 5.0}
    j = ParamJournal("real", 7, {"B": 2.0})
    j.write()
    failed = restore(j, lambda n, v: None, vehicle.__getitem__)  # the write is lost: B still reads 5
    assert failed == ["B"] and j.path.exists()


@pytest.mark.parametrize("text", ["not json", '{"target": "px4-sitl", "system": 1}',
                                  '{"target": "real", "system": 1, "params": {}}',
                                  '{"target": "px4-sitl", "system": 1, "params": {"A": "x"}}'])
def test_a_malformed_restore_file_is_refused_naming_it(state_dir, text):
    state_dir.mkdir(parents=True, exist_ok=True)
    path = state_dir / "px4_params_px4-sitl_1.json"
    path.write_text(text)
    with pytest.raises(ConfigError, match="px4_params_px4-sitl_1.json"):
        ParamJournal.load("px4-sitl", 1)


def test_a_real_vehicle_gets_only_the_offboard_loss_failsafe():
    real = px4_params_for(DRONE, sitl=False, real=True)
    assert real == {"COM_OBL_RC_ACT": 4, "COM_OF_LOSS_T": 0.5, "MPC_JERK_AUTO": 80.0, "MPC_ACC_HOR": 15.0,
                    "MPC_JERK_MAX": 80.0, "MPC_ACC_HOR_MAX": 15.0}  # RC, data-link loss and hover thrust untouched
    sitl = px4_params_for(DRONE, sitl=True)
    assert sitl["COM_RC_IN_MODE"] == 4 and sitl["COM_OF_LOSS_T"] == 0.1  # lockstep: PX4 takes over in 0.1 s
    assert sitl["MC_AIRMODE"] == 1  # torque at zero collective, as the world's allocation gives it
    assert "MC_AIRMODE" not in px4_params_for(DRONE, sitl=False)  # SIH keeps its own airframe


# ---------------------------------------------------------------- a flight against a scripted PX4
@pytest.fixture
def px4():
    link = MavLink("udpin://127.0.0.1:0")
    peer = ScriptedPx4Offboard(link.port)
    peer.start()
    yield link, peer
    peer.stop_flag.set()
    peer.join(2)
    link.close()


def _hover_flight(tmp_path, **kw):
    track = load_track("hover")
    cfg = FlightConfig(hil="px4-sitl", out=str(tmp_path / "f"), connect_timeout=5.0, **kw)
    return Flight(cfg, DRONE, track, PolicyRunner("builtin:hover", DRONE, track), echo=lambda _: None,
                  confirm=lambda _: True)


def test_dry_run_changes_no_parameter(tmp_path, px4):
    link, peer = px4
    before = dict(peer.params)
    flight = _hover_flight(tmp_path, dry_run=True)
    flight.run(Offboard(link))
    assert peer.params == before and all(s.thrust == 0.0 for s in peer.setpoints)
    assert any(c.name == "COM_OBL_RC_ACT" for c in flight.param_changes)  # shown on the checklist, not applied
    assert "COM_OBL_RC_ACT 0 -> 5" in flight._checklist()
    assert not list(tmp_path.glob("state/*.json"))  # no restore file: nothing to restore


def test_flight_puts_back_what_it_changed(tmp_path, px4):
    link, peer = px4
    flight = _hover_flight(tmp_path)
    flight.target = Offboard(link)
    flight.target.connect(5.0)
    flight._plan_params()
    apply_changes(flight.param_changes, flight.journal, flight.target.set_param)
    read = flight.target.read_param_value
    assert read("COM_OBL_RC_ACT") == 5 and flight.journal.path.exists()
    flight._restore_params()
    assert read("COM_OBL_RC_ACT") == 0 and read("MPC_THR_HOVER") == pytest.approx(0.5)
    assert not flight.journal.path.exists() and "COM_OBL_RC_ACT" in flight.result.params_restored


def test_a_killed_flights_journal_is_applied_by_the_next_flight(tmp_path, px4):
    link, peer = px4
    peer.params["COM_OBL_RC_ACT"] = (struct.unpack("<f", struct.pack("<i", 4))[0], 6)  # the killed flight's value
    ParamJournal("px4-sitl", 1, {"COM_OBL_RC_ACT": 0.0}).write()
    flight = _hover_flight(tmp_path)
    flight.target = Offboard(link)
    flight.target.connect(5.0)
    flight._plan_params()
    assert flight.target.read_param_value("COM_OBL_RC_ACT") == 0  # put back before this flight read anything
    assert [c for c in flight.param_changes if c.name == "COM_OBL_RC_ACT"][0].old == 0.0
    assert not ParamJournal("px4-sitl", 1).path.exists()


# ---------------------------------------------------------------- no disarm in the air
class _AirborneTarget:
    """An autopilot that stays armed: in the air (landed_state 2) or on the ground (1)."""

    def __init__(self, landed_state):
        self.landed_state = landed_state
        self.disarms, self.lands = 0, 0

    def mode(self):
        return TargetMode(armed=True, offboard=False, landing=True, on_ground=self.landed_state == 1, name="LAND")

    def wait_mode(self, pred, timeout, **kw):
        return self.disarms > 0

    def disarm(self, force=False):
        self.disarms += 1

    def land(self):
        self.lands += 1

    def pump(self, t):
        pass


@pytest.mark.parametrize("landed_state,disarmed", [(2, False), (1, True)])
def test_never_disarms_in_the_air(tmp_path, monkeypatch, landed_state, disarmed):
    import hil.runtime as rt

    monkeypatch.setattr(rt, "LAND_PATIENCE_S", 0.3)
    flight = _hover_flight(tmp_path)
    flight.target = _AirborneTarget(landed_state)
    assert flight._wait_disarmed(0.0) is disarmed
    assert flight.target.disarms == int(disarmed)  # in the air: Land again, never a disarm
    assert landed_state == 1 or flight.target.lands >= 1


# ---------------------------------------------------------------- limits, track, clearance, forced endings
def test_limits_come_from_the_shipped_card_envelope():
    from hil.flight_envelope import envelope_for_policy, limits_from_envelope

    env, where = envelope_for_policy("circle_acmpc_transfer", echo=lambda _: None)
    assert where.startswith("card") and env.episodes == 16 and 60.0 < env.max_tilt_deg < 150.0
    lim = limits_from_envelope(env, where)
    assert lim.max_tilt_deg == np.ceil(env.max_tilt_deg + 25.0) and lim.max_tilt_deg > 80.0
    assert lim.max_speed == pytest.approx(round(env.max_speed * 1.25 + 2.0, 1))


def test_a_policy_that_inverts_gets_no_tilt_limit():
    from hil.flight_envelope import FlightEnvelope, limits_from_envelope

    env = FlightEnvelope(160.0, (10.0, 10.0, 3.0), 18.0, 0.3, 0.4, 15.0, 16, 1.0, "realistic", 0)
    assert limits_from_envelope(env, "x").max_tilt_deg == 180.0


def test_a_malformed_envelope_is_refused_naming_the_field():
    from hil.flight_envelope import FlightEnvelope

    with pytest.raises(ConfigError, match="envelope.max_speed"):
        FlightEnvelope.from_dict({"max_tilt_deg": 90, "max_rate": [1, 2, 3], "max_speed": float("nan"),
                                  "min_clearance": 0.3, "mean_clearance": 0.4, "stopping_distance": 10,
                                  "episodes": 16, "success_rate": 1.0, "model": "realistic", "seed": 0}, "c.json")
    with pytest.raises(ConfigError, match="incomplete"):
        FlightEnvelope.from_dict({"max_tilt_deg": 90}, "c.json")


def test_a_policy_is_refused_on_a_track_it_was_not_trained_for():
    from hil.fly import check_policy_track

    circle, splits = load_track("circle"), load_track("splits")
    pol = PolicyRunner("circle_acmpc_transfer", DRONE, circle)
    check_policy_track(pol, circle, allow_other=False)
    with pytest.raises(ConfigError, match="trained on track 'circle'"):
        check_policy_track(pol, splits, allow_other=False)
    check_policy_track(pol, splits, allow_other=True)


def test_clearance_is_the_distance_to_the_openings_edge():
    track = load_track("circle")
    c, R, half = track.gate_pos[0], track.gate_rot[0], 0.5 * track.gate_size[0]
    # through the gate 0.2 m right of centre (gate y axis) and 0.1 m up: 0.2 m nearer the side edge
    a = c + R @ np.array([-0.1, 0.2, 0.1])
    b = c + R @ np.array([0.1, 0.2, 0.1])
    clear = track.crossing_clearance(np.array([0]), a[None], b[None])
    assert clear[0] == pytest.approx(half - 0.2)
    assert np.isnan(track.crossing_clearance(np.array([0]), b[None], a[None])[0])  # backwards: no crossing
    outside = track.crossing_clearance(np.array([0]), (c + R @ np.array([-0.1, half + 0.1, 0]))[None],
                                       (c + R @ np.array([0.1, half + 0.1, 0]))[None])
    assert outside[0] == pytest.approx(-0.1)


@pytest.mark.parametrize("text,ok", [("tilt@2", ("tilt", 2.0)), ("link@0.5", ("link", 0.5)), ("fence@x", None),
                                     ("boom@1", None), ("abort@-1", None), ("abort@nan", None)])
def test_forced_ending_spec(text, ok):
    from hil.fly import parse_force_ending

    if ok is None:
        with pytest.raises(ConfigError, match="--force-ending"):
            parse_force_ending(text)
    else:
        assert parse_force_ending(text) == ok


def test_param_change_reads_as_old_to_new():
    assert str(ParamChange("COM_OBL_RC_ACT", 0.0, 4.0)) == "COM_OBL_RC_ACT 0 -> 4"


@pytest.mark.parametrize("name,warned", [("circle_acmpc_transfer", True), ("circle_acmpc_estimate", False)])
def test_fly_warns_about_a_policy_that_passes_gates_closer_than_0_3_m(name, warned):
    """circle_acmpc_transfer's card: 0.22 m to the frame (EKF2's error hits it on PX4); circle_acmpc_estimate's:
    0.30 m (trained through an estimator drift)."""
    from hil.fly import FlyArgs, race_limits
    from hil.policy_runner import PolicyRunner
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    said = []
    race_limits(FlyArgs(hil="px4-sitl"), PolicyRunner(name, load_drone("4s"), load_track("circle")), said.append)
    assert any("closer" in m or "m from the frame" in m for m in said) == warned
