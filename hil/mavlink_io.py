"""MAVLink 2 transport: one small socket wrapper used by both PX4 links (simulator TCP 4560, offboard UDP 14540).

Why not ``mavutil.mavlink_connection``: we need a TCP *server* (PX4 is the simulator's TCP client), non-blocking
polls with a deadline, counters of garbage bytes, and a parser that never raises on bad input. pymavlink's
generated ``common`` dialect (MAVLink 2, with extension fields such as ``HIL_SENSOR.id``) does the encoding.

URLs: ``tcpin://host:port`` (listen, accept one peer), ``tcp://host:port`` (connect), ``udpin://host:port``
(bind; reply to whoever spoke last), ``udpout://host:port`` (send to), ``serial:///dev/ttyACM0:921600``.
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from quadrace import ConfigError

MAV = mavlink2  # the dialect module: enums (MAV_CMD_*, MAV_FRAME_*) and message classes
GCS_SYSTEM_ID, GCS_COMPONENT_ID = 255, 190  # MAV_COMP_ID_MISSIONPLANNER; PX4 treats it as a GCS
SIM_SYSTEM_ID, SIM_COMPONENT_ID = 1, 51  # what jMAVSim/Gazebo use on the simulator link


class LinkError(RuntimeError):
    """The link could not be opened or the peer went away."""


@dataclass
class LinkStats:
    rx_msgs: int = 0
    tx_msgs: int = 0
    rx_bytes: int = 0
    bad_msgs: int = 0  # frames pymavlink rejected (bad CRC, unknown id, truncated garbage)


class MavCodec:
    """Stateful MAVLink 2 encoder/decoder. ``decode`` never raises: bad bytes are counted and skipped."""

    def __init__(self, system_id: int, component_id: int):
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True  # garbage -> MAVLink_bad_data objects instead of exceptions
        self.stats = LinkStats()

    def encode(self, msg: Any) -> bytes:
        self.stats.tx_msgs += 1
        return msg.pack(self.mav)

    def decode(self, data: bytes) -> list[Any]:
        """Feed raw bytes; return complete good messages (a partial frame stays buffered for the next call)."""
        self.stats.rx_bytes += len(data)
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises a few odd errors (struct, index) on crafted frames; drop and resync
            self.stats.bad_msgs += 1
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return []
        good = []
        for m in msgs:
            if m.get_type() in ("BAD_DATA", "UNKNOWN"):
                self.stats.bad_msgs += 1
            else:
                good.append(m)
        self.stats.rx_msgs += len(good)
        return good


def _parse_url(url: str) -> tuple[str, str, int]:
    try:
        scheme, rest = url.split("://", 1)
        host, port = rest.rsplit(":", 1)
        return scheme, host or "0.0.0.0", int(port)
    except ValueError:
        raise ConfigError(
            f"bad MAVLink URL {url!r}: expected tcpin://host:port, tcp://host:port, udpin://host:port, "
            "udpout://host:port or serial:///dev/ttyX:baud"
        ) from None


class MavLink:
    """One MAVLink peer over TCP, UDP or serial. ``poll`` returns decoded messages; ``send`` encodes one."""

    def __init__(self, url: str, system_id: int = GCS_SYSTEM_ID, component_id: int = GCS_COMPONENT_ID,
                 connect_timeout: float = 5.0):
        self.url = url
        self.codec = MavCodec(system_id, component_id)
        self._sock: socket.socket | None = None
        self._serial: Any = None
        self._peer: tuple[str, int] | None = None
        self._server: socket.socket | None = None
        scheme, host, port = _parse_url(url)
        self.scheme = scheme
        if scheme == "tcpin":
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                srv.bind((host, port))
            except OSError as exc:
                srv.close()
                raise LinkError(f"cannot listen on {host}:{port}: {exc}") from None
            srv.listen(1)
            self._server = srv  # the peer is accepted by wait_connected() or the first poll()
        elif scheme == "tcp":
            try:
                self._sock = socket.create_connection((host, port), timeout=connect_timeout)
            except OSError as exc:
                raise LinkError(f"cannot connect to {host}:{port}: {exc}") from None
        elif scheme in ("udpin", "udp"):
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self._sock.bind((host, port))
            except OSError as exc:
                raise LinkError(f"cannot bind UDP {host}:{port}: {exc}") from None
        elif scheme == "udpout":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._peer = (host, port)
        elif scheme == "serial":
            self._open_serial(url)
        else:
            raise ConfigError(f"unknown MAVLink URL scheme {scheme!r} in {url!r}")
        if self._sock is not None:
            self._configure(self._sock)

    @staticmethod
    def _configure(sock: socket.socket) -> None:
        sock.setblocking(False)
        if sock.type == socket.SOCK_STREAM:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # lockstep: one small message per step

    @property
    def port(self) -> int:
        """Local port (useful with port 0 in tests)."""
        sock = self._server if self._server is not None else self._sock
        return sock.getsockname()[1]

    @property
    def connected(self) -> bool:
        return self._sock is not None or self._serial is not None

    def wait_connected(self, timeout: float) -> bool:
        """tcpin: accept one peer within ``timeout`` s. Other schemes are connected once open."""
        if self.connected:
            return True
        ready, _, _ = select.select([self._server], [], [], max(timeout, 0.0))
        if not ready:
            return False
        self._sock, self._peer = self._server.accept()
        self._configure(self._sock)
        self._server.close()
        self._server = None
        return True

    def _open_serial(self, url: str) -> None:
        path, _, baud = url[len("serial://"):].rpartition(":")
        try:
            import serial  # pyserial: only needed for a real flight controller on USB/UART
        except ImportError:
            raise ConfigError("serial links need pyserial: pip install pyserial") from None
        try:
            self._serial = serial.Serial(path, int(baud), timeout=0)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open {path} at {baud} baud: {exc}") from None

    @property
    def stats(self) -> LinkStats:
        return self.codec.stats

    def send(self, msg: Any) -> None:
        data = self.codec.encode(msg)
        self.send_bytes(data)

    def send_bytes(self, data: bytes) -> None:
        if not self.connected:
            return  # tcpin before the peer arrived: nothing to send to
        try:
            if self._serial is not None:
                self._serial.write(data)
            elif self._sock.type == socket.SOCK_STREAM:
                self._sock.setblocking(True)
                self._sock.sendall(data)
                self._sock.setblocking(False)
            elif self._peer is not None:
                self._sock.sendto(data, self._peer)
            # udpin with no peer yet: nobody to talk to, drop (like mavutil)
        except OSError as exc:
            raise LinkError(f"{self.url}: send failed: {exc}") from None

    def poll(self, timeout: float = 0.0) -> list[Any]:
        """Messages that arrive within ``timeout`` s (returns as soon as at least one is decoded)."""
        deadline = time.monotonic() + timeout
        if not self.connected and not self.wait_connected(timeout):
            return []
        while True:
            out = self.codec.decode(self._read())
            remaining = deadline - time.monotonic()
            if out or remaining <= 0:
                return out
            if self._sock is not None:
                select.select([self._sock], [], [], remaining)
            else:
                time.sleep(min(remaining, 0.001))

    def _read(self) -> bytes:
        if self._serial is not None:
            return self._serial.read(4096)
        chunks = []
        while True:
            try:
                if self._sock.type == socket.SOCK_STREAM:
                    data = self._sock.recv(65536)
                    if not data:
                        raise LinkError(f"{self.url}: peer closed the connection")
                else:
                    data, addr = self._sock.recvfrom(65536)
                    if self.scheme != "udpout":
                        self._peer = addr
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionError as exc:
                raise LinkError(f"{self.url}: {exc}") from None
            chunks.append(data)
        return b"".join(chunks)

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        if self._sock is not None:
            self._sock.close()
        if self._serial is not None:
            self._serial.close()

    def __enter__(self) -> MavLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
