"""Stand-ins for PX4 in tests and dry runs: scripted MAVLink peers (loopback only, deterministic) and an in-process
flight target (``InProcessTarget``: no sockets, simulated time)."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from hil.controllers import PositionController
from hil.flight_target import PumpedWaits, TargetError, TargetMode
from hil.mavlink_io import MAV, LinkError, MavLink
from hil.state import VehicleState
from quadrace.drone import DroneParams
from quadrace.rotations import quat_from_axis_angle, quat_from_yaw, quat_multiply


class ScriptedPx4Simulator(threading.Thread):
    """Plays PX4's simulator_mavlink side: connects to the bridge, answers every HIL_SENSOR with one
    HIL_ACTUATOR_CONTROLS produced by ``motors(msg) -> (u (4,), armed)``; stops answering after ``answer_steps``."""

    def __init__(self, port: int, motors, answer_steps: int | None = None, ask_ground_truth_us: int = 0,
                 junk_before_reply: bytes = b""):
        super().__init__(daemon=True)
        self.port, self.motors, self.answer_steps = port, motors, answer_steps
        self.junk = junk_before_reply  # e.g. a truncated frame header: the bridge must still find the reply
        self.ask_gt = ask_ground_truth_us
        self.received: list = []
        self.stop_flag = threading.Event()
        self.error: Exception | None = None

    def run(self) -> None:
        link = None
        for _ in range(100):
            try:
                link = MavLink(f"tcp://127.0.0.1:{self.port}", 1, 1, connect_timeout=1.0)
                break
            except LinkError:
                time.sleep(0.02)
        if link is None:
            self.error = LinkError("scripted PX4 could not connect")
            return
        link.send(MAV.MAVLink_heartbeat_message(0, MAV.MAV_AUTOPILOT_PX4, 0, 0, 0, 3))  # PX4's first message
        if self.ask_gt:
            link.send(MAV.MAVLink_command_long_message(0, 0, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                       MAV.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, self.ask_gt,
                                                       0, 0, 0, 0, 0))
        answered = 0
        try:
            while not self.stop_flag.is_set():
                for m in link.poll(0.05):
                    self.received.append(m)
                    if m.get_type() != "HIL_SENSOR":
                        continue
                    if self.answer_steps is not None and answered >= self.answer_steps:
                        continue
                    u, armed = self.motors(m)
                    controls = list(np.asarray(u, dtype=float)) + [0.0] * 12
                    if self.junk:
                        link.send_bytes(self.junk)
                    link.send(MAV.MAVLink_hil_actuator_controls_message(m.time_usec, controls,
                                                                        (128 if armed else 0) | 1, 1))
                    answered += 1
        except LinkError:
            pass
        finally:
            link.close()

    def of_type(self, kind: str) -> list:
        return [m for m in self.received if m.get_type() == kind]


class ScriptedPx4Offboard(threading.Thread):
    """Plays PX4's offboard side on UDP: heartbeats with mode/armed, ACKs for arm / set mode / land, params,
    ODOMETRY at 50 Hz. Rules mirror PX4's: OFFBOARD needs >= ``stream_needed`` s of setpoints; arming is
    denied while ``deny_arm`` (with a STATUSTEXT reason); Land disarms after ``land_s``; setpoints stopping for
    ``loss_s`` while in OFFBOARD -> AUTO_LAND (COM_OBL_RC_ACT = 4)."""

    def __init__(self, gcs_port: int, deny_arm: str | None = None, stream_needed: float = 1.0,
                 land_s: float = 0.5, loss_s: float = 0.5, silent_after: float | None = None,
                 lose_param_msgs: int = 0):
        """``lose_param_msgs``: this many parameter requests / sets are lost on the way (never answered)."""
        super().__init__(daemon=True)
        self.lose_param_msgs = lose_param_msgs
        self.param_msgs = 0  # parameter requests and sets received, lost ones included
        self.link = MavLink(f"udpout://127.0.0.1:{gcs_port}", 1, 1)
        self.deny_arm, self.stream_needed, self.land_s, self.loss_s = deny_arm, stream_needed, land_s, loss_s
        self.silent_after = silent_after
        self.armed, self.main, self.sub = False, 4, 3  # AUTO_HOLD
        self.params: dict[str, tuple[float, int]] = {"COM_OBL_RC_ACT": (0.0, 6), "MPC_THR_HOVER": (0.5, 9)}
        self.stream_start: float | None = None
        self.last_sp = 0.0
        self.land_t: float | None = None
        self.setpoints: list = []
        self.commands: list[int] = []
        self.stop_flag = threading.Event()

    def _send(self, msg) -> None:
        try:
            self.link.send(msg)
        except LinkError:  # nobody listening yet (ICMP port unreachable): PX4 keeps sending too
            pass

    def run(self) -> None:
        from hil import px4_msgs
        from hil.state import VehicleState

        t0 = time.monotonic()
        next_hb = next_odo = 0.0
        while not self.stop_flag.is_set():
            now = time.monotonic() - t0
            if self.silent_after is not None and now > self.silent_after:
                time.sleep(0.01)
                continue
            if now >= next_hb:
                base = 1 | (128 if self.armed else 0)
                self._send(MAV.MAVLink_heartbeat_message(2, 12, base, px4_msgs.px4_custom_mode(self.main, self.sub),
                                                         4, 3))
                next_hb = now + 0.1
            if now >= next_odo:
                s = VehicleState(t=0, p=np.array([0.0, 0.0, 1.0]), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3))
                self._send(px4_msgs.odometry(int(now * 1e6), s))
                self._send(MAV.MAVLink_gps_global_origin_message(473977420, 85455940, 488000, 0))
                next_odo = now + 0.02
            if self.main == 6 and now - self.last_sp > self.loss_s:  # offboard loss failsafe -> Land
                self.main, self.sub, self.land_t = 4, 6, now
            if self.land_t is not None and now - self.land_t > self.land_s:
                self.armed, self.land_t = False, None
            for m in self.link.poll(0.005):
                self._handle(m, now)
        self.link.close()

    def _handle(self, m, now: float) -> None:
        kind = m.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            if self.stream_start is None or now - self.last_sp > 0.5:
                self.stream_start = now
            self.last_sp = now
            self.setpoints.append(m)
        elif kind == "COMMAND_LONG":
            self.commands.append(m.command)
            result = 0
            if m.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
                if m.param1 == 1 and self.deny_arm:
                    result = 1
                    self._ack(m.command, result)
                    self._send(MAV.MAVLink_statustext_message(4, f"Preflight Fail: {self.deny_arm}".encode()))
                    return
                self.armed = m.param1 == 1
            elif m.command == MAV.MAV_CMD_DO_SET_MODE:
                streaming = self.stream_start is not None and now - self.last_sp < 0.5 and \
                    now - self.stream_start >= self.stream_needed
                if int(m.param2) == 6 and not streaming:
                    result = 1
                else:
                    self.main, self.sub = int(m.param2), int(m.param3)
            elif m.command == MAV.MAV_CMD_NAV_LAND:
                self.main, self.sub, self.land_t = 4, 6, now
            self._ack(m.command, result)
        elif kind in ("PARAM_REQUEST_READ", "PARAM_SET") and self.param_msgs < self.lose_param_msgs:
            self.param_msgs += 1  # lost
        elif kind == "PARAM_REQUEST_READ":
            self.param_msgs += 1
            name = m.param_id.rstrip("\x00")
            if name in self.params or name.startswith(("CA_", "MC_", "COM_", "THR_", "NAV_", "MPC_")):
                v, t = self.params.get(name, (0.0, 9))
                self._send(MAV.MAVLink_param_value_message(name.encode(), v, t, 100, 0))
        elif kind == "PARAM_SET":
            self.param_msgs += 1
            name = m.param_id.rstrip("\x00")
            self.params[name] = (m.param_value, m.param_type)
            self._send(MAV.MAVLink_param_value_message(name.encode(), m.param_value, m.param_type, 100, 0))

    def _ack(self, command: int, result: int) -> None:
        self._send(MAV.MAVLink_command_ack_message(command, result, 0, 0, 255, 190))


class ScriptedPx4Operator(threading.Thread):
    """Plays PX4's GCS link for the operator side (``hil.px4_operator``, MAVSDK) on UDP: heartbeats, the mission
    protocol for the geofence (upload and download, MAV_MISSION_TYPE_FENCE), parameters, commands (ACKed and
    recorded), the log protocol (LOG_REQUEST_LIST / LOG_REQUEST_DATA) serving ``ulog`` bytes.
    ``deny_fence``: the upload is refused (MISSION_ACK DENIED + a STATUSTEXT with this reason);
    ``shift_fence``: what is stored differs from what was sent by this many 1e-7 deg (a corrupted store)."""

    def __init__(self, port: int, ulog: bytes = b"ULog\x01" + bytes(range(256)) * 8, deny_fence: str | None = None,
                 shift_fence: int = 0):
        super().__init__(daemon=True)
        self.link = MavLink(f"udpout://127.0.0.1:{port}", 1, 1)
        self.ulog, self.deny_fence, self.shift_fence = ulog, deny_fence, shift_fence
        self.fence: list = []  # stored MISSION_ITEM_INTs
        self._incoming: list | None = None
        self.params: dict[str, tuple[float, int]] = {}
        self.commands: list = []
        self.texts: list[str] = []
        self.stop_flag = threading.Event()

    def run(self) -> None:
        next_hb = 0.0
        while not self.stop_flag.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self._send(MAV.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
                next_hb = now + 0.2
            for m in self.link.poll(0.01):
                self._handle(m)
        self.link.close()

    def _send(self, msg) -> None:
        try:
            self.link.send(msg)
        except LinkError:
            pass

    def _reply_to(self, m) -> tuple[int, int]:
        return m.get_srcSystem(), m.get_srcComponent()

    def _handle(self, m) -> None:
        kind = m.get_type()
        fence = getattr(m, "mission_type", None) == MAV.MAV_MISSION_TYPE_FENCE
        if kind == "MISSION_COUNT" and fence:
            if self.deny_fence:
                self._send(MAV.MAVLink_statustext_message(3, f"Geofence: {self.deny_fence}".encode()))
                self._send(MAV.MAVLink_mission_ack_message(*self._reply_to(m), MAV.MAV_MISSION_DENIED, m.mission_type))
                return
            self._incoming = [None] * m.count
            self._send(MAV.MAVLink_mission_request_int_message(*self._reply_to(m), 0, m.mission_type))
        elif kind == "MISSION_ITEM_INT" and fence and self._incoming is not None:
            if m.seq < len(self._incoming):
                m.x += self.shift_fence
                self._incoming[m.seq] = m
            missing = [i for i, it in enumerate(self._incoming) if it is None]
            if missing:
                self._send(MAV.MAVLink_mission_request_int_message(*self._reply_to(m), missing[0], m.mission_type))
            else:
                self.fence, self._incoming = self._incoming, None
                self._send(MAV.MAVLink_mission_ack_message(*self._reply_to(m), MAV.MAV_MISSION_ACCEPTED,
                                                          m.mission_type))
        elif kind == "MISSION_CLEAR_ALL" and fence:
            self.fence = []
            self._send(MAV.MAVLink_mission_ack_message(*self._reply_to(m), MAV.MAV_MISSION_ACCEPTED, m.mission_type))
        elif kind == "MISSION_REQUEST_LIST" and fence:
            self._send(MAV.MAVLink_mission_count_message(*self._reply_to(m), len(self.fence), m.mission_type))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and fence and m.seq < len(self.fence):
            it = self.fence[m.seq]
            self._send(MAV.MAVLink_mission_item_int_message(*self._reply_to(m), it.seq, it.frame, it.command, 0, 1,
                                                           it.param1, it.param2, it.param3, it.param4, it.x, it.y,
                                                           it.z, it.mission_type))
        elif kind == "PARAM_SET":
            name = m.param_id.rstrip("\x00")
            self.params[name] = (m.param_value, m.param_type)
            self._send(MAV.MAVLink_param_value_message(name.encode(), m.param_value, m.param_type, 100, 0))
        elif kind == "PARAM_REQUEST_READ":
            name = m.param_id.rstrip("\x00")
            if name in self.params:
                v, t = self.params[name]
                self._send(MAV.MAVLink_param_value_message(name.encode(), v, t, 100, 0))
        elif kind == "COMMAND_LONG":
            self.commands.append((m.command, m.param1, m.param2))
            self._send(MAV.MAVLink_command_ack_message(m.command, 0, 0, 0, *self._reply_to(m)))
        elif kind == "LOG_REQUEST_LIST":
            self._send(MAV.MAVLink_log_entry_message(1, 1, 1, 1766361600, len(self.ulog)))
        elif kind == "LOG_REQUEST_DATA" and m.id == 1:
            end = min(len(self.ulog), m.ofs + m.count)
            for ofs in range(m.ofs, end, 90):
                chunk = self.ulog[ofs:min(ofs + 90, end)]
                self._send(MAV.MAVLink_log_data_message(1, ofs, len(chunk), list(chunk) + [0] * (90 - len(chunk))))


def write_ulog(path, topics: dict[str, dict[str, np.ndarray]]) -> None:
    """A minimal PX4 ULog (format version 1: header, flag bits, formats, subscriptions, data) with the given
    topics: ``{name: {field: (S,) or (S, k) array}}``, ``timestamp`` (uint64 us) first, other fields float32
    (k > 1: a ``float[k]`` array field). Enough for pyulog to read, for tests of ``hil.ulog``."""
    import struct

    def msg(kind: bytes, payload: bytes) -> bytes:
        return struct.pack("<HB", len(payload), kind[0]) + payload

    out = [b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0), msg(b"B", bytes(16) + bytes(24))]
    for name, fields in topics.items():
        spec = ["uint64_t timestamp"] + [f"float{'' if np.ndim(v) == 1 else f'[{np.shape(v)[1]}]'} {k}"
                                         for k, v in fields.items() if k != "timestamp"]
        out.append(msg(b"F", f"{name}:{';'.join(spec)};".encode()))
    rows = []
    for msg_id, (name, fields) in enumerate(topics.items()):
        out.append(msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode()))
        ts = np.asarray(fields["timestamp"], dtype=np.uint64)
        for i, t in enumerate(ts):
            body = struct.pack("<HQ", msg_id, int(t))
            for k, v in fields.items():
                if k != "timestamp":
                    body += np.asarray(v[i], dtype="<f4").tobytes()
            rows.append((int(t), msg_id, msg(b"D", body)))
    out += [r[2] for r in sorted(rows, key=lambda r: (r[0], r[1]))]
    with open(path, "wb") as f:
        f.write(b"".join(out))


def rewrite_policy_file(src, dst, change=None, weights=None, reseal: bool = False):
    """Copy a policy file editing its manifest (``change(manifest)``) and/or arrays (``weights(arrays)``), as a
    careless user or an attacker would. ``reseal``: recompute the seal, so only the loader's field checks can
    catch the edit; otherwise the checksum must."""
    import io
    import json
    import zipfile

    from hil.policy_file import seal

    with zipfile.ZipFile(src) as zin:
        m = json.loads(zin.read("manifest.json"))
        arrays = {i.filename[len("weights/"):-4]: np.load(io.BytesIO(zin.read(i)))
                  for i in zin.infolist() if i.filename.startswith("weights/")}
    if change:
        change(m)
    if weights:
        weights(arrays)
    if reseal:
        m["sha256"] = seal(m, arrays)
    with zipfile.ZipFile(dst, "w") as zout:
        zout.writestr("manifest.json", json.dumps(m))
        for k, a in arrays.items():
            buf = io.BytesIO()
            np.save(buf, a)
            zout.writestr(f"weights/{k}.npy", buf.getvalue())
    return dst


class InProcessTarget(PumpedWaits):
    """A second ``hil.flight_target.FlightTarget``: a vehicle and its autopilot in this process, on simulated time
    (``clock``; ``pump(dt)`` advances it), so a whole flight runs in a second with no sockets.

    The vehicle: a rigid body whose body rates follow the setpoint with a first-order lag (``rate_tau`` s) and
    whose collective thrust is ``thrust * 4 T_max / m`` along body z (the inverse of ``hil.px4_params``'s map);
    the ground at z = 0 stops it. The autopilot follows the rules the scripted PX4 peers follow: OFFBOARD only after
    >= ``stream_needed`` s of setpoints, setpoints silent for ``loss_s`` in OFFBOARD -> its own Hold
    (``COM_OBL_RC_ACT`` 5) or Land, Land disarms ``land_s`` after touchdown, Hold holds position (idle on the
    ground), no disarm in the air unless forced, arming refused while ``deny_arm`` (with that reason as a status
    text). Its estimate is the true state at 100 Hz in its local frame (= world) and streams only once asked for
    (``request_streams``), as PX4's."""

    DT = 0.0025  # s: physics step (400 Hz, 8 per 50 Hz tick)
    ESTIMATE_PERIOD = 0.01  # s: 100 Hz, what the runtime asks PX4 for
    GROUND_Z = 0.02  # m: the land detector's "on the ground"

    def __init__(self, drone: DroneParams, start: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0,
                 stream_needed: float = 1.0, loss_s: float = 0.5, land_s: float = 0.5, land_speed: float = 0.7,
                 rate_tau: float = 0.03, deny_arm: str | None = None,
                 origin_lla: tuple[float, float, float] = (47.397742, 8.545594, 488.0)):
        self.drone = drone
        self.stream_needed, self.loss_s, self.land_s, self.land_speed = stream_needed, loss_s, land_s, land_speed
        self.rate_tau, self.deny_arm, self._origin = rate_tau, deny_arm, origin_lla
        self._us = 0  # simulated time in integer microseconds: every pump advances it (no float stall)
        self.p = np.array([start[0], start[1], 0.0])
        self.v, self.omega = np.zeros(3), np.zeros(3)
        self.q = np.asarray(quat_from_yaw(yaw), dtype=float)
        self.armed, self.main = False, "AUTO_HOLD"
        self.hold_point = self.p.copy()
        self.params: dict[str, float] = {"COM_OBL_RC_ACT": 0.0, "MPC_THR_HOVER": 0.5}
        self.rate_bounds = np.asarray(drone.rate_limits, dtype=float)
        self._autopilot = PositionController(drone)  # flies Hold and Land
        self._sp_rates, self._sp_thrust = np.zeros(3), 0.0
        self._stream_start: float | None = None
        self._last_sp = -math.inf
        self._ground_since: float | None = 0.0
        self._streams = self._origin_sent = False
        self._estimate: VehicleState | None = None
        self._next_estimate = 0.0
        self._texts: deque[str] = deque(maxlen=64)
        self._setpoints = 0
        self.external_states = 0  # mocap poses forwarded to the estimator (send_external_state)
        self.modes: list[str] = []  # every mode change, in order (for tests)
        self.commands: list[str] = []  # arm / disarm / offboard / hold / land, in order (accepted or not)
        self.max_altitude = 0.0

    # ------------------------------------------------------------------ time and physics
    def clock(self) -> float:
        return self._us * 1e-6

    def pump(self, timeout: float = 0.0) -> None:
        """Advance simulated time by ``timeout`` s (at least 1 us, so a wait loop always progresses)."""
        end = self._us + max(1, int(round(timeout * 1e6)))
        while self._us < end:
            step = min(end - self._us, int(self.DT * 1e6))
            self._step(step * 1e-6)
            self._us += step
            now = self.clock()
            if self._streams and now >= self._next_estimate:
                self._estimate = VehicleState(t=now, p=self.p.copy(), q=self.q.copy(), v=self.v.copy(),
                                              omega=self.omega.copy())
                self._next_estimate = now + self.ESTIMATE_PERIOD

    def _on_ground(self) -> bool:
        return bool(self.p[2] <= self.GROUND_Z and abs(self.v[2]) < 0.3)

    def _set_mode(self, name: str) -> None:
        if name != self.main:
            self.main = name
            self.modes.append(name)
            if name == "AUTO_HOLD":
                self.hold_point = self.p.copy()

    def _command(self, now: float) -> tuple[np.ndarray, float]:
        """(body rates rad/s FLU, collective m/s^2) that the autopilot puts through: ours in OFFBOARD, its own else."""
        d = self.drone
        if not self.armed:
            return np.zeros(3), 0.0
        if self.main == "OFFBOARD":
            if now - self._last_sp > self.loss_s:  # offboard loss failsafe: COM_OBL_RC_ACT 5 Hold, else Land
                self._set_mode("AUTO_HOLD" if self.params.get("COM_OBL_RC_ACT") == 5 else "AUTO_LAND")
            else:
                return self._sp_rates, self._sp_thrust * d.collective_thrust_max / d.mass
        s = VehicleState(t=now, p=self.p, q=self.q, v=self.v, omega=self.omega)
        if self._on_ground():
            return np.zeros(3), 0.0  # Hold / Land on the ground: motors at idle
        if self.main == "AUTO_LAND":
            a = self._autopilot.act(s, np.array([self.p[0], self.p[1], self.p[2]]),
                                    v_ref=np.array([0.0, 0.0, -self.land_speed]))
        else:
            a = self._autopilot.act(s, self.hold_point)
        return a[1:], float(a[0])

    def _step(self, dt: float) -> None:
        now, d = self.clock(), self.drone
        rates, c = self._command(now)
        self.omega = self.omega + (np.asarray(rates) - self.omega) * min(1.0, dt / self.rate_tau)
        rate = float(np.linalg.norm(self.omega))
        if rate > 0.0:
            dq = quat_from_axis_angle(self.omega / rate, np.array(rate * dt))
            self.q = quat_multiply(self.q, dq)  # body rates: the increment multiplies on the right
            self.q = self.q / np.linalg.norm(self.q)
        w, x, y, z = self.q
        body_z = np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])  # R(q) e_z
        acc = body_z * c - np.array([0.0, 0.0, d.gravity])
        self.v = self.v + acc * dt
        self.p = self.p + self.v * dt
        if self.p[2] <= 0.0:  # the ground: no sinking, no sliding
            self.p[2] = 0.0
            self.v = np.zeros(3) if self.v[2] <= 0.0 else self.v
        self.max_altitude = max(self.max_altitude, float(self.p[2]))
        on_ground = self._on_ground()
        if not on_ground:
            self._ground_since = None
        elif self._ground_since is None:
            self._ground_since = now
        if self.armed and self.main == "AUTO_LAND" and on_ground and now - self._ground_since >= self.land_s:
            self.armed = False  # the land detector disarms after touchdown
            self.commands.append("disarmed by land detector")

    # ------------------------------------------------------------------ connection (FlightTarget)
    def connect(self, timeout: float = 10.0) -> TargetMode:
        return self.mode()

    @property
    def vehicle_id(self) -> int:
        return 1

    def request_streams(self) -> None:
        self._streams = True

    def request_origin(self) -> None:
        self._origin_sent = True

    def set_origin(self, lat: float, lon: float, alt: float) -> None:
        self._origin, self._origin_sent = (lat, lon, alt), True

    def describe_link(self) -> str:
        return "in-process vehicle (no link)"

    def link_report(self) -> tuple[dict[str, Any], str | None]:
        return {"in_process": True}, None

    # ------------------------------------------------------------------ readings
    def estimate(self) -> VehicleState | None:
        return self._estimate

    def origin_lla(self) -> tuple[float, float, float] | None:
        return self._origin if self._origin_sent else None

    def mode(self) -> TargetMode:
        return TargetMode(armed=self.armed, offboard=self.main == "OFFBOARD", landing=self.main == "AUTO_LAND",
                          on_ground=self._on_ground() if self._streams else None, name=self.main,
                          holding=self.main == "AUTO_HOLD")

    def last_heard(self) -> float:
        return self.clock()  # the vehicle is always heard: it lives in this process

    def status_texts(self) -> list[str]:
        return list(self._texts)

    @property
    def setpoints_sent(self) -> int:
        return self._setpoints

    # ------------------------------------------------------------------ parameters
    def read_param_value(self, name: str, timeout: float = 3.0) -> float:
        return float(self.params.get(name, 0.0))  # a permissive table: unknown names read 0, like the scripted peer

    def set_param(self, name: str, value: float, timeout: float = 3.0) -> None:
        if not math.isfinite(float(value)):
            raise TargetError(f"refusing to set parameter {name} to {value}")
        self.params[name] = float(value)

    # ------------------------------------------------------------------ commands
    def arm(self, timeout: float = 3.0, retry_for: float = 0.0) -> None:
        deadline = self.clock() + retry_for
        while True:
            self.commands.append("arm")
            reason = self.deny_arm or (None if self._on_ground() else "not on the ground")
            if reason is None:
                self.armed = True
                return
            self._texts.append(f"Preflight Fail: {reason}")
            if self.clock() >= deadline:
                raise TargetError(f"the vehicle refused to arm: {reason}")
            self.stream_idle(1.0)

    def disarm(self, force: bool = False) -> bool:
        self.commands.append("disarm (forced)" if force else "disarm")
        if force or self._on_ground():
            self.armed = False
            return True
        self._texts.append("Disarming denied: not landed")
        return False

    def start_offboard(self) -> None:
        self.commands.append("offboard")
        now = self.clock()
        streaming = self._stream_start is not None and now - self._last_sp < 0.5 \
            and now - self._stream_start >= self.stream_needed
        if not streaming:
            raise TargetError(f"the vehicle refused OFFBOARD: no setpoint stream for {self.stream_needed:g} s")
        self._set_mode("OFFBOARD")

    def hold(self) -> None:
        self.commands.append("hold")
        self._set_mode("AUTO_HOLD")

    def land(self) -> bool:
        self.commands.append("land")
        self._set_mode("AUTO_LAND")
        return True

    # ------------------------------------------------------------------ setpoints
    def send_rates(self, rates_flu: np.ndarray, thrust: float) -> None:
        rates = np.asarray(rates_flu, dtype=float).reshape(-1)
        if rates.shape != (3,) or not np.all(np.isfinite(rates)) or not math.isfinite(float(thrust)):
            raise TargetError(f"refusing setpoint rates {rates.tolist()} rad/s, thrust {thrust}")
        now = self.clock()
        if self._stream_start is None or now - self._last_sp > 0.5:
            self._stream_start = now
        self._last_sp = now
        self._sp_rates = np.clip(rates, -self.rate_bounds, self.rate_bounds)
        self._sp_thrust = min(max(float(thrust), 0.0), 1.0)
        self._setpoints += 1

    def send_external_state(self, s: VehicleState) -> None:
        self.external_states += 1
