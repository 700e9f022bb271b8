"""Motion capture on a real vehicle: the ``motioncapture`` client, a Kalman filter, and forwarding to PX4 EKF2.

- ``MocapClient``: vicon / optitrack / qualisys / vrpn through the optional ``motioncapture`` package (imported
  only here, only when used; a clear error says how to install it).
- ``MocapFilter``: constant-velocity Kalman filter (filterpy) per axis: mocap gives positions only; velocity comes
  from the filter, and the estimate is predicted forward by the known latency (mocap -> here), so the policy sees
  "now" rather than the camera exposure time. Attitude passes through (mocap attitude is already clean).
- Trust: a frame with a NaN/inf position or attitude, or with a position or time no flight can have (beyond
  ``MAX_POSITION_M`` / ``MAX_SAMPLE_TIME_S``, where the filter's arithmetic would overflow), never reaches the
  filter; a position the vehicle cannot have
  reached (implied speed above ``max_speed``, or an innovation beyond ``gate_sigma`` standard deviations *and*
  ``gate_min_m``) is rejected and counted, so one bad frame leaves the estimate unchanged (its ``t`` does not advance:
  a run of rejections shows up as stale state). ``max_rejects`` consecutive rejections reset the filter (the mocap
  really jumped, e.g. it re-identified the body): the next frame starts it again.
- Reading: ``MocapClient`` runs the library's blocking ``waitForNextFrame`` in its own thread into a bounded queue;
  ``poll()`` never blocks the control tick, so a stopped stream is seen by the stale-state check at the control rate.
- Forwarding: the same pose goes to PX4 as ODOMETRY with estimator_type VISION at 30-50 Hz (``px4_msgs.odometry``);
  PX4 parameters for that are in docs/hil.md (EKF2_EV_CTRL=15, EKF2_HGT_REF=3, EKF2_EV_DELAY, ...).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.extras import import_extra
from quadrace.track import MAX_COORD

# m: the simulator's coordinate bound (a track coordinate beyond it is a typo); a mocap volume is tens of metres
MAX_POSITION_M = MAX_COORD
MAX_SAMPLE_TIME_S = 1e9  # s: a sample's clock is the monotonic clock (uptime); 1e9 s is 30 years
BACKENDS = ("vicon", "optitrack", "qualisys", "vrpn", "optitrack_closed_source", "nokov", "fzmotion", "motionanalysis")


@dataclass(frozen=True)
class MocapConfig:
    url: str  # e.g. vicon://192.168.1.10  (backend://host)
    body: str = "quad"  # rigid-body name in the mocap software
    latency: float = 0.010  # s, mocap exposure -> this process (compensated by prediction)
    pos_noise: float = 0.002  # m, measurement sd
    accel_noise: float = 5.0  # m/s^2, white-acceleration process noise sd (lag vs noise trade-off)
    max_speed: float = 60.0  # m/s: a frame implying a faster move since the last accepted one is rejected
    gate_sigma: float = 30.0  # innovation gate (Mahalanobis distance) ...
    gate_min_m: float = 0.1  # ... that also exceeds this many metres (noise-level jumps always pass)
    max_rejects: int = 25  # consecutive rejected frames -> reset the filter (~0.1-0.25 s of mocap)
    queue: int = 64  # frames buffered between the reader thread and the control tick (oldest dropped)


def parse_mocap_url(url: str) -> tuple[str, str]:
    backend, sep, host = url.partition("://")
    if not sep or not host or backend not in BACKENDS:
        raise ConfigError(f"bad --mocap {url!r}: expected BACKEND://HOST with BACKEND one of {', '.join(BACKENDS)}")
    return backend, host


class MocapFilter:
    """6-state constant-velocity KF per vehicle: x = [p (3), v (3)] world ENU; measurement = p."""

    def __init__(self, cfg: MocapConfig):
        KalmanFilter = import_extra("filterpy.kalman", "the motion-capture filter (--mocap)").KalmanFilter

        self.cfg = cfg
        self.kf = KalmanFilter(dim_x=6, dim_z=3)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self.kf.R = np.eye(3) * cfg.pos_noise**2
        self.kf.P = np.diag([1.0] * 3 + [10.0] * 3)
        self.t: float | None = None
        self._p_last = None
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.accepted, self.resets, self.consecutive_rejects = 0, 0, 0
        self.rejected = {"nonfinite": 0, "implausible": 0, "speed": 0, "innovation": 0, "out_of_order": 0}

    @staticmethod
    def _fq(dt: float, sigma_a: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        g = np.concatenate([np.full(3, 0.5 * dt * dt), np.full(3, dt)])
        G = np.zeros((6, 3))
        G[:3] = np.eye(3) * g[0]
        G[3:] = np.eye(3) * g[3]
        return F, G @ G.T * sigma_a**2

    def reset(self) -> None:
        """Forget the track: the next accepted frame initializes the filter again."""
        self.kf.P = np.diag([1.0] * 3 + [10.0] * 3)
        self.kf.x = np.zeros(6)
        self.t = None
        self._p_last: np.ndarray | None = None
        self.consecutive_rejects = 0
        self.resets += 1

    def _reject(self, why: str) -> bool:
        self.rejected[why] += 1
        self.consecutive_rejects += 1
        if self.consecutive_rejects >= self.cfg.max_rejects:
            self.reset()
        return False

    def update(self, t: float, p: np.ndarray, q: np.ndarray) -> bool:
        """One mocap sample: time t (s, the sample's own clock), position (3,) m, attitude (4,) wxyz.
        Returns whether it was accepted (see the module doc for the rejections, counted in ``rejected``)."""
        p, q = np.asarray(p, dtype=float).reshape(-1), np.asarray(q, dtype=float).reshape(-1)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))
                                                       and np.isfinite(t)):
            return self._reject("nonfinite")
        # checked before any arithmetic on them (a 1e300 component would overflow the norm, the filter)
        if np.any(np.abs(p) > MAX_POSITION_M) or np.any(np.abs(q) > 2.0) or abs(t) > MAX_SAMPLE_TIME_S:
            return self._reject("implausible")
        qn = float(np.linalg.norm(q))
        if not 0.5 < qn < 2.0:  # mocap sends unit quaternions: a zero / absurd one is a broken frame
            return self._reject("nonfinite")
        if self.t is None:
            self.kf.x = np.concatenate([p, np.zeros(3)])
        else:
            dt = t - self.t
            if dt <= 0:
                self.rejected["out_of_order"] += 1
                return False  # duplicate/out-of-order frame (not a sign of a bad stream)
            if float(np.linalg.norm(p - self._p_last)) > self.cfg.max_speed * dt:
                return self._reject("speed")
            F, Q = self._fq(dt, self.cfg.accel_noise)
            x_pred, P_pred = F @ self.kf.x, F @ self.kf.P @ F.T + Q
            y = p - self.kf.H @ x_pred
            S = self.kf.H @ P_pred @ self.kf.H.T + self.kf.R
            d2 = float(y @ np.linalg.solve(S, y))
            if d2 > self.cfg.gate_sigma**2 and float(np.linalg.norm(y)) > self.cfg.gate_min_m:
                return self._reject("innovation")
            self.kf.F, self.kf.Q = F, Q
            self.kf.predict()
            self.kf.update(p)
        self.t, self._p_last, self.consecutive_rejects = t, p, 0
        self.q = q / qn
        self.accepted += 1
        return True

    def estimate(self, now: float, omega: np.ndarray | None = None) -> VehicleState | None:
        """State predicted to ``now`` + latency compensation; ``t`` = the sample time (for staleness checks)."""
        if self.t is None:
            return None
        dt = max(0.0, now - self.t) + self.cfg.latency
        x = self.kf.x.copy()
        if not np.all(np.isfinite(x)):  # cannot happen with the gates above; never hand NaN to the policy
            self.reset()
            return None
        p = x[:3] + dt * x[3:]
        return VehicleState(t=self.t, p=p, q=self.q.copy(), v=x[3:].copy(),
                            omega=np.zeros(3) if omega is None else omega)


class MocapClient:
    """Polls one rigid body from a mocap system via ``motioncapture``; feeds a ``MocapFilter``."""

    def __init__(self, cfg: MocapConfig, connect_timeout: float = 5.0):
        backend, host = parse_mocap_url(cfg.url)
        motioncapture = import_extra("motioncapture", "--mocap (Vicon / OptiTrack / Qualisys / VRPN)")
        try:
            self.mc = motioncapture.connect(backend, {"hostname": host})
        except Exception as exc:  # the bindings raise plain RuntimeError on an unreachable host
            raise ConfigError(f"mocap {cfg.url} unreachable: {exc}") from None
        self.cfg = cfg
        self.filter = MocapFilter(cfg)
        self.frames = 0  # frames the reader got with our body in them
        self.dropped = 0  # frames dropped because the queue was full (the control tick fell behind)
        self.error: BaseException | None = None  # what ended the reader thread, if anything
        self._queue: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="mocap-reader", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        """Reader thread: the library's blocking wait, then the frame (arrival time, p, q) into the bounded queue."""
        try:
            while not self._stop.is_set():
                self.mc.waitForNextFrame()
                t = time.monotonic() - self.cfg.latency
                body = self.mc.rigidBodies.get(self.cfg.body)
                if body is None:
                    continue
                q = body.rotation  # motioncapture gives w, x, y, z attributes
                frame = (t, np.array(body.position, dtype=float), np.array([q.w, q.x, q.y, q.z], dtype=float))
                with self._lock:
                    if len(self._queue) >= self.cfg.queue:
                        self._queue.popleft()
                        self.dropped += 1
                    self._queue.append(frame)
                    self.frames += 1
        except BaseException as exc:  # noqa: B036 - the stale-state check lands; the reason is kept here
            self.error = exc

    def poll(self) -> bool:
        """Feed the frames that arrived since the last call to the filter, without blocking; returns whether any
        was accepted. A stopped stream simply adds nothing: the estimate's ``t`` ages and the envelope's
        stale-state check fires."""
        with self._lock:
            frames, self._queue = list(self._queue), deque()
        accepted = False
        for t, p, q in frames:
            accepted |= self.filter.update(t, p, q)
        return accepted

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def health(self) -> dict[str, object]:
        """Counters for the checklist / result.json."""
        f = self.filter
        return {"frames": self.frames, "accepted": f.accepted, "rejected": dict(f.rejected), "resets": f.resets,
                "dropped": self.dropped, "reader_alive": self.alive,
                "error": None if self.error is None else repr(self.error)}

    def close(self) -> None:
        """Stop the reader (it ends after the library's current wait returns)."""
        self._stop.set()
