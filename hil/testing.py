"""Scripted MAVLink peers standing in for PX4 in tests and dry runs (loopback only, deterministic)."""

from __future__ import annotations

import threading
import time

import numpy as np

from hil.mavlink_io import MAV, LinkError, MavLink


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
    ODOMETRY at 50 Hz. Rules mirror px4_notes §5c: OFFBOARD needs >= ``stream_needed`` s of setpoints; arming is
    denied while ``deny_arm`` (with a STATUSTEXT reason); Land disarms after ``land_s``; setpoints stopping for
    ``loss_s`` while in OFFBOARD -> AUTO_LAND (COM_OBL_RC_ACT = 4)."""

    def __init__(self, gcs_port: int, deny_arm: str | None = None, stream_needed: float = 1.0,
                 land_s: float = 0.5, loss_s: float = 0.5, silent_after: float | None = None):
        super().__init__(daemon=True)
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
        self.link.send(msg)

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
        elif kind == "PARAM_REQUEST_READ":
            name = m.param_id.rstrip("\x00")
            if name in self.params or name.startswith(("CA_", "MC_", "COM_", "THR_", "NAV_", "MPC_")):
                v, t = self.params.get(name, (0.0, 9))
                self._send(MAV.MAVLink_param_value_message(name.encode(), v, t, 100, 0))
        elif kind == "PARAM_SET":
            name = m.param_id.rstrip("\x00")
            self.params[name] = (m.param_value, m.param_type)
            self._send(MAV.MAVLink_param_value_message(name.encode(), m.param_value, m.param_type, 100, 0))

    def _ack(self, command: int, result: int) -> None:
        self._send(MAV.MAVLink_command_ack_message(command, result, 0, 0, 255, 190))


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
