"""Motion capture on a real vehicle: the ``motioncapture`` client, a Kalman filter, and forwarding to PX4 EKF2.

- ``MocapClient``: vicon / optitrack / qualisys / vrpn through the optional ``motioncapture`` package (imported
  only here, only when used; a clear error says how to install it).
- ``MocapFilter``: constant-velocity Kalman filter (filterpy) per axis: mocap gives positions only; velocity comes
  from the filter, and the estimate is predicted forward by the known latency (mocap -> here), so the policy sees
  "now" rather than the camera exposure time. Attitude passes through (mocap attitude is already clean).
- Forwarding: the same pose goes to PX4 as ODOMETRY with estimator_type VISION at 30-50 Hz (``px4_msgs.odometry``);
  PX4 parameters for that are in docs/hil.md (EKF2_EV_CTRL=15, EKF2_HGT_REF=3, EKF2_EV_DELAY, ...).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hil.state import VehicleState
from quadrace import ConfigError

BACKENDS = ("vicon", "optitrack", "qualisys", "vrpn", "optitrack_closed_source", "nokov", "fzmotion", "motionanalysis")


@dataclass(frozen=True)
class MocapConfig:
    url: str  # e.g. vicon://192.168.1.10  (backend://host)
    body: str = "quad"  # rigid-body name in the mocap software
    latency: float = 0.010  # s, mocap exposure -> this process (compensated by prediction)
    pos_noise: float = 0.002  # m, measurement sd
    accel_noise: float = 5.0  # m/s^2, white-acceleration process noise sd (lag vs noise trade-off)


def parse_mocap_url(url: str) -> tuple[str, str]:
    backend, sep, host = url.partition("://")
    if not sep or not host or backend not in BACKENDS:
        raise ConfigError(f"bad --mocap {url!r}: expected BACKEND://HOST with BACKEND one of {', '.join(BACKENDS)}")
    return backend, host


class MocapFilter:
    """6-state constant-velocity KF per vehicle: x = [p (3), v (3)] world ENU; measurement = p."""

    def __init__(self, cfg: MocapConfig):
        from filterpy.kalman import KalmanFilter

        self.cfg = cfg
        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.kf.R = np.eye(3) * cfg.pos_noise**2
        self.kf.P = np.diag([1.0] * 3 + [10.0] * 3)
        self.t: float | None = None
        self.q = np.array([1.0, 0.0, 0.0, 0.0])

    @staticmethod
    def _fq(dt: float, sigma_a: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        g = np.concatenate([np.full(3, 0.5 * dt * dt), np.full(3, dt)])
        G = np.zeros((6, 3))
        G[:3] = np.eye(3) * g[0]
        G[3:] = np.eye(3) * g[3]
        return F, G @ G.T * sigma_a**2

    def update(self, t: float, p: np.ndarray, q: np.ndarray) -> None:
        """One mocap sample: time t (s, the sample's own clock), position (3,) m, attitude (4,) wxyz."""
        if self.t is None:
            self.kf.x = np.concatenate([p, np.zeros(3)])
        else:
            dt = t - self.t
            if dt <= 0:
                return  # duplicate/out-of-order frame
            self.kf.F, self.kf.Q = self._fq(dt, self.cfg.accel_noise)
            self.kf.predict()
            self.kf.update(np.asarray(p, dtype=float))
        self.t = t
        self.q = np.asarray(q, dtype=float) / np.linalg.norm(q)

    def estimate(self, now: float, omega: np.ndarray | None = None) -> VehicleState | None:
        """State predicted to ``now`` + latency compensation; ``t`` = the sample time (for staleness checks)."""
        if self.t is None:
            return None
        dt = max(0.0, now - self.t) + self.cfg.latency
        x = self.kf.x.copy()
        p = x[:3] + dt * x[3:]
        return VehicleState(t=self.t, p=p, q=self.q.copy(), v=x[3:].copy(),
                            omega=np.zeros(3) if omega is None else omega)


class MocapClient:
    """Polls one rigid body from a mocap system via ``motioncapture``; feeds a ``MocapFilter``."""

    def __init__(self, cfg: MocapConfig, connect_timeout: float = 5.0):
        backend, host = parse_mocap_url(cfg.url)
        try:
            import motioncapture
        except ImportError:
            raise ConfigError("--mocap needs the optional 'motioncapture' package: pip install motioncapture") from None
        try:
            self.mc = motioncapture.connect(backend, {"hostname": host})
        except Exception as exc:  # the bindings raise plain RuntimeError on an unreachable host
            raise ConfigError(f"mocap {cfg.url} unreachable: {exc}") from None
        self.cfg = cfg
        self.filter = MocapFilter(cfg)

    def poll(self) -> bool:
        """Wait for the next frame (blocking, like the library); returns whether our body was in it."""
        self.mc.waitForNextFrame()
        body = self.mc.rigidBodies.get(self.cfg.body)
        if body is None:
            return False
        q = body.rotation  # motioncapture gives w, x, y, z attributes
        self.filter.update(time.monotonic() - self.cfg.latency, np.array(body.position),
                           np.array([q.w, q.x, q.y, q.z]))
        return True
