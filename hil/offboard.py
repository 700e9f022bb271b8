"""PX4 offboard over raw MAVLink (pymavlink): connect, parameters, arm, OFFBOARD, body-rate setpoints, land.

Why raw MAVLink rather than MAVSDK for this loop: SET_ATTITUDE_TARGET with type_mask 128 is exactly the body-rate
+ collective-thrust setpoint PX4 takes; every call is a plain socket write (MAVSDK 4.x goes through ctypes in an
executor, measured 22-35 ms worst periods at 50 Hz); and the same code is tested against a scripted peer.

It is PX4's implementation of the flight-target protocol (``hil.flight_target.FlightTarget``): the flight loop
calls only those members; the MAVLink below them (message ids, commands, the parameter wire encoding) stays here.
The thrust mapping and PX4 parameters of our airframe: ``hil.px4_params``.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil import frames, px4_msgs
from hil.flight_log import link_summary
from hil.flight_target import PumpedWaits, TargetError, TargetMode
from hil.mavlink_io import MAV, MavLink
from hil.px4_msgs import Px4Mode
from hil.state import VehicleState
from quadrace import ConfigError

FORCE_DISARM_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight


class OffboardError(TargetError):
    """PX4 refused or did not answer (the message says which command and PX4's reason)."""


class NoAutopilot(OffboardError):
    pass


class ArmRefused(OffboardError):
    pass


class SecondAutopilot(OffboardError):
    """More than one autopilot answered at connect: refusing to guess which one is PX4 (a takeover risk)."""


class UnsafeCommand(OffboardError):
    """A setpoint that is not finite: refused by the sender itself (defence in depth behind the envelope)."""


DISCOVERY_WINDOW_S = 1.2  # connect listens this long after the first autopilot heartbeat (PX4 beats at 1 Hz)
MAX_RATE_RAD_S = 35.0  # default |rate| bound of a setpoint (PX4's MC_ACRO_*_MAX tops out at 1800 deg/s)
MAX_HEARD = 16  # autopilots / ignored senders kept for the report
PARAM_TIMEOUT_S = 3.0  # a parameter read or set that PX4 has not answered in this long fails
PARAM_RESEND_S = 0.5  # ... re-sent this often until then


def parse_peer(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (e.g. --px4-address 127.0.0.1:14580) -> (ip, port), the form UDP source addresses take."""
    host, sep, port_s = str(text).rpartition(":")
    try:
        port = int(port_s)
    except ValueError:
        port = -1
    if not sep or not host or not 1 <= port <= 65535:
        raise ConfigError(f"bad autopilot address {text!r}: expected HOST:PORT with PORT in 1..65535")
    try:
        return socket.gethostbyname(host), port
    except OSError as exc:
        raise ConfigError(f"bad autopilot address {text!r}: cannot resolve {host!r} ({exc})") from None


def _name(addr: tuple[str, int] | None, sysid: int) -> str:
    return f"system {sysid}" + ("" if addr is None else f" at {addr[0]}:{addr[1]}")


@dataclass
class Telemetry:
    """What the offboard link has heard from PX4 (updated by ``Offboard.pump``)."""

    mode: Px4Mode | None = None
    mode_time: float = 0.0
    estimate: VehicleState | None = None  # from ODOMETRY, our frames, t = receive time (monotonic)
    landed_state: int = 0  # MAV_LANDED_STATE_*
    # Every buffer is bounded: a flood of STATUSTEXT / PARAM_VALUE / ACKs from a faulty peer cannot grow memory.
    statustext: deque[str] = field(default_factory=lambda: deque(maxlen=MAX_STATUSTEXT))  # newest last
    statustext_total: int = 0  # how many were ever received (indices for "since" queries)
    acks: dict[int, int] = field(default_factory=dict)  # command -> last result (only commands we sent)
    params: dict[str, tuple[float, int]] = field(default_factory=dict)  # only names we asked for
    last_rx: float = 0.0
    rates_setpoint_echo: deque[tuple[float, np.ndarray]] = field(
        default_factory=lambda: deque(maxlen=MAX_ECHO))  # (t, rates FLU)
    origin_lla: tuple[float, float, float] | None = None  # EKF local origin (GPS_GLOBAL_ORIGIN): deg, deg, m
    bad_fields: int = 0  # messages from PX4 dropped for NaN / out-of-range fields

    def texts_since(self, since: int) -> list[str]:
        """STATUSTEXTs received after the first ``since`` (those still in the bounded buffer)."""
        new = min(self.statustext_total - since, len(self.statustext))
        return list(self.statustext)[len(self.statustext) - new:] if new > 0 else []


MAX_STATUSTEXT, MAX_ECHO = 64, 100_000  # the echo holds ~30 min of 50 Hz setpoints


class Offboard(PumpedWaits):
    """Client side of PX4 offboard. Call ``pump()`` often (the flight loop does, every tick)."""

    def __init__(self, link: MavLink, clock: Callable[[], float] = time.monotonic,
                 expected_peer: tuple[str, int] | str | None = None, expected_sysid: int | None = None,
                 discovery_window: float = DISCOVERY_WINDOW_S):
        """``expected_peer`` (UDP source address of PX4, e.g. SITL's 127.0.0.1:14580) and ``expected_sysid``
        (MAV_SYS_ID) restrict which autopilot ``connect`` may adopt; heartbeats from others are ignored and
        listed. Without ``expected_peer``, connect listens ``discovery_window`` s and refuses if two answer."""
        self.link, self.clock = link, clock
        self.expected_peer = parse_peer(expected_peer) if isinstance(expected_peer, str) else expected_peer
        if expected_sysid is not None and not 1 <= int(expected_sysid) <= 255:
            raise ConfigError(f"autopilot system id must be 1..255, got {expected_sysid!r}")
        self.expected_sysid = None if expected_sysid is None else int(expected_sysid)
        self.discovery_window = float(discovery_window)
        self.rate_bounds = np.full(3, MAX_RATE_RAD_S)  # rad/s per axis; the runtime may set the drone's limits
        self.autopilots_heard: list[str] = []  # at connect: every autopilot that matched (exactly one if locked)
        self.ignored_autopilots: list[str] = []  # at connect: autopilots that did not match expected_peer/sysid
        self.foreign_system_msgs = 0  # messages on the link from another system id than ours (dropped)
        self.setpoints_refused = 0  # non-finite setpoints the sender refused
        self.setpoints_clipped = 0  # setpoints clipped to rate_bounds / thrust 0..1
        self.tel = Telemetry()
        self.target_system, self.target_component = 1, 1
        self._t0 = clock()
        self._next_hb = 0.0
        self.setpoints_sent = 0
        self._connected = False
        self._sent_commands: set[int] = set()
        self._wanted_params: set[str] = set()

    # ------------------------------------------------------------------ receive
    def pump(self, timeout: float = 0.0) -> None:
        now = self.clock()
        if now >= self._next_hb:  # GCS heartbeat 1 Hz (PX4's data-link-loss check listens for it)
            self.link.send(px4_msgs.gcs_heartbeat())
            self._next_hb = now + 1.0
        for msg in self.link.poll(timeout):
            self._handle(msg)

    def _handle(self, msg: Any) -> None:
        """One message from the link. Only the autopilot we connected to is heard (system id; component id for
        heartbeats, which carry the mode); a malformed field drops that message, never the flight loop."""
        if msg.get_srcSystem() != self.target_system:
            if self._connected:
                self.foreign_system_msgs += 1
            return
        if msg.get_type() == "HEARTBEAT" and self._connected and msg.get_srcComponent() != self.target_component:
            return
        try:
            self._apply(msg)
        except (ValueError, OverflowError, TypeError):  # int(nan), huge values, wrong field types
            self.tel.bad_fields += 1

    def _apply(self, msg: Any) -> None:
        kind, now = msg.get_type(), self.clock()
        self.tel.last_rx = now
        if kind == "HEARTBEAT":
            if msg.autopilot == MAV.MAV_AUTOPILOT_INVALID or msg.type == MAV.MAV_TYPE_GCS:
                return
            self.tel.mode, self.tel.mode_time = px4_msgs.decode_heartbeat(msg), now
        elif kind == "ODOMETRY":
            s = px4_msgs.decode_odometry(msg, now)
            if s is not None and s.finite():
                self.tel.estimate = s
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.tel.origin_lla = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif kind == "EXTENDED_SYS_STATE":
            self.tel.landed_state = int(msg.landed_state)
        elif kind == "STATUSTEXT" and msg.severity <= MAV.MAV_SEVERITY_WARNING:  # reasons, not chatter
            self.tel.statustext.append(str(msg.text).rstrip("\x00")[:200])
            self.tel.statustext_total += 1
        elif kind == "COMMAND_ACK" and int(msg.command) in self._sent_commands:
            self.tel.acks[int(msg.command)] = int(msg.result)
        elif kind == "PARAM_VALUE":
            name = str(msg.param_id).rstrip("\x00")
            if name in self._wanted_params:
                self.tel.params[name] = (float(msg.param_value), int(msg.param_type))
        elif kind == "ATTITUDE_TARGET":
            rates = frames.frd_to_flu(np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]))
            if np.all(np.isfinite(rates)):
                self.tel.rates_setpoint_echo.append((now, rates))

    def _wait(self, done: Callable[[], bool], timeout: float) -> bool:
        deadline = self.clock() + timeout
        while not done():
            if self.clock() >= deadline:
                return False
            self.pump(min(0.02, max(0.0, deadline - self.clock())))
        return True

    # ------------------------------------------------------------------ connection
    @staticmethod
    def _is_autopilot_heartbeat(msg: Any) -> bool:
        return (msg.get_type() == "HEARTBEAT" and msg.autopilot != MAV.MAV_AUTOPILOT_INVALID
                and msg.type != MAV.MAV_TYPE_GCS)

    def _expected(self, addr: tuple[str, int] | None, sysid: int) -> bool:
        if self.expected_sysid is not None and sysid != self.expected_sysid:
            return False
        return self.expected_peer is None or addr == tuple(self.expected_peer)

    def connect(self, timeout: float = 10.0) -> TargetMode:
        """Find the autopilot, adopt its system/component id and (UDP) lock the link onto its address, so no
        other sender can take the setpoint stream or the command channel.

        An attacker's heartbeat that arrives before PX4's must not win: heartbeats not matching
        ``expected_peer`` / ``expected_sysid`` are ignored (and listed), and without an expected address connect
        keeps listening ``discovery_window`` s after the first autopilot: if a second one (another address or
        system id) answers, it raises SecondAutopilot naming both instead of picking one."""
        deadline = self.clock() + timeout
        heard: dict[tuple[Any, int], Any] = {}  # (address, system id) -> its latest heartbeat
        window_end: float | None = None
        while True:
            now = self.clock()
            if window_end is not None and now >= window_end:
                break
            if window_end is None and now >= deadline:
                ignored = f"; ignored: {', '.join(self.ignored_autopilots)}" if self.ignored_autopilots else ""
                raise NoAutopilot(f"no autopilot heartbeat{self._expectation()} on {self.link.url} within "
                                  f"{timeout:.0f} s (is PX4 running, and is this the port it sends to?){ignored}")
            end = window_end if window_end is not None else deadline
            for msg in self.link.poll(min(0.05, max(0.0, end - now))):
                if not self._is_autopilot_heartbeat(msg):
                    continue
                addr, sysid = getattr(msg, "src_addr", None), msg.get_srcSystem()
                if not self._expected(addr, sysid):
                    name = _name(addr, sysid)
                    if name not in self.ignored_autopilots and len(self.ignored_autopilots) < MAX_HEARD:
                        self.ignored_autopilots.append(name)
                    continue
                if (addr, sysid) not in heard and len(heard) < MAX_HEARD:
                    self.autopilots_heard.append(_name(addr, sysid))
                heard[(addr, sysid)] = msg
                if window_end is None:
                    exact = self.expected_peer is not None  # a named address: nobody else can match
                    window_end = self.clock() + (0.0 if exact else self.discovery_window)
        if len(heard) > 1:
            raise SecondAutopilot(
                f"{len(heard)} autopilots answered on {self.link.url}: {', '.join(self.autopilots_heard)} "
                f"(first heard: {self.autopilots_heard[0]}); refusing to pick one, since one of them may be a "
                "forged sender. Stop the other sender, or name PX4 (expected_peer HOST:PORT of its MAVLink "
                "instance, expected_sysid its MAV_SYS_ID)")
        (addr, sysid), msg = next(iter(heard.items()))
        self.target_system, self.target_component = sysid, msg.get_srcComponent()
        if addr is not None:
            self.link.lock_peer(addr)
        self._connected = True
        self._handle(msg)
        return self.mode()

    def _expectation(self) -> str:
        parts = ([] if self.expected_sysid is None else [f"system {self.expected_sysid}"]) + \
            ([] if self.expected_peer is None else [f"from {self.expected_peer[0]}:{self.expected_peer[1]}"])
        return f" ({', '.join(parts)})" if parts else ""

    def peer_summary(self) -> dict[str, Any]:
        """Who holds the link, for the pre-flight checklist and result.json: the locked autopilot and everything
        foreign that was heard (datagrams from other addresses, messages from other system ids, autopilots
        ignored at connect) and the sender's own refusals."""
        st, locked = self.link.stats, self.link.locked_peer
        return {
            "url": self.link.url,
            "connected": self._connected,
            "system": self.target_system if self._connected else None,
            "component": self.target_component if self._connected else None,
            "locked_peer": None if locked is None else f"{locked[0]}:{locked[1]}",
            "expected_peer": None if self.expected_peer is None else
            f"{self.expected_peer[0]}:{self.expected_peer[1]}",
            "expected_sysid": self.expected_sysid,
            "autopilots_heard": list(self.autopilots_heard),
            "ignored_autopilots": list(self.ignored_autopilots),
            "foreign_datagrams": st.foreign_datagrams,
            "foreign_senders": list(st.foreign_senders),
            "foreign_system_msgs": self.foreign_system_msgs,
            "setpoints_refused": self.setpoints_refused,
            "setpoints_clipped": self.setpoints_clipped,
        }

    @property
    def vehicle_id(self) -> int:
        return self.target_system

    def describe_link(self) -> str:
        peer = self.peer_summary()
        heard = peer["autopilots_heard"] + peer["ignored_autopilots"]
        return (f"system {peer['system']} locked to {peer['locked_peer'] or 'its first sender'}; autopilots heard: "
                f"{', '.join(heard) or 'none'}; foreign datagrams {peer['foreign_datagrams']}")

    def link_report(self) -> tuple[dict[str, Any], str | None]:
        return link_summary(self.link.stats, self.tel.bad_fields)

    def request_interval(self, msg_id: int, rate_hz: float) -> None:
        self.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / rate_hz), wait_ack=False)

    def request_streams(self) -> None:
        """ODOMETRY at 100 Hz (the estimate, 2x the 50 Hz loop) and EXTENDED_SYS_STATE at 5 Hz (landed state)."""
        self.request_interval(MAV.MAVLINK_MSG_ID_ODOMETRY, 100.0)
        self.request_interval(MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0)

    def request_origin(self) -> None:
        """MAV_CMD_REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN (PX4 sends it once on request, not as a stream)."""
        self.command(MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,), wait_ack=False)

    def set_origin(self, lat: float, lon: float, alt: float) -> None:
        """SET_GPS_GLOBAL_ORIGIN (PX4's EKF2 takes it while it has no GPS origin; it answers GPS_GLOBAL_ORIGIN)."""
        self.link.send(MAV.MAVLink_set_gps_global_origin_message(self.target_system, int(round(lat * 1e7)),
                                                                 int(round(lon * 1e7)), int(round(alt * 1000)),
                                                                 int(self.clock() * 1e6)))

    # ------------------------------------------------------------------ readings (FlightTarget)
    def mode(self) -> TargetMode | None:
        """The last HEARTBEAT's mode with EXTENDED_SYS_STATE's landed state."""
        m = self.tel.mode
        if m is None:
            return None
        landed = self.tel.landed_state
        return TargetMode(armed=m.armed, offboard=m.offboard,
                          landing=m.main_mode == px4_msgs.PX4_MAIN_MODE_AUTO
                          and m.sub_mode == px4_msgs.PX4_SUB_MODE_AUTO_LAND,
                          on_ground=None if landed == MAV.MAV_LANDED_STATE_UNDEFINED
                          else landed == MAV.MAV_LANDED_STATE_ON_GROUND,
                          name=m.name, holding=m.main_mode == px4_msgs.PX4_MAIN_MODE_AUTO
                          and m.sub_mode == px4_msgs.PX4_SUB_MODE_AUTO_LOITER)

    def estimate(self) -> VehicleState | None:
        return self.tel.estimate

    def origin_lla(self) -> tuple[float, float, float] | None:
        return self.tel.origin_lla

    def last_heard(self) -> float:
        return self.tel.last_rx

    def status_texts(self) -> list[str]:
        return list(self.tel.statustext)

    def send_external_state(self, s: VehicleState) -> None:
        """ODOMETRY (VISION) for EKF2: mocap forwarded to PX4's estimator."""
        self.link.send(px4_msgs.odometry(int(s.t * 1e6), s))

    # ------------------------------------------------------------------ commands
    def command(self, cmd: int, params: tuple[float, ...] = (), timeout: float = 3.0, wait_ack: bool = True,
                retries: int = 2) -> int:
        """COMMAND_LONG; returns MAV_RESULT. Retries (confirmation + 1) on a missing ACK."""
        self._sent_commands.add(int(cmd))
        for attempt in range(retries + 1):
            self.tel.acks.pop(cmd, None)
            self.link.send(px4_msgs.command_long(cmd, params, self.target_system, self.target_component, attempt))
            if not wait_ack:
                return MAV.MAV_RESULT_ACCEPTED
            if self._wait(lambda: self.tel.acks.get(cmd, MAV.MAV_RESULT_IN_PROGRESS) != MAV.MAV_RESULT_IN_PROGRESS,
                          timeout / (retries + 1)):
                return self.tel.acks[cmd]
        raise OffboardError(f"PX4 did not acknowledge command {cmd} within {timeout:.1f} s")

    def _reason(self, since: int) -> str:
        texts = self.tel.texts_since(since)
        return "; ".join(texts[-3:]) if texts else "no reason given"

    def arm(self, timeout: float = 3.0, retry_for: float = 0.0) -> None:
        """Arm; while PX4's preflight checks still settle (EKF/heading after boot), retry for ``retry_for`` s,
        streaming idle setpoints in between. Raises ArmRefused with PX4's own reason."""
        deadline = self.clock() + retry_for
        while True:
            n = self.tel.statustext_total
            result = self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout)
            if result == MAV.MAV_RESULT_ACCEPTED:
                return
            self._wait(lambda n=n: self.tel.statustext_total > n, 0.5)  # PX4 sends the reason after the ACK
            if self.clock() >= deadline:
                raise ArmRefused(f"PX4 refused to arm (result {result}): {self._reason(n)}")
            self.stream_idle(1.0)

    def disarm(self, force: bool = False) -> int:
        return self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, FORCE_DISARM_MAGIC if force else 0.0))

    def set_mode(self, main_mode: int, sub_mode: int = 0, timeout: float = 3.0) -> None:
        n = self.tel.statustext_total
        result = self.command(MAV.MAV_CMD_DO_SET_MODE, (MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode, sub_mode),
                              timeout)
        if result != MAV.MAV_RESULT_ACCEPTED:
            raise OffboardError(f"PX4 refused mode {main_mode}/{sub_mode} (result {result}): {self._reason(n)}")

    def start_offboard(self) -> None:
        self.set_mode(px4_msgs.PX4_MAIN_MODE_OFFBOARD)

    def hold(self) -> None:
        self.set_mode(px4_msgs.PX4_MAIN_MODE_AUTO, px4_msgs.PX4_SUB_MODE_AUTO_LOITER)

    def land(self) -> int:
        nan = float("nan")
        return self.command(MAV.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan))

    # ------------------------------------------------------------------ parameters
    def _send_until(self, msg: Any, done: Callable[[], bool], timeout: float) -> bool:
        """Send ``msg`` and re-send it every PARAM_RESEND_S until ``done()`` or ``timeout`` s: the MAVLink parameter
        protocol's retry (UDP may lose the request or the answer; measured on PX4 SIH: a read-back after landing
        went unanswered for 2 s once)."""
        deadline = self.clock() + timeout
        while True:
            self.link.send(msg)
            left = deadline - self.clock()
            if left <= 0.0:
                return done()
            if self._wait(done, min(PARAM_RESEND_S, left)):
                return True

    def read_param(self, name: str, timeout: float = PARAM_TIMEOUT_S) -> tuple[float, int]:
        """PARAM_REQUEST_READ (re-sent until answered) -> (value as PX4 sent it, MAV_PARAM_TYPE)."""
        self._wanted_params.add(name)
        self.tel.params.pop(name, None)
        msg = MAV.MAVLink_param_request_read_message(self.target_system, self.target_component, name.encode(), -1)
        if not self._send_until(msg, lambda: name in self.tel.params, timeout):
            raise OffboardError(f"PX4 has no parameter {name} (no PARAM_VALUE within {timeout:.1f} s)")
        return self.tel.params[name]

    def read_param_value(self, name: str, timeout: float = PARAM_TIMEOUT_S) -> float:
        """The parameter's value (PX4 sends int parameters byte-wise in the float field: decoded here)."""
        wire, ptype = self.read_param(name, timeout)
        if ptype == MAV.MAV_PARAM_TYPE_REAL32:
            return float(wire)
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])

    def set_param(self, name: str, value: float, timeout: float = PARAM_TIMEOUT_S) -> None:
        """PARAM_SET with PX4's byte-wise int encoding, re-sent until PX4 echoes the new value (PARAM_VALUE)."""
        if not math.isfinite(float(value)):
            raise OffboardError(f"refusing to set PX4 parameter {name} to {value}")
        ptype = self.read_param(name, timeout)[1]
        if ptype == MAV.MAV_PARAM_TYPE_REAL32:
            wire = float(value)
        else:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        self.tel.params.pop(name, None)
        msg = MAV.MAVLink_param_set_message(self.target_system, self.target_component, name.encode(), wire, ptype)
        bits = struct.pack("<f", wire)
        if not self._send_until(msg, lambda: name in self.tel.params
                                and struct.pack("<f", self.tel.params[name][0]) == bits, timeout):
            raise OffboardError(f"PX4 did not confirm {name} = {value}")

    # ------------------------------------------------------------------ setpoints
    def send_rates(self, rates_flu: np.ndarray, thrust: float) -> None:
        """One body-rate setpoint. Its own guard (whatever was checked upstream): a non-finite value raises
        UnsafeCommand and nothing is sent; rates beyond ``rate_bounds`` and thrust outside 0..1 are clipped."""
        rates = np.asarray(rates_flu, dtype=float).reshape(-1)
        thrust = float(thrust)
        if rates.shape != (3,) or not np.all(np.isfinite(rates)) or not math.isfinite(thrust):
            self.setpoints_refused += 1
            raise UnsafeCommand(f"refusing setpoint rates {rates.tolist()} rad/s, thrust {thrust}: "
                                "expected 3 finite rates and a finite thrust")
        clipped_rates = np.clip(rates, -self.rate_bounds, self.rate_bounds)
        clipped_thrust = min(max(thrust, 0.0), 1.0)
        if clipped_thrust != thrust or np.any(clipped_rates != rates):
            self.setpoints_clipped += 1
        t_ms = int((self.clock() - self._t0) * 1000)
        self.link.send(px4_msgs.set_attitude_target_rates(t_ms, clipped_rates, clipped_thrust, self.target_system,
                                                          self.target_component))
        self.setpoints_sent += 1

