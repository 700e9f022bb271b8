"""Sensor model of the PX4 lockstep bridge: true state -> what an IMU, magnetometer, barometer and GPS report.

PX4 needs noisy values (its DataValidator marks a sensor stale after 100 identical readings), readings in
PX4's frames (accel/gyro/mag body FRD, velocities NED) and a geodetic position. The world's origin is placed at
``home`` (default PX4's SITL home in Zurich) on a local tangent plane, which is exact enough for a 100 m arena.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil import frames
from hil.state import VehicleState
from quadrace.rotations import quat_to_matrix

EARTH_RADIUS = 6_378_137.0  # m (WGS-84 equatorial; tangent-plane approximation)


@dataclass(frozen=True)
class SensorConfig:
    """Noise standard deviations and the site. Defaults are the values measured healthy in PX4."""

    accel_noise: float = 0.02  # m/s^2
    gyro_noise: float = 0.002  # rad/s
    mag_noise: float = 0.002  # gauss
    baro_noise: float = 1.0  # Pa
    gps_pos_noise: float = 0.0  # m (0: the EKF still sees the baro/accel noise; GPS jitter only slows tests)
    home_lat: float = 47.397742  # deg
    home_lon: float = 8.545594  # deg
    home_alt: float = 488.0  # m AMSL of the world's z = 0
    # Earth field at home in NED, gauss (WMM at Zurich: 0.48 G, inclination 63.4 deg, declination 3 deg).
    mag_ned: tuple[float, float, float] = (0.2147, 0.0113, 0.4292)


@dataclass(frozen=True)
class ImuReading:
    """One HIL_SENSOR sample in PX4's units and frames."""

    accel_frd: np.ndarray  # (3,) m/s^2 specific force
    gyro_frd: np.ndarray  # (3,) rad/s
    mag_frd: np.ndarray  # (3,) gauss
    abs_pressure_hpa: float
    pressure_alt: float  # m AMSL
    temperature: float  # deg C


@dataclass(frozen=True)
class GpsReading:
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    vel_ned: np.ndarray  # (3,) m/s


def isa_pressure(alt_amsl: float) -> float:
    """International Standard Atmosphere static pressure (Pa) at an altitude (m), troposphere."""
    return 101325.0 * (1.0 - 2.25577e-5 * alt_amsl) ** 5.25588


class SensorModel:
    """Stateful (seeded noise) map from true states to sensor readings."""

    def __init__(self, config: SensorConfig | None = None, seed: int = 0, gravity: float = 9.81):
        self.cfg = config or SensorConfig()
        self.rng = np.random.default_rng(seed)
        self.gravity = gravity
        self._mag_enu = frames.ned_to_enu(np.array(self.cfg.mag_ned))

    def imu(self, s: VehicleState, accel_world: np.ndarray, f_body: np.ndarray | None = None) -> ImuReading:
        """``accel_world`` (3,) m/s^2 is the true world acceleration (includes contact forces: on the ground the
        accelerometer must read +g up, which an aero-only specific force would miss). ``f_body`` (3,) m/s^2 body
        FLU, when given, is the specific force itself (the world's delta velocity over the step: exact for a
        rotating vehicle) and ``accel_world`` is not used."""
        c = self.cfg
        R = quat_to_matrix(s.q)  # body FLU -> world ENU
        if f_body is None:
            f_body = R.T @ (np.asarray(accel_world) + np.array([0.0, 0.0, self.gravity]))
        mag_body = R.T @ self._mag_enu
        alt = c.home_alt + float(s.p[2])
        n = self.rng.normal
        return ImuReading(
            accel_frd=frames.flu_to_frd(f_body) + n(0.0, c.accel_noise, 3),
            gyro_frd=frames.flu_to_frd(s.omega) + n(0.0, c.gyro_noise, 3),
            mag_frd=frames.flu_to_frd(mag_body) + n(0.0, c.mag_noise, 3),
            abs_pressure_hpa=(isa_pressure(alt) + n(0.0, c.baro_noise)) / 100.0,
            pressure_alt=alt,
            temperature=15.0 - 0.0065 * alt,
        )

    def gps(self, s: VehicleState) -> GpsReading:
        lat, lon, alt = self.geodetic(s.p)
        if self.cfg.gps_pos_noise:
            e = self.rng.normal(0.0, self.cfg.gps_pos_noise, 3)
            lat, lon, alt = self.geodetic(s.p + e)
        return GpsReading(lat_deg=lat, lon_deg=lon, alt_m=alt, vel_ned=frames.enu_to_ned(s.v))

    def geodetic(self, p_enu: np.ndarray) -> tuple[float, float, float]:
        """World ENU (3,) m -> latitude, longitude (deg), altitude AMSL (m) on the tangent plane at home."""
        c = self.cfg
        lat = c.home_lat + np.degrees(p_enu[1] / EARTH_RADIUS)
        lon = c.home_lon + np.degrees(p_enu[0] / (EARTH_RADIUS * np.cos(np.radians(c.home_lat))))
        return float(lat), float(lon), float(c.home_alt + p_enu[2])

    def local(self, lat: float, lon: float, alt: float) -> np.ndarray:
        """Inverse of ``geodetic``: (deg, deg, m AMSL) -> world ENU (3,) m."""
        c = self.cfg
        north = np.radians(lat - c.home_lat) * EARTH_RADIUS
        east = np.radians(lon - c.home_lon) * EARTH_RADIUS * np.cos(np.radians(c.home_lat))
        return np.array([east, north, alt - c.home_alt])
