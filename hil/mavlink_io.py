"""MAVLink 2 transport: one small socket wrapper used by both PX4 links (simulator TCP 4560, offboard UDP 14540).

Why not ``mavutil.mavlink_connection``: we need a TCP *server* (PX4 is the simulator's TCP client), non-blocking
polls with a deadline, counters of garbage bytes, and a parser that never raises on bad input. pymavlink's
generated ``common`` dialect (MAVLink 2, with extension fields such as ``HIL_SENSOR.id``) does the encoding.

URLs: ``tcpin://host:port`` (listen, accept one peer; with ``accept=`` the first peer whose first messages pass that
check, e.g. PX4's HEARTBEAT, and with ``loopback_only`` only from 127.0.0.0/8: a local client that connects first and
says nothing or something else does not take the only slot), ``tcp://host:port`` (connect), ``udpin://host:port``
(bind; reply to the sender of the last *valid* frame until ``lock_peer`` fixes the peer: then datagrams from
anyone else are dropped and counted), ``udpout://host:port`` (send to), ``serial:///dev/ttyACM0:921600``.
UDP is parsed per datagram (MAVLink frames never span datagrams), so a stray byte from one sender cannot
corrupt another sender's frame. Framing and decoding: ``hil.mavlink_codec``.

Sockets are exclusive: UDP sockets do not set SO_REUSEADDR, so a second local process cannot bind our port and
receive PX4's datagrams in our place (Linux delivers unicast to only one of two sockets sharing a port).
"""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Callable
from typing import Any

from hil.flight_target import TargetError
from hil.mavlink_codec import MAX_FOREIGN, LinkStats, MavCodec, mavlink2
from quadrace import ConfigError
from quadrace.extras import import_extra

MAV = mavlink2  # the dialect module: enums (MAV_CMD_*, MAV_FRAME_*) and message classes
GCS_SYSTEM_ID, GCS_COMPONENT_ID = 255, 190  # MAV_COMP_ID_MISSIONPLANNER; PX4 treats it as a GCS
SIM_SYSTEM_ID, SIM_COMPONENT_ID = 1, 51  # what jMAVSim/Gazebo use on the simulator link


class LinkError(TargetError):
    """The link could not be opened or the peer went away. A ``TargetError``: to the flight loop a lost link is
    one more way the vehicle stopped answering (``hil.flight_target``)."""


MAX_PENDING = 8  # tcpin: clients waiting to prove they are the expected peer (the oldest is dropped beyond this)
HANDSHAKE_MSGS = 8  # tcpin: a client whose first this many messages all fail ``accept`` is refused
HANDSHAKE_GARBAGE = 4096  # tcpin: ... or that sends this many bytes that are no MAVLink frame


def _is_loopback(host: str) -> bool:
    return host.startswith("127.") or host in ("::1", "localhost")


class _Candidate:
    """A tcpin client not yet accepted as the peer: its socket, address, own parser and decoded backlog."""

    def __init__(self, sock: socket.socket, addr: tuple[str, int], codec: MavCodec):
        self.sock, self.addr, self.codec = sock, addr, codec
        self.msgs: list[Any] = []


def _parse_url(url: str) -> tuple[str, str, int]:
    try:
        scheme, rest = url.split("://", 1)
        host, port_text = rest.rsplit(":", 1)
        port = int(port_text)
    except ValueError:
        raise ConfigError(
            f"bad MAVLink URL {url!r}: expected tcpin://host:port, tcp://host:port, udpin://host:port, "
            "udpout://host:port or serial:///dev/ttyX:baud"
        ) from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"bad MAVLink URL {url!r}: port {port} is outside 0-65535")
    return scheme, host or "0.0.0.0", port


