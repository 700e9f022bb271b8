"""Hand-written body-rate controllers: take-off/landing/hold phases and a stand-in racing policy.

Both output the env action [c (m/s^2), wx, wy, wz (rad/s, body FLU)] like a trained policy, so the flight loop and
PX4 see the same interface whether a checkpoint exists or not. Geometric control (Lee et al. 2010): desired
acceleration -> thrust axis + yaw -> attitude error -> proportional body rates.
"""

from __future__ import annotations

import numpy as np

from hil.state import VehicleState
from quadrace.drone import DroneParams
from quadrace.rotations import quat_to_matrix
from quadrace.track import Track


class PositionController:
    """Track p_ref / v_ref / yaw_ref (world ENU). Gains in 1/s^2 (kp), 1/s (kd, k_att)."""

    def __init__(self, drone: DroneParams, kp: float = 4.0, kd: float = 3.0,
                 k_att: tuple[float, float, float] = (8.0, 8.0, 3.0), max_tilt_deg: float = 45.0):
        self.drone, self.kp, self.kd = drone, kp, kd
        self.k_att = np.asarray(k_att)
        self.max_lateral = drone.gravity * np.tan(np.radians(max_tilt_deg))

    def accel_to_action(self, s: VehicleState, a_des: np.ndarray, yaw_ref: float) -> np.ndarray:
        d = self.drone
        a = np.asarray(a_des, dtype=float) + np.array([0.0, 0.0, d.gravity])
        lat = np.linalg.norm(a[:2])
        if lat > self.max_lateral:
            a[:2] *= self.max_lateral / lat
        a[2] = max(a[2], 0.3 * d.gravity)
        R = quat_to_matrix(s.q)
        z_des = a / np.linalg.norm(a)
        x_c = np.array([np.cos(yaw_ref), np.sin(yaw_ref), 0.0])
        y_des = np.cross(z_des, x_c)
        y_des /= np.linalg.norm(y_des)
        R_des = np.column_stack([np.cross(y_des, z_des), y_des, z_des])
        E = 0.5 * (R_des.T @ R - R.T @ R_des)
        e_R = np.array([E[2, 1], E[0, 2], E[1, 0]])
        rates = np.clip(-self.k_att * e_R, -d.rate_limits, d.rate_limits)
        c = float(np.clip(a @ R[:, 2], 0.0, d.accel_max))
        return np.concatenate([[c], rates])

    def act(self, s: VehicleState, p_ref: np.ndarray, v_ref: np.ndarray | None = None,
            yaw_ref: float = 0.0) -> np.ndarray:
        v_ref = np.zeros(3) if v_ref is None else v_ref
        return self.accel_to_action(s, self.kp * (p_ref - s.p) + self.kd * (v_ref - s.v), yaw_ref)


