"""Offboard state machine (hil.offboard) against a scripted PX4 on loopback UDP; thrust mapping; parameters."""

import struct

import numpy as np
import pytest

from hil.mavlink_io import MavLink
from hil.offboard import ArmRefused, NoAutopilot, Offboard, OffboardError
from hil.px4_params import hover_thrust, normalized_thrust, px4_params_for, px4_torque_units
from hil.testing import ScriptedPx4Offboard
from quadrace.drone import load_drone

DRONE = load_drone("4s")


@pytest.fixture
def pair():
    link = MavLink("udpin://127.0.0.1:0")
    peers = []

    def make(**kw):
        peer = ScriptedPx4Offboard(link.port, **kw)
        peer.start()
        peers.append(peer)
        return Offboard(link), peer

    yield make
    for p in peers:
        p.stop_flag.set()
        p.join(2)
    link.close()


def test_thrust_model():
    assert hover_thrust(DRONE) == pytest.approx(0.752 * 9.81 / 34.0)
    assert normalized_thrust(DRONE.gravity, DRONE) == pytest.approx(hover_thrust(DRONE))
    assert normalized_thrust(1e3, DRONE) == 1.0 and normalized_thrust(-1.0, DRONE) == 0.0


def test_px4_params_geometry_and_safety():
    p = px4_params_for(DRONE, sitl=True)
    assert p["COM_OBL_RC_ACT"] == 5 and p["THR_MDL_FAC"] == 0.0  # Hold on offboard loss, then our Land
    assert p["CA_ROTOR0_PX"] == 0.075 and p["CA_ROTOR0_PY"] == 0.1  # front-right: FRD y = +0.10
    assert p["CA_ROTOR0_KM"] == pytest.approx(0.022) and p["CA_ROTOR2_KM"] == pytest.approx(-0.022)  # CCW +, CW -
    assert "CA_ROTOR0_PX" not in px4_params_for(DRONE, sitl=False)


def test_px4_rate_gains_match_training_loop():
    # PX4's normalized torque unit on our frame (allocator normalization; the flight ULog measured 1.80 / 0.748)
    unit = px4_torque_units(DRONE)
    assert unit == pytest.approx([2 * np.sqrt(2) * 8.5 * 0.075, 2 * np.sqrt(2) * 8.5 * 0.075, 4 * 8.5 * 0.022])
    p = px4_params_for(DRONE, sitl=True)
    for ax, name in enumerate(("ROLL", "PITCH", "YAW")):  # N m per rad/s = J rate_gain, as in training
        assert p[f"MC_{name}RATE_P"] * unit[ax] == pytest.approx(DRONE.inertia[ax] * DRONE.rate_gain[ax], rel=1e-3)
        assert p[f"MC_{name}RATE_I"] == p[f"MC_{name}RATE_D"] == p[f"MC_{name}RATE_FF"] == 0.0
        assert p[f"MC_{name}RATE_K"] == 1.0
    assert p["MC_YAW_TQ_CUTOFF"] == 0.0


def test_lost_parameter_messages_are_resent(pair):
    """The MAVLink parameter protocol over UDP: a request or a set that gets no answer is re-sent, so two lost
    requests and a lost set still read and set the value; a set counts only when PX4 echoes the new value."""
    off, peer = pair(lose_param_msgs=2)
    off.connect(3.0)
    assert off.read_param_value("MPC_THR_HOVER") == pytest.approx(0.5)  # answered on the 3rd request
    peer.lose_param_msgs = peer.param_msgs + 1  # the next message (set_param's PARAM_SET after its read) is lost
    off.set_param("MPC_THR_HOVER", 0.3, timeout=3.0)
    assert peer.params["MPC_THR_HOVER"][0] == pytest.approx(0.3)
    peer.lose_param_msgs = peer.param_msgs + 10_000  # PX4 gone: a clear error after the timeout, not a hang
    with pytest.raises(OffboardError, match="no PARAM_VALUE within 1.0 s"):
        off.read_param_value("MPC_THR_HOVER", timeout=1.0)
    assert peer.param_msgs >= 2 + 2 + 2  # re-sent every PARAM_RESEND_S


def test_full_sequence_stream_arm_offboard_land(pair):
    off, peer = pair()
    mode = off.connect(3.0)
    assert off.target_system == 1 and mode.name == "AUTO_HOLD"
    off.set_param("COM_OBL_RC_ACT", 4)
    assert peer.params["COM_OBL_RC_ACT"][1] == 6  # int param ...
    assert struct.unpack("<i", struct.pack("<f", peer.params["COM_OBL_RC_ACT"][0]))[0] == 4  # ... byte-wise encoded
    off.set_param("MPC_THR_HOVER", 0.217)
    assert peer.params["MPC_THR_HOVER"][0] == pytest.approx(0.217)
    off.stream_idle(1.1)
    off.arm()
    off.start_offboard()
    assert off.wait_mode(lambda m: m.offboard and m.armed, 2.0, keep_streaming=0.1)
    assert off.tel.estimate is not None and off.tel.estimate.p[2] == pytest.approx(1.0)  # NED -1 -> ENU +1
    sp = peer.setpoints[-1]
    assert sp.type_mask == 128 and sp.thrust == pytest.approx(0.1)
    off.land()
    assert off.wait_mode(lambda m: not m.armed, 3.0)


def test_offboard_refused_without_stream(pair):
    off, peer = pair(stream_needed=1.0)
    off.connect(3.0)
    off.arm()
    with pytest.raises(OffboardError, match="refused mode 6"):
        off.start_offboard()


def test_arm_refused_reports_px4_reason(pair):
    off, _ = pair(deny_arm="no heading reference")
    off.connect(3.0)
    with pytest.raises(ArmRefused, match="no heading reference"):
        off.arm(retry_for=0.5)


def test_stream_loss_triggers_px4_failsafe_land(pair):
    off, peer = pair(loss_s=0.3)
    off.connect(3.0)
    off.stream_idle(1.1)
    off.arm()
    off.start_offboard()
    assert off.wait_mode(lambda m: m.offboard, 2.0, keep_streaming=0.0)
    assert off.wait_mode(lambda m: m.name == "AUTO_LAND", 2.0)  # we stop streaming -> PX4 lands


def test_no_autopilot_times_out():
    link = MavLink("udpin://127.0.0.1:0")
    with pytest.raises(NoAutopilot, match="no autopilot heartbeat"):
        Offboard(link).connect(0.3)
    link.close()


def test_garbage_on_the_offboard_link_is_ignored(pair):
    off, peer = pair()
    rng = np.random.default_rng(3)
    for _ in range(50):
        peer.link.send_bytes(rng.integers(0, 256, 200).astype(np.uint8).tobytes())
    assert off.connect(3.0).name == "AUTO_HOLD"
    assert off.link.stats.bad_msgs > 0
