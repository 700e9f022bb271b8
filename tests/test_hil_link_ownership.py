"""Who owns the links (issue 37): an early forged heartbeat, a second process on the port and a first TCP client
must not take the offboard or the simulator link; the sender's own finite / bound check."""

import socket
import threading
import time

import numpy as np
import pytest

from hil import px4_msgs
from hil.mavlink_io import MAV, LinkError, MavCodec, MavLink
from hil.offboard import Offboard, SecondAutopilot, UnsafeCommand, parse_peer
from hil.px4_bridge import BridgeConfig, Px4Bridge
from hil.testing import ScriptedPx4Offboard, ScriptedPx4Simulator
from quadrace import ConfigError


class FakeAutopilot(threading.Thread):
    """An unprivileged local process: sends PX4-looking heartbeats (system 1) at 50 Hz to the offboard port and
    counts what comes back to it."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr = self.sock.getsockname()
        self.port, self.stop = port, threading.Event()
        self.hb = MavCodec(1, 1).encode(MAV.MAVLink_heartbeat_message(2, 12, 1, px4_msgs.px4_custom_mode(4, 3), 4, 3))
        self.received = 0
        self.setpoints = 0

    def run(self) -> None:
        rx = MavCodec(1, 1)
        while not self.stop.is_set():
            self.sock.sendto(self.hb, ("127.0.0.1", self.port))
            end = time.monotonic() + 0.02
            while time.monotonic() < end:
                try:
                    data = self.sock.recv(65536)
                except BlockingIOError:
                    time.sleep(0.002)
                    continue
                self.received += 1
                self.setpoints += sum(m.get_type() == "SET_ATTITUDE_TARGET" for m in rx.decode(data))
                rx.reset()

    def close(self) -> None:
        self.stop.set()
        self.join(2)
        self.sock.close()


def _peer_addr(peer: ScriptedPx4Offboard) -> tuple[str, int]:
    for _ in range(200):
        port = peer.link._sock.getsockname()[1]
        if port:
            return "127.0.0.1", port
        time.sleep(0.01)
    raise AssertionError("scripted PX4 never sent")


@pytest.fixture
def attacked():
    """The fake autopilot starts beating 0.3 s before PX4 does (the hijack of issue 37)."""
    link = MavLink("udpin://127.0.0.1:0")
    fake = FakeAutopilot(link.port)
    fake.start()
    time.sleep(0.3)
    peer = ScriptedPx4Offboard(link.port)
    peer.start()
    yield link, fake, peer
    peer.stop_flag.set()
    peer.join(2)
    fake.close()
    link.close()


def test_early_fake_heartbeat_is_refused_not_adopted(attacked):
    link, fake, peer = attacked
    off = Offboard(link)
    with pytest.raises(SecondAutopilot, match=rf"first heard: system 1 at 127.0.0.1:{fake.addr[1]}") as err:
        off.connect(3.0)
    assert f"127.0.0.1:{_peer_addr(peer)[1]}" in str(err.value)  # both named
    assert link.locked_peer is None and off.peer_summary()["connected"] is False
    assert fake.setpoints == 0 and off.setpoints_sent == 0


def test_expected_peer_takes_px4_and_diverts_no_setpoint(attacked):
    link, fake, peer = attacked
    off = Offboard(link, expected_peer=f"localhost:{_peer_addr(peer)[1]}")
    assert off.connect(3.0).name == "AUTO_HOLD"
    for _ in range(101):
        off.send_rates(np.array([0.1, 0.0, 0.0]), 0.3)
        off.pump(0.002)
    time.sleep(0.1)
    assert len(peer.setpoints) == off.setpoints_sent == 101
    assert fake.setpoints == 0
    summary = off.peer_summary()
    assert summary["locked_peer"] == f"127.0.0.1:{_peer_addr(peer)[1]}"
    assert summary["ignored_autopilots"] == [f"system 1 at 127.0.0.1:{fake.addr[1]}"]
    assert summary["foreign_datagrams"] > 0 and summary["foreign_senders"] == [f"127.0.0.1:{fake.addr[1]}"]


def test_expected_sysid_ignores_other_systems():
    link = MavLink("udpin://127.0.0.1:0")
    peer = ScriptedPx4Offboard(link.port)
    peer.start()
    try:
        off = Offboard(link, expected_sysid=7, discovery_window=0.1)
        with pytest.raises(Exception, match=r"no autopilot heartbeat \(system 7\).*ignored: system 1 at"):
            off.connect(0.5)
        off = Offboard(link, expected_sysid=1, discovery_window=0.1)
        off.connect(3.0)
        assert off.peer_summary()["system"] == 1
    finally:
        peer.stop_flag.set()
        peer.join(2)
        link.close()


def test_second_process_cannot_bind_the_offboard_port():
    link = MavLink("udpin://127.0.0.1:0")
    thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    thief.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    with pytest.raises(OSError):
        thief.bind(("127.0.0.1", link.port))
    thief.close()
    with pytest.raises(LinkError, match="another process"):
        MavLink(f"udpin://127.0.0.1:{link.port}")
    link.close()


def test_parse_peer():
    assert parse_peer("127.0.0.1:14580") == ("127.0.0.1", 14580)
    for bad in ("14580", "host:", "h:99999", ":1"):
        with pytest.raises(ConfigError, match="bad autopilot address"):
            parse_peer(bad)


def test_sender_refuses_non_finite_and_clips(tmp_path):
    link = MavLink("udpin://127.0.0.1:0")
    rx = MavLink(f"udpout://127.0.0.1:{link.port}", 1, 1)
    rx.send(px4_msgs.gcs_heartbeat())
    link.poll(1.0)  # udpin now replies to rx
    off = Offboard(link)
    for rates, thrust in ((np.array([np.nan, 0, 0]), 0.5), (np.zeros(3), float("inf")), (np.zeros(2), 0.5)):
        with pytest.raises(UnsafeCommand, match="refusing setpoint"):
            off.send_rates(rates, thrust)
    assert off.setpoints_sent == 0 and off.setpoints_refused == 3
    off.rate_bounds = np.array([10.0, 10.0, 4.0])
    off.send_rates(np.array([1e6, -1e6, 50.0]), 7.0)
    msgs = [m for m in rx.poll(1.0) if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(msgs) == 1 and off.setpoints_clipped == 1
    m = msgs[0]
    assert (m.body_roll_rate, m.thrust) == (10.0, 1.0)  # FLU -> FRD: roll kept, pitch/yaw negated
    assert (m.body_pitch_rate, m.body_yaw_rate) == (10.0, -4.0)
    rx.close()
    link.close()


# ---------------------------------------------------------------------------------------- simulator port
def _client(port: int, payload: bytes | None) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    if payload:
        s.sendall(payload)
    return s


def test_simulator_slot_goes_to_px4_not_to_the_first_client():
    bridge = Px4Bridge.__new__(Px4Bridge)  # only the port: no world needed
    bridge.cfg, bridge.link = BridgeConfig(port=0), None
    link = bridge.listen()
    gcs_hb = MavCodec(1, 1).encode(px4_msgs.gcs_heartbeat())
    silent = _client(link.port, None)
    chatty = _client(link.port, gcs_hb * 8)  # valid MAVLink, but not PX4's greeting
    junk = _client(link.port, bytes(range(256)) * 20)
    peer = ScriptedPx4Simulator(link.port, lambda m: (np.zeros(4), False))
    time.sleep(0.2)
    peer.start()
    assert link.wait_connected(5.0)
    assert link.poll(1.0)[0].get_type() == "HEARTBEAT"  # the greeting is not lost
    summary = bridge.peer_summary()
    local = [s.getsockname()[1] for s in (silent, chatty, junk)]
    assert summary["peer"] is not None and int(summary["peer"].split(":")[1]) not in local
    assert summary["rejected_total"] == 3
    assert any("not the expected" in r and str(local[1]) in r for r in summary["rejected_clients"])
    for s in (silent, chatty, junk):
        s.close()
    peer.stop_flag.set()
    peer.join(2)
    link.close()


def test_simulator_refuses_non_loopback_clients(monkeypatch):
    import hil.mavlink_io as mio

    monkeypatch.setattr(mio, "_is_loopback", lambda host: False)  # as if the client came from the network
    link = MavLink("tcpin://127.0.0.1:0", accept=lambda m: True, loopback_only=True)
    c = _client(link.port, MavCodec(1, 1).encode(px4_msgs.gcs_heartbeat()))
    assert not link.wait_connected(0.3)
    assert link.rejected_total == 1 and "not on loopback" in link.rejected_clients[0]
    c.close()
    link.close()
