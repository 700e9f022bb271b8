"""The MAVLink links under attack and bad input: foreign senders, floods, NaN fields, truncated frames, fuzzing."""

import os
import socket
import threading
import time
from struct import error as struct_error

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil import px4_msgs
from hil.mavlink_io import MAV, MavCodec, MavLink
from hil.offboard import ArmRefused, Offboard
from hil.px4_bridge import BridgeConfig, Px4Bridge, SimWorld
from hil.state import VehicleState
from hil.testing import ScriptedPx4Offboard, ScriptedPx4Simulator
from quadrace.drone import load_drone
from quadrace.rotations import quat_from_yaw
from quadrace.sim import Simulator
from quadrace.track import load_track

DRONE = load_drone("4s")
TX = MavCodec(1, 1)
_S = VehicleState(t=0, p=np.array([0.0, 0.0, 1.0]), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3))
GOOD = [TX.encode(px4_msgs.gcs_heartbeat()), TX.encode(px4_msgs.odometry(5, _S)),
        TX.encode(MAV.MAVLink_statustext_message(4, b"Preflight Fail: test")),
        TX.encode(MAV.MAVLink_command_long_message(1, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float("nan"),
                                                   float("inf"), 0, 0, 0, 0, 0)),
        TX.encode(MAV.MAVLink_hil_actuator_controls_message(9, [0.5] * 16, 129, 1))]


@pytest.fixture
def pair():
    link = MavLink("udpin://127.0.0.1:0")
    peer = ScriptedPx4Offboard(link.port)
    peer.start()
    yield Offboard(link), peer
    peer.stop_flag.set()
    peer.join(2)
    link.close()


