"""Builders and decoders of the MAVLink messages we exchange with PX4 (fields, units, scaling in one place).

Sim -> PX4: HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION, ODOMETRY (emulated or real mocap).
Offboard -> PX4: SET_ATTITUDE_TARGET (body rates), COMMAND_LONG, HEARTBEAT, PARAM_SET.
PX4 -> us: HIL_ACTUATOR_CONTROLS, HEARTBEAT (mode/armed), ODOMETRY, COMMAND_ACK, STATUSTEXT.
Units/scales are PX4's (accel m/s^2, gyro rad/s, mag gauss, pressure hPa, GPS degE7/mm/cm/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil import frames
from hil.mavlink_io import MAV
from hil.sensors import GpsReading, ImuReading
from hil.state import VehicleState
from quadrace.rotations import quat_to_matrix

# HIL_SENSOR.fields_updated bits (PX4 SimulatorMavlink.hpp SensorSource)
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000
FIELDS_ALL = FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELDS_BARO

PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_AUTO_LOITER = 3  # "Hold"
PX4_SUB_MODE_AUTO_LAND = 6
TYPEMASK_ATTITUDE_IGNORE = 128  # SET_ATTITUDE_TARGET: use body rates + thrust


def _i16(x: float) -> int:
    return int(np.clip(round(x), -32768, 32767))


def hil_sensor(time_usec: int, r: ImuReading, sensor_id: int = 0, fields: int = FIELDS_ALL) -> Any:
    a, g, m = r.accel_frd, r.gyro_frd, r.mag_frd
    return MAV.MAVLink_hil_sensor_message(
        time_usec, a[0], a[1], a[2], g[0], g[1], g[2], m[0], m[1], m[2],
        r.abs_pressure_hpa, 0.0, r.pressure_alt, r.temperature, fields, sensor_id,
    )


def hil_gps(time_usec: int, r: GpsReading, satellites: int = 12) -> Any:
    vn, ve, vd = r.vel_ned
    ground = math.hypot(vn, ve)
    cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100)) if ground > 0.1 else 65535
    return MAV.MAVLink_hil_gps_message(
        time_usec, 3, int(round(r.lat_deg * 1e7)), int(round(r.lon_deg * 1e7)), int(round(r.alt_m * 1000)),
        30, 40, int(round(ground * 100)), _i16(vn * 100), _i16(ve * 100), _i16(vd * 100), cog, satellites, 0, 0,
    )


def hil_state_quaternion(time_usec: int, s: VehicleState, accel_world: np.ndarray, lat: float, lon: float,
                         alt: float) -> Any:
    """Ground truth for PX4's *_groundtruth topics (logs only; PX4 does not estimate from it)."""
    q = frames.quat_enu_flu_to_ned_frd(s.q)
    w = frames.flu_to_frd(s.omega)
    v = frames.enu_to_ned(s.v) * 100.0
    a = frames.enu_to_ned(accel_world) / 9.80665 * 1000.0  # mG, world-frame (the field is loosely specified)
    return MAV.MAVLink_hil_state_quaternion_message(
        time_usec, [float(x) for x in q], w[0], w[1], w[2], int(round(lat * 1e7)), int(round(lon * 1e7)),
        int(round(alt * 1000)), _i16(v[0]), _i16(v[1]), _i16(v[2]), 0, 0, _i16(a[0]), _i16(a[1]), _i16(a[2]),
    )


def odometry(time_usec: int, s: VehicleState, pos_var: float = 1e-4, ang_var: float = 1e-4,
             vel_var: float = 1e-3, reset_counter: int = 0) -> Any:
    """Mocap pose + velocity for EKF2: LOCAL_NED pose, velocity in LOCAL_NED, estimator_type VISION (EKF2 fuses
    VISION; it ignores MOCAP and ATT_POS_MOCAP)."""
    p = frames.enu_to_ned(s.p)
    q = frames.quat_enu_flu_to_ned_frd(s.q)
    v = frames.enu_to_ned(s.v)
    w = frames.flu_to_frd(s.omega)
    nan21 = [float("nan")] * 21
    pose_cov = list(nan21)
    vel_cov = list(nan21)
    # upper-triangular 6x6 row-major: diagonal indices 0, 6, 11, 15, 18, 20
    for k, var in zip((0, 6, 11, 15, 18, 20), (pos_var,) * 3 + (ang_var,) * 3, strict=True):
        pose_cov[k] = var
    for k, var in zip((0, 6, 11), (vel_var,) * 3, strict=True):
        vel_cov[k] = var
    return MAV.MAVLink_odometry_message(
        time_usec, MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_LOCAL_NED, p[0], p[1], p[2], [float(x) for x in q],
        v[0], v[1], v[2], w[0], w[1], w[2], pose_cov, vel_cov, reset_counter, MAV.MAV_ESTIMATOR_TYPE_VISION, 100,
    )


