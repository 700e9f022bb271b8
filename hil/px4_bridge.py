"""Our MuJoCo world as PX4's lockstep simulator (PX4 ``simulator_mavlink``, TCP 4560, PX4 is the client).

Lockstep step k: send HIL_SENSOR(t_k) (+ HIL_GPS at 10 Hz, HIL_STATE_QUATERNION at the interval
PX4 asked for, emulated-mocap ODOMETRY); PX4 advances its clock to t_k, runs estimator + rate loop + mixer and
answers one HIL_ACTUATOR_CONTROLS; we apply those motor commands for [t_k, t_k + dt] through the same rotor /
motor-lag / aero model as training (``Simulator.step_rotor_commands``) and send HIL_SENSOR(t_k + dt).

Motor command -> rotor: PX4's output u in [0, 1] is *relative thrust* (with THR_MDL_FAC = 0 PX4 emits the
thrust it wants), so rotor i gets the ESC speed command for thrust u_i * T_max. PX4 motor order = our rotor order.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hil import px4_msgs
from hil.frames import tilt_angle
from hil.mavlink_io import MAV, SIM_COMPONENT_ID, SIM_SYSTEM_ID, LinkError, MavLink
from hil.sensors import SensorConfig, SensorModel
from hil.state import VehicleState
from quadrace.rotations import quat_to_matrix


def is_px4_heartbeat(msg: Any) -> bool:
    """PX4's simulator_mavlink greeting: a HEARTBEAT with autopilot MAV_AUTOPILOT_PX4 (its first message)."""
    return msg.get_type() == "HEARTBEAT" and int(getattr(msg, "autopilot", -1)) == MAV.MAV_AUTOPILOT_PX4


class World(Protocol):
    """What the bridge needs from a world (``SimWorld`` adapts ``quadrace.sim.Simulator``; tests use fakes)."""

    physics_dt: float

    def truth(self) -> VehicleState: ...

    def apply_motors(self, u: np.ndarray, substeps: int) -> int:
        """Run ``substeps`` physics steps with relative motor thrusts u (4,) in [0, 1]; return crash kind."""
        ...

    def specific_force_body(self) -> np.ndarray | None:
        """(3,) m/s^2 body FLU: the mean non-gravitational acceleration over the last ``apply_motors`` (an IMU's
        delta velocity / dt); None before the first."""
        ...


class SimWorld:
    """Adapter: drone 0 of a ``quadrace.sim.Simulator`` (the one place that knows the simulator's API)."""

    def __init__(self, sim: Any):
        self.sim = sim
        self.physics_dt = float(sim.physics_dt)
        self._t_max = float(sim.drone.thrust_max)
        self._f_body: np.ndarray | None = None
        self._g = np.array([0.0, 0.0, float(sim.drone.gravity)])

    def truth(self) -> VehicleState:
        return VehicleState.from_sim(self.sim.state(), t=float(self.sim.time))

    def apply_motors(self, u: np.ndarray, substeps: int) -> int:
        thrust = np.clip(u, 0.0, 1.0)[None, :] * self._t_max  # (1, 4) N
        omega_cmd = self.sim.aero.speed_for_thrust(thrust)
        # one physics step at a time: each step's velocity change resolved in the attitude it was integrated in
        # (MuJoCo's Euler: v += h a(q at the step's start)) is the IMU's delta velocity. The world acceleration
        # averaged over the lockstep step and resolved in its end attitude reads omega x f dt / 2 across the
        # thrust of a turning vehicle (tests/test_hil_bridge.py)
        crash, f, h = 0, np.zeros(3), float(self.sim.physics_dt)
        for _ in range(substeps):
            R, v0 = quat_to_matrix(self.sim.qpos[0, 3:7]), self.sim.qvel[0, :3].copy()
            kind = int(self.sim.step_rotor_commands(omega_cmd, 1)[0])
            crash = crash or kind
            f += R.T @ ((self.sim.qvel[0, :3] - v0) / h + self._g)
        self._f_body = f / substeps
        return crash

    def specific_force_body(self) -> np.ndarray | None:
        return self._f_body