class Junk(threading.Thread):
    """Another process on the machine spraying the offboard port: random bytes, lone 0xFD bytes, STATUSTEXT
    floods and valid autopilot heartbeats claiming system 1 (200 Hz each)."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port, self.stop = port, threading.Event()
        codec = MavCodec(1, 1)
        hb = MAV.MAVLink_heartbeat_message(2, 12, 1 | 128, px4_msgs.px4_custom_mode(4, 6), 4, 3)  # "AUTO_LAND"
        self.grams = [b"\xfd", codec.encode(MAV.MAVLink_statustext_message(2, b"x" * 50)), codec.encode(hb)]
        self.sent = 0

    def run(self) -> None:
        rng = np.random.default_rng(0)
        while not self.stop.is_set():
            for g in self.grams + [rng.integers(0, 256, 64).astype(np.uint8).tobytes()]:
                self.sock.sendto(g, ("127.0.0.1", self.port))
                self.sent += 1
            time.sleep(0.005)


def test_junk_sender_diverts_no_setpoint_and_is_reported(pair):
    off, peer = pair
    assert off.connect(3.0).name == "AUTO_HOLD"
    junk = Junk(off.link.port)
    junk.start()
    try:
        off.stream_idle(1.1)
        off.arm()
        off.start_offboard()
        assert off.wait_mode(lambda m: m.offboard and m.armed, 2.0, keep_streaming=0.1)
        for _ in range(100):
            off.send_rates(np.array([0.1, 0.0, 0.0]), 0.3)
            off.pump(0.005)
    finally:
        junk.stop.set()
        junk.join(2)
    time.sleep(0.1)
    off.pump(0.05)
    peer_sp = len(peer.setpoints)
    assert junk.sent > 400
    assert peer_sp == off.setpoints_sent  # 0 setpoints diverted to the junk sender
    assert off.link.stats.foreign_datagrams > 400
    assert off.link.stats.foreign_senders == [f"127.0.0.1:{junk.sock.getsockname()[1]}"]
    assert off.tel.mode.name == "OFFBOARD"  # the forged AUTO_LAND heartbeats changed nothing
    junk.sock.close()


def test_heartbeat_from_another_component_does_not_change_the_mode(pair):
    off, peer = pair
    off.connect(3.0)
    fake = MAV.MAVLink_heartbeat_message(2, 12, 1 | 128, px4_msgs.px4_custom_mode(6), 4, 3)
    codec = MavCodec(1, 99)  # same system, another component
    for _ in range(20):
        peer.link.send_bytes(codec.encode(fake))
    for _ in range(10):
        off.pump(0.02)
    assert off.tel.mode.name == "AUTO_HOLD"


def test_statustext_flood_is_bounded_and_the_reason_still_arrives():
    link = MavLink("udpin://127.0.0.1:0")
    peer = ScriptedPx4Offboard(link.port, deny_arm="no heading reference")
    peer.start()
    off = Offboard(link)
    off.connect(3.0)
    for i in range(2000):
        peer.link.send(MAV.MAVLink_statustext_message(4, f"flood {i}".encode()))
    for _ in range(20):
        off.pump(0.01)
    assert off.tel.statustext_total > 150 and len(off.tel.statustext) <= 64  # (the socket buffer drops some)
    with pytest.raises(ArmRefused, match="no heading reference"):
        off.arm(retry_for=0.3)
    peer.stop_flag.set()
    peer.join(2)
    link.close()


def test_param_value_flood_only_keeps_requested_names(pair):
    off, peer = pair
    off.connect(3.0)
    for i in range(500):
        peer.link.send(MAV.MAVLink_param_value_message(f"JUNK_{i}".encode(), 1.0, 9, 500, i))
    for _ in range(20):
        off.pump(0.01)
    assert off.tel.params == {}
    assert off.read_param("MPC_THR_HOVER")[0] == pytest.approx(0.5)


def _bridge():
    sim = Simulator(DRONE, load_track("circle"), 1, "nominal")
    sim.set_state(np.array([0]), np.array([[0.0, 0.0, 0.03]]), quat_from_yaw(np.pi / 2)[None],
                  rotor_speed=np.zeros((1, 4)))
    return Px4Bridge(SimWorld(sim), BridgeConfig(port=0, realtime_factor=0.0, connect_timeout=5.0,
                                                  first_reply_timeout=5.0))


@pytest.mark.parametrize("p1,p2", [(float("nan"), 1.0), (float(MAV.MAVLINK_MSG_ID_HIL_STATE_QUATERNION), float("inf")),
                                   (float(MAV.MAVLINK_MSG_ID_HIL_STATE_QUATERNION), float("nan")),
                                   (float(MAV.MAVLINK_MSG_ID_HIL_STATE_QUATERNION), 3e38)])
def test_bridge_survives_nan_and_huge_command_fields(p1, p2):
    bridge = _bridge()
    msg = MavCodec(255, 190).decode(TX.encode(MAV.MAVLink_command_long_message(
        1, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, p1, p2, 0, 0, 0, 0, 0)))[0]
    assert bridge._handle(msg) is False
    assert 0 <= bridge._gt_interval_us <= 10_000_000
    assert bridge.stats.bad_fields + (bridge._gt_interval_us > 0) >= 1


def test_lockstep_continues_through_truncated_frames_before_every_reply():
    bridge = _bridge()
    bridge.listen()
    u_hover = DRONE.mass * DRONE.gravity / (4 * DRONE.thrust_max)
    # a frame header that claims 200 payload bytes, then PX4's real reply: the parser must not wait for the 200
    peer = ScriptedPx4Simulator(bridge.link.port, lambda m: (np.full(4, u_hover), True),
                                junk_before_reply=b"\xfd\xc8\x00\x00\x07\x01\x01")
    peer.start()
    assert bridge.link.wait_connected(5.0)
    v = bridge.world.truth().v
    for _ in range(100):
        v = bridge.step(v)
    peer.stop_flag.set()
    peer.join(2)
    bridge.link.close()
    assert bridge.stats.actuator_msgs == 100 and bridge.stats.missed_replies == 0
    assert bridge.link.stats.bad_msgs >= 99


def test_truncated_or_corrupt_frame_never_hides_the_next_good_one():
    rx = MavCodec(255, 190)
    for g in GOOD:
        for cut in range(1, len(g)):
            out = rx.decode(g[:cut] + g)
            assert out and out[-1].get_msgbuf() == g
        b = bytearray(g)
        b[len(b) // 2] ^= 0x5A
        assert rx.decode(bytes(b) + g)[-1].get_msgbuf() == g
    assert rx.decode(b"\xfd\x10") == [] and rx.decode(GOOD[0])[-1].get_msgbuf() == GOOD[0]  # across calls too


def test_mutated_frame_stream_never_raises_and_every_good_frame_after_garbage_decodes():
    """Random, truncated, bit-flipped and byte-replaced frames, each followed by a good one (20,000 messages in
    CI; the fuzz suite's budget QUADRACE_FUZZ_CASES where larger: ``make fuzz`` runs 100,000)."""
    n = max(20000, int(os.environ.get("QUADRACE_FUZZ_CASES", "0")))
    rng = np.random.default_rng(7)
    rx, lost = MavCodec(255, 190), 0
    for i in range(n // 2):
        f = bytearray(GOOD[i % len(GOOD)])
        kind = i % 4
        if kind == 0:
            f = f[: rng.integers(1, len(f))]
        elif kind == 1:
            f[rng.integers(0, len(f))] = rng.integers(0, 256)
        elif kind == 2:
            f = bytearray(rng.integers(0, 256, rng.integers(0, 300)).astype(np.uint8).tobytes())
        else:
            f[rng.integers(0, len(f))] ^= 1 << int(rng.integers(0, 8))
        g = GOOD[(i + 1) % len(GOOD)]
        out = rx.decode(bytes(f) + g)
        lost += not out or out[-1].get_msgbuf() != g
    assert lost == 0
    assert len(rx._buf) <= 280  # never more than one incomplete frame is kept


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(prefix=st.binary(max_size=400), which=st.integers(0, len(GOOD) - 1), split=st.integers(0, 700))
def test_fuzz_any_garbage_then_a_good_frame_in_any_chunking(prefix, which, split):
    g = GOOD[which]
    data = prefix + g
    rx = MavCodec(255, 190)
    out = rx.decode(data[:split]) + rx.decode(data[split:])
    assert out and out[-1].get_msgbuf() == g


_FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=32)
_MSGS = [
    lambda f, i: MAV.MAVLink_command_long_message(1, 1, i % 65536, 0, *f[:7]),
    lambda f, i: MAV.MAVLink_heartbeat_message(i % 30, 12, i % 256, i, 4, 3),
    lambda f, i: MAV.MAVLink_command_ack_message(i % 65536, i % 256, 0, 0, 255, 190),
    lambda f, i: MAV.MAVLink_param_value_message(b"MPC_THR_HOVER", f[0], i % 11, 100, 0),
    lambda f, i: MAV.MAVLink_statustext_message(i % 8, b"x" * (i % 50)),
    lambda f, i: MAV.MAVLink_attitude_target_message(i, 0, [f[0], f[1], f[2], f[3]], f[4], f[5], f[6], f[0]),
    lambda f, i: MAV.MAVLink_gps_global_origin_message(i, -i, i, 0),
    lambda f, i: MAV.MAVLink_extended_sys_state_message(i % 5, i % 5),
    lambda f, i: MAV.MAVLink_hil_actuator_controls_message(i, [f[k % 7] for k in range(16)], i, i % 256),
    lambda f, i: MAV.MAVLink_odometry_message(i, i % 30, i % 30, f[0], f[1], f[2], [f[3], f[4], f[5], f[6]],
                                              *f[:6], [0.0] * 21, [0.0] * 21, 0, i % 5, 0),
]


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.integers(0, len(_MSGS) - 1), fields=st.lists(_FLOATS, min_size=7, max_size=7),
       i=st.integers(0, 2**31 - 1))
def test_fuzz_message_handlers_never_raise(kind, fields, i):
    """Any decoded message with any field values (NaN, inf, huge, wrong enums) through the offboard client's and
    the lockstep bridge's handlers: dropped or applied, never an exception that would end the flight loop."""
    try:
        wire = MavCodec(1, 1).encode(_MSGS[kind](fields, i))
    except (OverflowError, ValueError, TypeError, struct_error):  # not encodable: cannot arrive on the wire either
        return
    msgs = MavCodec(255, 190).decode(wire)
    assert len(msgs) == 1
    off = Offboard(_NullLink())
    off._handle(msgs[0])
    assert len(off.tel.statustext) <= 64
    _fuzz_bridge()._handle(msgs[0])


class _NullLink:
    url = "null"

    def send(self, msg) -> None:
        pass

    def poll(self, timeout=0.0):
        return []


_BRIDGE = []


def _fuzz_bridge():
    if not _BRIDGE:
        _BRIDGE.append(_bridge())
    return _BRIDGE[0]