def decode_odometry(msg: Any, t: float) -> VehicleState | None:
    """PX4's ODOMETRY telemetry (LOCAL_NED pose, velocity frame per child_frame_id) -> our VehicleState.

    Returns None for frames we do not handle (so a caller can count them rather than fly on a wrong frame).
    """
    if msg.frame_id not in (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_LOCAL_FRD):
        return None
    q_ned = np.array(msg.q, dtype=float)
    if not np.all(np.isfinite(q_ned)) or np.linalg.norm(q_ned) < 1e-6:
        return None
    q = frames.quat_ned_frd_to_enu_flu(q_ned)
    p = frames.ned_to_enu(np.array([msg.x, msg.y, msg.z]))
    v_raw = np.array([msg.vx, msg.vy, msg.vz])
    if msg.child_frame_id == MAV.MAV_FRAME_BODY_FRD:
        v = quat_to_matrix(q) @ frames.frd_to_flu(v_raw)
    else:
        v = frames.ned_to_enu(v_raw)
    omega = frames.frd_to_flu(np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))
    return VehicleState(t=t, p=p, q=q, v=v, omega=omega)


@dataclass(frozen=True)
class ActuatorControls:
    """PX4's HIL_ACTUATOR_CONTROLS: motor commands in [0, 1] (PX4 motor order = our rotor order), armed flag."""

    time_usec: int
    motors: np.ndarray  # (4,) in [0, 1]
    armed: bool
    lockstep: bool


def decode_actuator_controls(msg: Any, num_motors: int = 4) -> ActuatorControls:
    u = np.nan_to_num(np.asarray(msg.controls[:num_motors], dtype=float), nan=0.0)
    return ActuatorControls(
        time_usec=int(msg.time_usec),
        motors=np.clip(u, 0.0, 1.0),
        armed=bool(msg.mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED),
        lockstep=bool(msg.flags & 1),
    )


@dataclass(frozen=True)
class Px4Mode:
    armed: bool
    main_mode: int
    sub_mode: int

    @property
    def offboard(self) -> bool:
        return self.main_mode == PX4_MAIN_MODE_OFFBOARD

    @property
    def name(self) -> str:
        names = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
        auto = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW", 9: "PRECLAND"}
        if self.main_mode == PX4_MAIN_MODE_AUTO:
            return "AUTO_" + auto.get(self.sub_mode, str(self.sub_mode))
        return names.get(self.main_mode, f"MODE_{self.main_mode}")


def decode_heartbeat(msg: Any) -> Px4Mode:
    cm = int(msg.custom_mode)
    return Px4Mode(armed=bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED), main_mode=(cm >> 16) & 0xFF,
                   sub_mode=(cm >> 24) & 0xFF)


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


def set_attitude_target_rates(time_boot_ms: int, rates_flu: np.ndarray, thrust: float, target_system: int = 1,
                              target_component: int = 0) -> Any:
    """Body-rate setpoint: rates (3,) rad/s body FLU (converted to FRD here), thrust normalized 0..1."""
    w = frames.flu_to_frd(np.asarray(rates_flu, dtype=float))
    return MAV.MAVLink_set_attitude_target_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
        float(w[0]), float(w[1]), float(w[2]), float(np.clip(thrust, 0.0, 1.0)),
    )


def command_long(command: int, params: tuple[float, ...] = (), target_system: int = 1,
                 target_component: int = 1, confirmation: int = 0) -> Any:
    p = list(params) + [0.0] * (7 - len(params))
    return MAV.MAVLink_command_long_message(target_system, target_component, command, confirmation, *p)


def gcs_heartbeat() -> Any:
    return MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE, 3)