class BrakeController:
    """Stop from racing speed at constant height (the end of a race, or a geofence breach at speed).

    Desired acceleration ``-kd v`` horizontally (capped by ``max_tilt_deg``: g tan 60 deg = 17 m/s^2) and a height
    hold vertically, through the geometric controller. The thrust never drops below what holds altitude at the
    current tilt, ``a_z / cos(tilt)`` with ``a_z`` the height hold's vertical demand (~g; capped at the drone's
    maximum; no floor beyond 75 deg, where no thrust can hold altitude): the plain geometric law commands
    ``c = a . z_body = 0`` while a vehicle pitched forward at racing attitude turns round to brake, and it drops
    (tests/test_hil_brake.py). At any tilt the collective stays >= ``min_collective_g``
    g: a PX4 without airmode (MC_AIRMODE 0) has no torque at zero thrust and cannot turn round a vehicle that
    the brake meets banked beyond 75 deg (docs/results.md, PX4 SITL).
    """

    def __init__(self, drone: DroneParams, kd: float = 2.0, kz: float = 4.0, max_tilt_deg: float = 60.0,
                 reaction_s: float = 0.3, decel_efficiency: float = 0.8, margin: float = 1.15,
                 min_collective_g: float = 0.5):
        self.drone, self.kd, self.kz = drone, kd, kz
        self.min_collective = min_collective_g * drone.gravity  # m/s^2
        self.reaction_s, self.margin = reaction_s, margin
        self.ctrl = PositionController(drone, kp=0.0, kd=kd, max_tilt_deg=max_tilt_deg)
        # m/s^2: the tilt cap's g tan(60 deg) = 17, less what the height hold and the turn-round take
        self.decel = decel_efficiency * drone.gravity * np.tan(np.radians(max_tilt_deg))

    def stopping_distance(self, speed: float | np.ndarray) -> np.ndarray:
        """Upper bound of the horizontal distance (m) to stop from ``speed`` (m/s): ``reaction_s`` at speed (the
        turn-round from racing attitude, which still accelerates), constant ``decel`` down to
        ``v1 = decel / kd``, then the exponential tail ``v1 / kd``; times ``margin``. The constants are fitted
        to the world without drag (the worst case) with margin: tests/test_hil_brake.py measures 5-25 m/s on
        nominal and realistic (e.g. 20 m/s from 60 deg nose-down: 20.7 m nominal, 11.4 m realistic; bound 25.8)."""
        v = np.abs(np.asarray(speed, dtype=float))
        v1 = np.minimum(v, self.decel / self.kd)
        return self.margin * (v * self.reaction_s + (v ** 2 - v1 ** 2) / (2.0 * self.decel) + v1 / self.kd)

    def thrust_floor(self, s: VehicleState, a_z: float) -> float:
        """Collective (m/s^2) whose vertical part is the height hold's ``a_z`` (gravity included) at this tilt."""
        cos_tilt = float(quat_to_matrix(s.q)[2, 2])
        if cos_tilt <= 0.25:
            return 0.0
        return min(a_z / cos_tilt, self.drone.accel_max)

    def act(self, s: VehicleState, z_hold: float) -> np.ndarray:
        R = quat_to_matrix(s.q)
        a_des = -self.kd * s.v
        a_des[2] += self.kz * (z_hold - s.p[2])
        action = self.ctrl.accel_to_action(s, a_des, yaw_ref=float(np.arctan2(R[1, 0], R[0, 0])))
        a_z = max(a_des[2] + self.drone.gravity, 0.3 * self.drone.gravity)  # as accel_to_action limits it
        action[0] = max(action[0], self.thrust_floor(s, a_z), self.min_collective)
        return action


class GateFollower:
    """Fly through the track's gates in order at ``speed``: aim at a point ``lead`` m behind the next gate's
    centre, hold the gate's height, face the direction of travel. Counts passes with ``Track.crossed``."""

    def __init__(self, drone: DroneParams, track: Track, speed: float = 3.0, lead: float = 1.0):
        self.ctrl = PositionController(drone)
        self.track, self.speed, self.lead = track, speed, lead
        self.gate_idx = 0
        self._p_prev: np.ndarray | None = None

    def act(self, s: VehicleState) -> np.ndarray:
        t = self.track
        if self._p_prev is not None and bool(t.crossed(np.array([self.gate_idx]), self._p_prev[None], s.p[None])[0]):
            self.gate_idx += 1
        self._p_prev = s.p.copy()
        g = self.gate_idx % t.num_gates
        aim = t.gate_pos[g] + self.lead * t.gate_rot[g][:, 0]
        to = aim - s.p
        v_ref = self.speed * to / max(np.linalg.norm(to), 1e-6)
        a_des = 3.0 * (v_ref - s.v)
        a_des[2] += 4.0 * (t.gate_pos[g][2] - s.p[2])
        yaw = float(np.arctan2(v_ref[1], v_ref[0]))
        return self.ctrl.accel_to_action(s, a_des, yaw)