class MavLink:
    """One MAVLink peer over TCP, UDP or serial. ``poll`` returns decoded messages; ``send`` encodes one."""

    def __init__(self, url: str, system_id: int = GCS_SYSTEM_ID, component_id: int = GCS_COMPONENT_ID,
                 connect_timeout: float = 5.0, accept: Callable[[Any], bool] | None = None,
                 loopback_only: bool = False):
        self.url = url
        self._ids = (system_id, component_id)
        self.codec = MavCodec(system_id, component_id)
        self._accept, self._loopback_only = accept, loopback_only  # tcpin: which client may become the peer
        self._pending: list[_Candidate] = []
        self._backlog: list[Any] = []  # the accepted client's handshake messages, returned by the next poll
        self.rejected_clients: list[str] = []  # tcpin: "host:port (why)" of clients refused (first MAX_FOREIGN)
        self.rejected_total = 0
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
            srv.listen(MAX_PENDING)
            self._server = srv  # the peer is accepted by wait_connected() or the first poll()
        elif scheme == "tcp":
            try:
                self._sock = socket.create_connection((host, port), timeout=connect_timeout)
            except OSError as exc:
                raise LinkError(f"cannot connect to {host}:{port}: {exc}") from None
        elif scheme in ("udpin", "udp"):
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # no SO_REUSEADDR: the port is ours alone
            try:
                self._sock.bind((host, port))
            except OSError as exc:
                self._sock.close()
                raise LinkError(f"cannot bind UDP {host}:{port}: {exc} (is another process, e.g. QGroundControl, "
                                "mavlink-router or a second quadrace, using this port?)") from None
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
        """tcpin: accept one peer within ``timeout`` s. Other schemes are connected once open.

        Without ``accept`` the first client is the peer. With it, clients queue (up to MAX_PENDING) until one
        sends a message that passes ``accept``; clients that send only other messages or garbage, close, or come
        from outside loopback (``loopback_only``) are refused and listed in ``rejected_clients``."""
        if self.connected:
            return True
        deadline = time.monotonic() + max(timeout, 0.0)
        while True:
            socks = [self._server] + [c.sock for c in self._pending]
            ready, _, _ = select.select(socks, [], [], max(0.0, deadline - time.monotonic()))
            if self._server in ready:
                self._take_client()
                if self.connected:  # no handshake asked: the first client is the peer
                    return True
            for cand in [c for c in self._pending if c.sock in ready]:
                if self._handshake(cand):
                    self._adopt(cand)
                    return True
            if time.monotonic() >= deadline:
                return False

    def _reject(self, name: str, why: str, sock: socket.socket | None = None) -> None:
        self.rejected_total += 1
        if len(self.rejected_clients) < MAX_FOREIGN:
            self.rejected_clients.append(f"{name} ({why})")
        if sock is not None:
            sock.close()

    def _take_client(self) -> None:
        sock, addr = self._server.accept()
        name = f"{addr[0]}:{addr[1]}"
        if self._loopback_only and not _is_loopback(addr[0]):
            self._reject(name, "not on loopback", sock)
            return
        if self._accept is None:  # no handshake: the first client is the peer
            self._adopt(_Candidate(sock, addr, self.codec))
            return
        sock.setblocking(False)
        if len(self._pending) >= MAX_PENDING:
            old = self._pending.pop(0)
            self._reject(f"{old.addr[0]}:{old.addr[1]}", "silent while others waited", old.sock)
        self._pending.append(_Candidate(sock, addr, MavCodec(*self._ids)))

    def _handshake(self, cand: _Candidate) -> bool:
        """Read what ``cand`` sent; True once one of its messages passes ``accept`` (the rest are refused)."""
        name = f"{cand.addr[0]}:{cand.addr[1]}"
        try:
            data = cand.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            data = b""
        if not data:
            self._pending.remove(cand)
            self._reject(name, "closed before it sent the expected message", cand.sock)
            return False
        cand.msgs += cand.codec.decode(data)
        if any(self._accept(m) for m in cand.msgs):
            return True
        if len(cand.msgs) >= HANDSHAKE_MSGS or cand.codec.stats.bad_bytes >= HANDSHAKE_GARBAGE:
            kinds = sorted({m.get_type() for m in cand.msgs}) or ["no MAVLink"]
            self._pending.remove(cand)
            self._reject(name, f"sent {', '.join(kinds)}, not the expected peer's messages", cand.sock)
        return False

    def _adopt(self, cand: _Candidate) -> None:
        if cand in self._pending:
            self._pending.remove(cand)
        self._sock, self._peer, self.codec, self._backlog = cand.sock, cand.addr, cand.codec, cand.msgs
        self._configure(self._sock)
        for other in self._pending:
            self._reject(f"{other.addr[0]}:{other.addr[1]}", "another client was accepted", other.sock)
        self._pending = []
        self._server.close()
        self._server = None

    def _open_serial(self, url: str) -> None:
        path, _, baud = url[len("serial://"):].rpartition(":")
        serial = import_extra("serial", "a serial link to a flight controller (pyserial)")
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

    @property
    def peer(self) -> tuple[str, int] | None:
        """Who we talk to: the accepted TCP client, the UDP peer (locked or last sender), None before that."""
        return self._peer

    def poll(self, timeout: float = 0.0) -> list[Any]:
        """Messages that arrive within ``timeout`` s (returns as soon as at least one is decoded).

        On UDP each message carries ``msg.src_addr`` (host, port) of the datagram it came in."""
        deadline = time.monotonic() + timeout
        if not self.connected and not self.wait_connected(timeout):
            return []
        while True:
            out, self._backlog = self._backlog + self._read_messages(), []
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
        for cand in self._pending:
            cand.sock.close()
        self._pending = []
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
