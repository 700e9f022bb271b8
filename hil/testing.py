"""Scripted MAVLink peers standing in for PX4 in tests and dry runs (loopback only, deterministic)."""

from __future__ import annotations

import threading
import time

import numpy as np

from hil.mavlink_io import MAV, LinkError, MavLink


class ScriptedPx4Simulator(threading.Thread):
    """Plays PX4's simulator_mavlink side: connects to the bridge, answers every HIL_SENSOR with one
    HIL_ACTUATOR_CONTROLS produced by ``motors(msg) -> (u (4,), armed)``; stops answering after ``answer_steps``."""

    def __init__(self, port: int, motors, answer_steps: int | None = None, ask_ground_truth_us: int = 0):
        super().__init__(daemon=True)
        self.port, self.motors, self.answer_steps = port, motors, answer_steps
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
                    link.send(MAV.MAVLink_hil_actuator_controls_message(m.time_usec, controls,
                                                                        (128 if armed else 0) | 1, 1))
                    answered += 1
        except LinkError:
            pass
        finally:
            link.close()

    def of_type(self, kind: str) -> list:
        return [m for m in self.received if m.get_type() == kind]