@dataclass
class BridgeConfig:
    port: int = 4560
    host: str = "127.0.0.1"
    physics_per_sensor: int = 2  # 2 x 2.5 ms = 5 ms lockstep step (200 Hz IMU)
    gps_rate_hz: float = 10.0
    mocap_rate_hz: float = 50.0  # 0 disables emulated mocap (ODOMETRY VISION to EKF2 on this socket)
    # the emulated mocap as a lab's: the pose this old when it reaches PX4 (EKF2_EV_DELAY is set to it,
    # hil.px4_params.SITL_EKF2_AIDING), white noise on position (m) and velocity (m/s); seeded by ``seed``
    mocap_latency: float = 0.01  # s
    mocap_pos_noise: float = 0.001
    mocap_vel_noise: float = 0.02
    realtime_factor: float = 1.0  # 0 = as fast as PX4 answers (offboard clients then run in scaled time!)
    actuator_timeout: float = 2.0  # s wall; PX4 silent this long after lockstep started -> LinkError
    first_reply_timeout: float = 0.0  # s to wait for the very first reply (0: PX4 boots meanwhile, don't block)
    connect_timeout: float = 60.0  # s to wait for PX4 to connect
    loopback_only: bool = True  # accept the simulator client only from 127.0.0.0/8 (SITL runs on this machine)
    ground_crash_speed: float = 1.5  # m/s: ground contact faster than this (or upside down) is a crash
    sensors: SensorConfig = field(default_factory=SensorConfig)
    seed: int = 0


class LockstepClock:
    """The clock (s, monotonic) of a flight on a lockstep SITL bridge: wall time until PX4 connects, then the wall
    time lockstep began plus the simulation's time, so a loaded machine slows PX4, the world and the flight loop
    together; ``hold_at`` keeps the world from running ahead of the loop. If the world stops stepping for
    ``stall_s`` of wall time (PX4 or the bridge gone) the clock goes on with wall time, so timeouts still fire."""

    def __init__(self, bridge: Any, stall_s: float = 0.5):
        self.bridge, self.stall_s = bridge, stall_s
        self._last = -float("inf")

    def hold_at(self, t: float | None) -> None:
        """Let the world step up to flight-clock time ``t`` and wait there for the flight loop (None: run free).
        In lockstep PX4 waits with it, so a flight loop that a loaded machine starves is never late against them."""
        b = self.bridge
        b.hold_at_usec = None if t is None or b.wall_start is None else int(round((t - b.wall_start) * 1e6))

    def sim_now(self) -> float | None:
        """The world's time on this clock (the latest lockstep step), None before lockstep began."""
        b = self.bridge
        return None if b.wall_start is None else b.wall_start + b.time_usec * 1e-6

    def __call__(self) -> float:
        b, now = self.bridge, time.monotonic()
        t = self.sim_now()
        t = now if t is None else t + max(0.0, now - max(b.latest_wall, b.wall_start) - self.stall_s)
        self._last = max(self._last, t)  # never backwards (a stall, then steps again)
        return self._last


@dataclass
class BridgeStats:
    steps: int = 0
    actuator_msgs: int = 0
    missed_replies: int = 0  # steps without an actuator reply (only before lockstep starts or on timeouts)
    step_cost_s: list[float] = field(default_factory=list)  # python work per step (physics + encode + send)
    reply_wait_s: list[float] = field(default_factory=list)  # wait for PX4's reply per step
    crash: int = 0  # 0 none, 1 ground, 2 gate
    crash_time: float | None = None
    armed_seen: bool = False
    bad_fields: int = 0  # PX4 messages dropped for NaN / out-of-range fields

    def summary(self) -> dict[str, float]:
        cost = np.array(self.step_cost_s or [0.0])
        wait = np.array(self.reply_wait_s or [0.0])
        return {"steps": self.steps, "actuator_msgs": self.actuator_msgs, "missed_replies": self.missed_replies,
                "step_cost_ms_median": 1e3 * float(np.median(cost)),
                "reply_wait_ms_median": 1e3 * float(np.median(wait)), "crash": self.crash,
                "bad_fields": self.bad_fields}


