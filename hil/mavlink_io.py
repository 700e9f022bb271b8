"""MAVLink 2 transport: one small socket wrapper used by both PX4 links (simulator TCP 4560, offboard UDP 14540).

Why not ``mavutil.mavlink_connection``: we need a TCP *server* (PX4 is the simulator's TCP client), non-blocking
polls with a deadline, counters of garbage bytes, and a parser that never raises on bad input. pymavlink's
generated ``common`` dialect (MAVLink 2, with extension fields such as ``HIL_SENSOR.id``) does the encoding.

URLs: ``tcpin://host:port`` (listen, accept one peer), ``tcp://host:port`` (connect), ``udpin://host:port``
(bind; reply to the sender of the last *valid* frame until ``lock_peer`` fixes the peer: then datagrams from
anyone else are dropped and counted), ``udpout://host:port`` (send to), ``serial:///dev/ttyACM0:921600``.
UDP is parsed per datagram (MAVLink frames never span datagrams), so a stray byte from one sender cannot
corrupt another sender's frame.
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from quadrace import ConfigError

MAV = mavlink2  # the dialect module: enums (MAV_CMD_*, MAV_FRAME_*) and message classes
GCS_SYSTEM_ID, GCS_COMPONENT_ID = 255, 190  # MAV_COMP_ID_MISSIONPLANNER; PX4 treats it as a GCS
SIM_SYSTEM_ID, SIM_COMPONENT_ID = 1, 51  # what jMAVSim/Gazebo use on the simulator link


MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
HEADER_V1, HEADER_V2, CRC_LEN, SIGNATURE_LEN = 6, 10, 2, 13
MAX_FRAME = HEADER_V2 + 255 + CRC_LEN + SIGNATURE_LEN  # 280 bytes: the longest MAVLink 2 frame


class LinkError(RuntimeError):
    """The link could not be opened or the peer went away."""


@dataclass
class LinkStats:
    rx_msgs: int = 0
    tx_msgs: int = 0
    rx_bytes: int = 0
    bad_msgs: int = 0  # frames rejected: bad CRC, unknown id, bad flags, truncated (counted once per resync)
    bad_bytes: int = 0  # bytes skipped while resynchronizing
    foreign_datagrams: int = 0  # UDP datagrams from a sender other than the locked peer (dropped)
    foreign_senders: list[str] = field(default_factory=list)  # first MAX_FOREIGN of them, "host:port"


MAX_FOREIGN = 16


def _frame_length(buf: bytearray, start: int) -> int | None:
    """Total length of the frame whose magic byte is at ``start``; None if the header is not complete yet."""
    if len(buf) - start < 3:
        return None
    if buf[start] == MAGIC_V2:
        signed = buf[start + 2] & 0x01
        return HEADER_V2 + buf[start + 1] + CRC_LEN + (SIGNATURE_LEN if signed else 0)
    return HEADER_V1 + buf[start + 1] + CRC_LEN


class MavCodec:
    """Stateful MAVLink 2 (and 1) encoder/decoder. ``decode`` never raises: bad bytes are counted and skipped.

    Framing is ours, decoding (CRC, crc_extra, fields) is pymavlink's ``MAVLink.decode``. pymavlink's own stream
    parser drops a whole claimed frame length on a bad CRC and waits for a truncated frame's missing bytes,
    so one bad header before a good frame swallows the good one (and stalls a lockstep peer waiting for it).
    Here a rejected frame costs only its magic byte (scanning resumes at the next byte), and an incomplete
    frame that hides a complete valid frame behind it is abandoned at once.
    """

    def __init__(self, system_id: int, component_id: int):
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.stats = LinkStats()
        self._buf = bytearray()

    def encode(self, msg: Any) -> bytes:
        self.stats.tx_msgs += 1
        return msg.pack(self.mav)

    def reset(self) -> None:
        """Forget a partial frame (UDP: frames never span datagrams)."""
        if self._buf:
            self.stats.bad_msgs += 1
            self.stats.bad_bytes += len(self._buf)
        self._buf = bytearray()

    def _try(self, start: int, length: int) -> Any | None:
        try:
            if self._buf[start] == MAGIC_V2 and self._buf[start + 2] & ~0x01:
                return None  # unknown incompatibility flag: not a frame we may parse
            msg = self.mav.decode(self._buf[start:start + length])
        except Exception:  # MAVError (CRC, unknown id) or struct errors on crafted payloads
            return None
        if msg is None or isinstance(msg, (mavlink2.MAVLink_bad_data, mavlink2.MAVLink_unknown)):
            return None  # an unknown id has no CRC we can check: treat it as noise, not as a frame
        return msg

    def _hidden_frame(self, start: int) -> tuple[int, int, Any] | None:
        """A complete, valid frame that starts after ``start`` (inside an incomplete frame's claimed span)."""
        buf = self._buf
        for pos in range(start + 1, len(buf)):
            if buf[pos] not in (MAGIC_V1, MAGIC_V2):
                continue
            length = _frame_length(buf, pos)
            if length is not None and pos + length <= len(buf):
                msg = self._try(pos, length)
                if msg is not None:
                    return pos, length, msg
        return None

    def decode(self, data: bytes) -> list[Any]:
        """Feed raw bytes; return complete good messages (a partial frame stays buffered for the next call)."""
        self.stats.rx_bytes += len(data)
        self._buf.extend(data)
        buf, pos, out = self._buf, 0, []
        while pos < len(buf):
            if buf[pos] not in (MAGIC_V1, MAGIC_V2):
                nxt = [i for i in (buf.find(MAGIC_V1, pos), buf.find(MAGIC_V2, pos)) if i >= 0]
                skip_to = min(nxt) if nxt else len(buf)
                self.stats.bad_bytes += skip_to - pos
                self.stats.bad_msgs += 1
                pos = skip_to
                continue
            length = _frame_length(buf, pos)
            if length is None or pos + length > len(buf):  # incomplete: wait, unless it hides a good frame
                hidden = self._hidden_frame(pos)
                if hidden is None:
                    break
                hpos, length, msg = hidden
                self.stats.bad_msgs += 1
                self.stats.bad_bytes += hpos - pos
                out.append(msg)
                pos = hpos + length
                continue
            msg = self._try(pos, length)
            if msg is None:  # not a frame after all: drop only the magic byte and rescan
                self.stats.bad_msgs += 1
                self.stats.bad_bytes += 1
                pos += 1
                continue
            out.append(msg)
            pos += length
        del buf[:pos]
        self.stats.rx_msgs += len(out)
        return out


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
        self._locked: tuple[str, int] | None = None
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

    def lock_peer(self, addr: tuple[str, int]) -> None:
        """UDP: hear only ``addr`` from now on (the autopilot's address, taken from its first heartbeat); ``udpin``
        also replies there (``udpout`` keeps sending to the address it was given)."""
        self._locked = addr
        if self.scheme != "udpout":
            self._peer = addr

    @property
    def locked_peer(self) -> tuple[str, int] | None:
        return self._locked

    def poll(self, timeout: float = 0.0) -> list[Any]:
        """Messages that arrive within ``timeout`` s (returns as soon as at least one is decoded).

        On UDP each message carries ``msg.src_addr`` (host, port) of the datagram it came in."""
        deadline = time.monotonic() + timeout
        if not self.connected and not self.wait_connected(timeout):
            return []
        while True:
            out = self._read_messages()
            remaining = deadline - time.monotonic()
            if out or remaining <= 0:
                return out
            if self._sock is not None:
                select.select([self._sock], [], [], remaining)
            else:
                time.sleep(min(remaining, 0.001))

    def _read_messages(self) -> list[Any]:
        if self._serial is not None:
            return self.codec.decode(self._serial.read(4096))
        if self._sock.type == socket.SOCK_STREAM:
            return self.codec.decode(self._read_stream())
        out: list[Any] = []
        for data, addr in self._read_datagrams():
            if self._locked is not None and addr != self._locked:
                self._count_foreign(addr)
                continue
            msgs = self.codec.decode(data)
            self.codec.reset()  # a partial frame at a datagram's end is garbage, not the start of the next one
            for m in msgs:
                m.src_addr = addr
            if msgs and self.scheme != "udpout" and self._locked is None:
                self._peer = addr  # unlocked: reply to whoever sent the last valid frame
            out += msgs
        return out

    def _count_foreign(self, addr: tuple[str, int]) -> None:
        stats = self.codec.stats
        stats.foreign_datagrams += 1
        name = f"{addr[0]}:{addr[1]}"
        if name not in stats.foreign_senders and len(stats.foreign_senders) < MAX_FOREIGN:
            stats.foreign_senders.append(name)

    def _read_stream(self) -> bytes:
        chunks = []
        while True:
            try:
                data = self._sock.recv(65536)
                if not data:
                    raise LinkError(f"{self.url}: peer closed the connection")
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionError as exc:
                raise LinkError(f"{self.url}: {exc}") from None
            chunks.append(data)
        return b"".join(chunks)

    def _read_datagrams(self) -> list[tuple[bytes, tuple[str, int]]]:
        grams = []
        while True:
            try:
                grams.append(self._sock.recvfrom(65536))
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionError:  # ICMP port unreachable from an earlier send (Linux reports it here)
                continue
        return grams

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