class Px4Bridge:
    """Lockstep server. ``run()`` loops until ``stop()``; ``latest`` is the newest true state (thread-safe)."""

    def __init__(self, world: World, config: BridgeConfig | None = None):
        config = config or BridgeConfig()
        self.world, self.cfg = world, config
        self.dt = world.physics_dt * config.physics_per_sensor
        self.sensors = SensorModel(config.sensors, seed=config.seed)
        self.stats = BridgeStats()
        self.link: MavLink | None = None
        self.time_usec = 0
        self.motors = np.zeros(4)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest = world.truth()
        self.latest_wall = time.monotonic()
        self.wall_start: float | None = None
        # the flight loop's gate (simulation us): the world steps up to here and waits for the loop (None: free)
        self.hold_at_usec: int | None = None
        self._gt_interval_us = 0  # HIL_STATE_QUATERNION interval PX4 asked for (0 = not asked)
        self._next_gt = 0
        self._next_gps = 0
        self._next_mocap = 0
        self._mocap_history: collections.deque[tuple[int, VehicleState]] = collections.deque()  # (t_us, truth)
        self._mocap_rng = np.random.default_rng([config.seed, 1])  # apart from the sensors' stream
        self._next_hb = 0
        self.error: BaseException | None = None
        self._observers: list[Any] = []

    # ------------------------------------------------------------------ public
    @property
    def latest(self) -> VehicleState:
        with self._lock:
            return self._latest

    def add_observer(self, fn: Any) -> None:
        """``fn(state_prev, state, motors)`` after each step, on the bridge thread (gate counting, logging)."""
        self._observers.append(fn)

    def listen(self) -> MavLink:
        """Open the simulator port. The one slot goes to the first client that says it is PX4 (its
        simulator_mavlink sends a HEARTBEAT with autopilot PX4 right after connecting), not to the first client:
        a local process that connects first and stays silent or speaks anything else is refused, and so is any
        client from off this machine unless ``loopback_only`` is off."""
        self.link = MavLink(f"tcpin://{self.cfg.host}:{self.cfg.port}", SIM_SYSTEM_ID, SIM_COMPONENT_ID,
                            accept=is_px4_heartbeat, loopback_only=self.cfg.loopback_only)
        return self.link

    def stop(self) -> None:
        self._stop.set()

    def peer_summary(self) -> dict[str, Any]:
        """For the checklist / result.json: the accepted simulator client and the clients refused before it."""
        link = self.link
        peer = None if link is None or link.peer is None else f"{link.peer[0]}:{link.peer[1]}"
        return {"peer": peer, "rejected_total": 0 if link is None else link.rejected_total,
                "rejected_clients": [] if link is None else list(link.rejected_clients)}

    def run(self) -> None:
        """Accept PX4, then step in lockstep until stopped. Errors are stored in ``self.error`` and re-raised."""
        try:
            link = self.link or self.listen()
            if not link.wait_connected(self.cfg.connect_timeout):
                refused = f"; refused: {', '.join(link.rejected_clients)}" if link.rejected_clients else ""
                raise LinkError(f"PX4 did not connect to tcp {self.cfg.host}:{self.cfg.port} within "
                                f"{self.cfg.connect_timeout:.0f} s (is PX4 SITL running with a non-SIH "
                                f"airframe?){refused}")
            wall0 = self.wall_start = time.monotonic()
            v_prev = self.world.truth().v
            while not self._stop.is_set():
                self._wait_for_flight()
                v_prev = self.step(v_prev)
                self._pace(wall0)
        except BaseException as exc:  # noqa: B036 - stored for the main thread, then re-raised
            self.error = exc
            raise
        finally:
            if self.link is not None:
                self.link.close()

    def start_thread(self) -> threading.Thread:
        self.listen()
        th = threading.Thread(target=self._run_quiet, name="px4-bridge", daemon=True)
        th.start()
        return th

    def _run_quiet(self) -> None:
        try:
            self.run()
        except BaseException:  # noqa: B036 - kept in self.error for the caller
            pass

    # ------------------------------------------------------------------ one lockstep step
    def step(self, v_prev: np.ndarray) -> np.ndarray:
        """Send this step's sensors, wait for PX4's motors, advance physics one lockstep step. Returns v."""
        t0 = time.perf_counter()
        s = self.world.truth()
        accel_world = (s.v - v_prev) / self.dt if self.stats.steps else np.zeros(3)  # ground truth's (logs)
        self._send_sensors(s, accel_world, self.world.specific_force_body() if self.stats.steps else None)
        t_sent = time.perf_counter()
        self._receive_motors()
        t_got = time.perf_counter()
        crash = self.world.apply_motors(self.motors, self.cfg.physics_per_sensor)
        s_new = self.world.truth()
        self._check_crash(crash, s, s_new)
        with self._lock:
            self._latest = s_new
            self.latest_wall = time.monotonic()  # receive time for staleness checks of emulated mocap
        for fn in self._observers:
            fn(s, s_new, self.motors)
        self.time_usec += int(round(self.dt * 1e6))
        self.stats.steps += 1
        self.stats.reply_wait_s.append(t_got - t_sent)
        self.stats.step_cost_s.append((time.perf_counter() - t0) - (t_got - t_sent))
        return s.v

    def _send_sensors(self, s: VehicleState, accel_world: np.ndarray, f_body: np.ndarray | None = None) -> None:
        link, t_us = self.link, self.time_usec + 1000  # PX4 wants time_usec > 0 from the first sample
        if t_us >= self._next_hb:
            link.send(MAV.MAVLink_heartbeat_message(MAV.MAV_TYPE_GENERIC, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
            self._next_hb = t_us + 1_000_000
        link.send(px4_msgs.hil_sensor(t_us, self.sensors.imu(s, accel_world, f_body)))
        if t_us >= self._next_gps:
            link.send(px4_msgs.hil_gps(t_us, self.sensors.gps(s)))
            self._next_gps = t_us + int(1e6 / self.cfg.gps_rate_hz)
        if self._gt_interval_us and t_us >= self._next_gt:
            lat, lon, alt = self.sensors.geodetic(s.p)
            link.send(px4_msgs.hil_state_quaternion(t_us, s, accel_world, lat, lon, alt))
            self._next_gt = t_us + self._gt_interval_us
        if self.cfg.mocap_rate_hz > 0:
            self._send_mocap(t_us, s)

    def _send_mocap(self, t_us: int, s: VehicleState) -> None:
        """Emulated mocap: at ``mocap_rate_hz`` the newest true state at least ``mocap_latency`` old, with noise."""
        hist, cfg = self._mocap_history, self.cfg
        hist.append((t_us, s))
        due = t_us - int(round(cfg.mocap_latency * 1e6))
        while len(hist) > 1 and hist[1][0] <= due:  # keep the newest sample that is old enough
            hist.popleft()
        if t_us < self._next_mocap or hist[0][0] > due:
            return
        old = hist[0][1]
        rng = self._mocap_rng
        seen = VehicleState(t=old.t, p=old.p + rng.normal(0.0, cfg.mocap_pos_noise, 3), q=old.q,
                            v=old.v + rng.normal(0.0, cfg.mocap_vel_noise, 3), omega=old.omega)
        self.link.send(px4_msgs.odometry(t_us, seen))
        self._next_mocap = t_us + int(1e6 / cfg.mocap_rate_hz)

    def _receive_motors(self) -> None:
        """Block for PX4's reply once lockstep runs; before that never block (PX4 is still booting)."""
        started = self.stats.actuator_msgs > 0
        deadline = time.monotonic() + (self.cfg.actuator_timeout if started else self.cfg.first_reply_timeout)
        while True:
            got = False
            for msg in self.link.poll(max(0.0, deadline - time.monotonic())):
                got |= self._handle(msg)
            if got:
                return
            if time.monotonic() >= deadline:
                self.stats.missed_replies += 1
                if started:
                    raise LinkError(f"PX4 sent no HIL_ACTUATOR_CONTROLS for {self.cfg.actuator_timeout:.1f} s "
                                    f"(lockstep stalled at t = {self.time_usec / 1e6:.3f} s)")
                return

    def _handle(self, msg: Any) -> bool:
        """One message from PX4; True for this step's motor reply. A malformed field (NaN where an int belongs,
        out-of-range values) drops that message and is counted; it never stops the lockstep loop."""
        try:
            return self._apply(msg)
        except (ValueError, OverflowError, TypeError):
            self.stats.bad_fields += 1
            return False

    def _apply(self, msg: Any) -> bool:
        kind = msg.get_type()
        if kind == "HIL_ACTUATOR_CONTROLS":
            c = px4_msgs.decode_actuator_controls(msg)
            self.motors = c.motors if c.armed else np.zeros(4)
            self.stats.armed_seen |= c.armed
            self.stats.actuator_msgs += 1
            return True
        if kind == "COMMAND_LONG" and msg.command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(msg.param1) == MAV.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                self._gt_interval_us = min(max(int(msg.param2), 0), 10_000_000)
        return False

    def _check_crash(self, crash: int, before: VehicleState, s: VehicleState) -> None:
        if self.stats.crash or not crash:
            return
        fast = float(np.linalg.norm(before.v)) > self.cfg.ground_crash_speed  # speed at impact, not after
        flipped = float(tilt_angle(s.q)) > np.radians(90.0)
        if crash == 2 or fast or flipped:  # touching the ground gently (take-off, landing) is not a crash
            self.stats.crash = crash
            self.stats.crash_time = s.t

    def _wait_for_flight(self) -> None:
        """Hold the world (and PX4, which waits for its sensors) at the flight loop's gate."""
        while (self.hold_at_usec is not None and self.time_usec >= self.hold_at_usec
               and not self._stop.is_set()):
            time.sleep(0.0002)

    def _pace(self, wall0: float) -> None:
        rtf = self.cfg.realtime_factor
        if rtf <= 0 and self.stats.actuator_msgs:
            return
        rtf = rtf if rtf > 0 else 1.0  # unpaced runs are paced until PX4 answers (it boots in wall time)
        ahead = wall0 + (self.time_usec / 1e6) / rtf - time.monotonic()
        if ahead > 0:
            time.sleep(ahead)
