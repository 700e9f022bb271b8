"""The flight loop: state source -> observation -> policy -> (c, body rates) -> normalized thrust -> PX4 offboard.

Phases (50 Hz, deadline-monitored, safety-checked every tick):
    connect -> parameters -> wait for a state -> stream idle >= 1 s -> arm -> OFFBOARD -> take off to the track
    start (hand-written position controller) -> race (the policy) -> descend -> PX4 Land -> disarmed.
Any envelope trigger sends PX4 Land or Hold and ends the flight with that cause. Ctrl-C once: land; twice: disarm.
``--hil px4-sitl`` runs our MuJoCo world as PX4's lockstep simulator in a thread (``hil.px4_bridge``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from hil.controllers import BrakeController, PositionController
from hil.flight_config import (
    HIL_TARGETS,
    PHASE_BRAKE,
    PHASE_IDLE,
    PHASE_LAND,
    PHASE_RACE,
    PHASE_TAKEOFF,
    FlightConfig,
    FlightResult,
)
from hil.flight_log import FlightLog, link_summary, race_summary, save_result, stats_ms
from hil.mavlink_io import MAV, LinkError, MavLink
from hil.offboard import Offboard, OffboardError
from hil.policy_runner import PolicyRunner
from hil.px4_params import hover_thrust, normalized_thrust, px4_params_for
from hil.safety import DISARM, HOLD, Envelope, SafetyMonitor, Trigger
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.track import Track

__all__ = ["HIL_TARGETS", "PHASE_BRAKE", "PHASE_IDLE", "PHASE_LAND", "PHASE_RACE", "PHASE_TAKEOFF", "Flight",
           "FlightConfig", "FlightLog", "FlightResult", "PolicyRunner", "save_result"]

class Flight:
    """One flight. ``state_fn`` (optional) supplies the state (emulated/real mocap); default: PX4's ODOMETRY."""

    def __init__(self, cfg: FlightConfig, drone: DroneParams, track: Track, policy: PolicyRunner,
                 state_fn: Callable[[], VehicleState | None] | None = None,
                 thrust_drone: DroneParams | None = None, on_tick: Callable[[], Trigger | None] | None = None,
                 confirm: Callable[[str], bool] | None = None, echo: Callable[[str], None] = print):
        if cfg.hil not in HIL_TARGETS:
            raise ConfigError(f"unknown --hil target {cfg.hil!r} (choose {', '.join(HIL_TARGETS)})")
        self.cfg, self.drone, self.track, self.policy = cfg, drone, track, policy
        self.thrust_drone = thrust_drone or drone  # px4-sih flies PX4's own 1 kg airframe: map c with its m, T_max
        self.state_fn, self.on_tick, self.echo = state_fn, on_tick, echo
        self.confirm = confirm
        self.period = 1.0 / cfg.rate_hz
        mpc = policy.exported.mpc if policy.exported is not None else None
        if mpc is not None and abs(mpc.dt - self.period) > 1e-9:
            raise ConfigError(f"{policy.spec}: the policy's MPC was trained with a {mpc.dt} s step, this flight's "
                              f"control loop runs at {cfg.rate_hz:g} Hz ({self.period} s)")
        self.env = cfg.envelope or Envelope.for_track(track.box_min, track.box_max)
        self.safety = SafetyMonitor(self.env)
        self.brake = BrakeController(drone)
        self.log = FlightLog()
        self.result = FlightResult(target=cfg.hil, gates_total=track.num_gates * (cfg.laps or track.laps),
                                   hover_thrust_theory=hover_thrust(self.thrust_drone))
        self.off: Offboard | None = None
        # PX4's estimate lives in its local frame (origin = first GPS fix / vision origin): world = local + offset
        self.origin_offset = np.zeros(3)
        self.origin_from_lla: Callable[[float, float, float], np.ndarray] | None = None
        # world ENU (3,) -> (lat, lon, alt): the SITL bridge's home; None = PX4's GPS_GLOBAL_ORIGIN (real, SIH)
        self.lla_from_world: Callable[[np.ndarray], tuple[float, float, float]] | None = None
        self.operator = None  # hil.px4_operator.Px4Operator while cfg.operator is set
        self._interrupts = 0
        self._periods: list[float] = []
        self._policy_s: list[float] = []

    # ------------------------------------------------------------------ helpers
    def _state(self) -> VehicleState | None:
        if self.state_fn is not None:
            return self.state_fn()
        est = self.off.tel.estimate
        if est is None or (self.origin_from_lla is not None and self.off.tel.origin_lla is None):
            return None  # no estimate yet, or not yet placed in our world
        if self.origin_from_lla is not None:
            self.origin_offset = self.origin_from_lla(*self.off.tel.origin_lla)
        self.result.px4_origin_world = [float(x) for x in self.origin_offset]
        return VehicleState(t=est.t, p=est.p + self.origin_offset, q=est.q, v=est.v, omega=est.omega)

    def _send(self, action: np.ndarray) -> float:
        thrust = float(normalized_thrust(action[0], self.thrust_drone))
        rates = np.clip(action[1:], -self.drone.rate_limits, self.drone.rate_limits)
        self.off.send_rates(rates, thrust)
        return thrust

    def _end(self, trigger: Trigger) -> None:
        """Hand the vehicle to PX4 (Land/Hold) or disarm; record the cause."""
        self.result.trigger = self.result.trigger or str(trigger)
        self.echo(f"SAFETY: {trigger}")
        try:
            if trigger.action == DISARM:
                self._force_disarm()
            elif trigger.action == HOLD:
                self.off.hold()
            else:
                self.off.land()
        except (OffboardError, LinkError) as exc:
            self.result.notes.append(f"failsafe command failed: {exc}")

    def _force_disarm(self) -> None:
        """Motors off through our link; if that link fails, through the operator's (MAVSDK kill)."""
        try:
            self.off.disarm(force=True)
        except (OffboardError, LinkError) as exc:
            if self.operator is None:
                raise
            self.result.notes.append(f"disarm on the offboard link failed ({exc}); killed through the operator link")
            self.operator.kill()

    # ------------------------------------------------------------------ operator link (MAVSDK)
    def _world_to_lla(self) -> Callable[[np.ndarray], tuple[float, float, float]]:
        if self.lla_from_world is not None:
            return self.lla_from_world
        from hil.sensors import SensorConfig, SensorModel

        t0 = time.monotonic()
        while self.off.tel.origin_lla is None and time.monotonic() - t0 < 3.0:
            self.off.command(MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,), wait_ack=False)
            self.off.pump(0.2)
        if self.off.tel.origin_lla is None:
            raise OffboardError("PX4 has no global origin (GPS_GLOBAL_ORIGIN), so its geofence cannot be placed: "
                                "set one (SET_GPS_GLOBAL_ORIGIN) on a mocap-only vehicle, or fly with --no-px4-fence")
        lat, lon, alt = self.off.tel.origin_lla
        plane = SensorModel(SensorConfig(home_lat=lat, home_lon=lon, home_alt=alt))
        return lambda p: plane.geodetic(np.asarray(p, dtype=float) - self.origin_offset)

    def _install_px4_fence(self) -> None:
        """Connect the operator link and install PX4's own geofence (uploaded, read back, compared)."""
        from hil.px4_operator import Px4Operator, fence_for_envelope

        cfg = self.cfg
        self.operator = Px4Operator(cfg.operator, timeout=cfg.connect_timeout, log=self.echo)
        margin = float(self.brake.stopping_distance(cfg.fence_speed)) + 1.0
        fence = fence_for_envelope(self.env.box_min, self.env.box_max, margin, self._world_to_lla(),
                                   action=cfg.fence_action)
        try:
            self.operator.install_fence(fence)
        finally:
            self.result.operator = vars(self.operator.report).copy()
        self.echo(f"PX4 geofence installed and read back: envelope + {margin:.1f} m (stopping from "
                  f"{cfg.fence_speed:g} m/s), ceiling {fence.max_height:.1f} m, action {fence.action}")

    def _download_ulog(self) -> None:
        from pathlib import Path

        from hil.px4_operator import OperatorError

        try:
            path = self.operator.download_latest_ulog(Path(self.cfg.out) / "px4.ulg")
            self.result.files["ulog"] = str(path)
            self.echo(f"PX4 ULog downloaded: {path} ({path.stat().st_size} bytes)")
        except OperatorError as exc:
            self.result.notes.append(f"ULog not downloaded: {exc}")
        self.result.operator = vars(self.operator.report).copy()

    # ------------------------------------------------------------------ main
    def run(self, link: MavLink) -> FlightResult:
        try:
            return self._run(link)
        finally:
            if self.operator is not None:
                self.operator.close()

    def _run(self, link: MavLink) -> FlightResult:
        cfg = self.cfg
        self.off = off = Offboard(link)
        self.result.hover_thrust_theory = hover_thrust(self.thrust_drone)  # thrust_drone may be set after init
        mode = off.connect(cfg.connect_timeout)
        self.echo(f"autopilot found: system {off.target_system}, mode {mode.name}, armed {mode.armed}")
        off.request_interval(MAV.MAVLINK_MSG_ID_ODOMETRY, 100.0)
        off.request_interval(MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0)
        if cfg.set_params:
            params = px4_params_for(self.drone, sitl=cfg.hil == "px4-sitl")
            params["MPC_THR_HOVER"] = round(hover_thrust(self.thrust_drone), 4)  # SIH: its own airframe
            for name, value in params.items():
                off.set_param(name, value)
        t_wait = time.monotonic()
        while self._state() is None:
            if self.origin_from_lla is not None and off.tel.origin_lla is None:
                off.command(MAV.MAV_CMD_REQUEST_MESSAGE, (MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,), wait_ack=False)
            off.pump(0.2)
            if time.monotonic() - t_wait > cfg.state_timeout:
                raise OffboardError(f"no state estimate within {cfg.state_timeout:.0f} s "
                                    f"({'ODOMETRY from PX4' if self.state_fn is None else 'mocap'})")
        if cfg.operator:
            self._install_px4_fence()
        if mode.offboard or mode.name == "AUTO_LAND":  # PX4 refuses to arm there without a stream (px4_notes §2)
            off.stream_idle(1.0)
            off.hold()
        if self.confirm is not None and not self.confirm(self._checklist()):
            raise ConfigError("pre-flight checklist not confirmed; nothing armed")
        off.stream_idle(1.2)  # proof of life >= 1 s before arming in / switching to OFFBOARD
        if cfg.dry_run:
            result = self._dry_run()
            self._link_summary(link)
            return result
        off.arm(retry_for=cfg.arm_retry)
        off.start_offboard()
        if not off.wait_mode(lambda m: m.offboard and m.armed, 3.0, keep_streaming=0.0):
            raise OffboardError(f"PX4 did not enter armed OFFBOARD (mode {off.tel.mode.name if off.tel.mode else '?'})")
        self.echo("armed, OFFBOARD")
        try:
            self._fly_phases()
        except KeyboardInterrupt:
            self._end(Trigger("operator", "Ctrl-C", "land"))
            try:
                self._wait_disarmed(20.0)
            except KeyboardInterrupt:
                self._end(Trigger("operator", "second Ctrl-C", DISARM))
        p = np.array(self._periods[1:]) * 1e3 if len(self._periods) > 1 else np.zeros(1)
        self.result.loop_period_ms = stats_ms(p)
        self._policy_summary()
        self.result.setpoints_sent = off.setpoints_sent
        self._link_summary(link)
        if self.operator is not None:
            self._download_ulog()
        return self.result

    def _link_summary(self, link: MavLink) -> None:
        self.result.link, note = link_summary(link.stats, self.off.tel.bad_fields if self.off else 0)
        if note:
            self.result.notes.append(note)
            self.echo(f"WARNING: {note}")

    def _policy_summary(self) -> None:
        r = self.result
        if self._policy_s:
            r.policy_ms = stats_ms(np.array(self._policy_s) * 1e3)
        st = self.policy.stats
        if st.get("steps"):
            r.mpc_failures, r.mpc_unconverged = st["mpc_failures"], st["mpc_unconverged"]
            if self.policy.exported.kind == "acmpc":
                r.mpc_iters_mean = st["mpc_iters"] / st["steps"]
        for key, value in race_summary(self.log.rows, PHASE_RACE, self.policy.task, self.period).items():
            setattr(r, key, value)  # hover: hold_error_m; smoothness

    def race_tick(self, s: VehicleState) -> tuple[np.ndarray, Trigger | None]:
        """One policy step (timed) and its health check: non-finite action or MPC failure -> a trigger."""
        t0 = time.perf_counter()
        action = self.policy.act(s)
        self._policy_s.append(time.perf_counter() - t0)
        last = self.policy.last
        detail = f" (iters {last.iters}, {self.policy.stats['mpc_failures']} so far)" if last is not None else ""
        return action, self.safety.check_output(action, self.policy.solver_ok, detail)

    def _checklist(self) -> str:
        lines = ["Pre-flight checklist:",
                 f"  target {self.cfg.hil}, link {self.cfg.connect}, state {self.cfg.state_source}",
                 f"  geofence {self.env.box_min} .. {self.env.box_max} m, max tilt {self.env.max_tilt_deg} deg",
                 "  PX4's own geofence: " + ("installed and read back through " + str(self.cfg.operator)
                                             if self.operator is not None else "NONE (no --operator link)"),
                 "  COM_OBL_RC_ACT = 4 (Land) on offboard loss; kill switch in reach; area clear",
                 f"  hover thrust assumed {hover_thrust(self.thrust_drone):.3f} (THR_MDL_FAC matched?)"]
        return "\n".join(lines)

    def _dry_run(self) -> FlightResult:
        """Everything but arming: run the policy on the live state for 2 s and stream idle setpoints."""
        for _ in range(int(2.0 * self.cfg.rate_hz)):
            s = self._state()
            action = self.policy.act(s)
            self.log.add(s.t, PHASE_IDLE, s, action, 0.0, self.policy.gate_idx)
            self.off.send_rates(np.zeros(3), 0.0)
            self.off.pump(self.period)
        self.result.notes.append("dry run: not armed")
        self.result.gates_total = 0
        return self.result

    def _tick_wait(self, t_next: float) -> None:
        while True:
            remaining = t_next - time.monotonic()
            if remaining <= 0:
                return
            self.off.pump(min(remaining, 0.005))

    def _fly_phases(self) -> None:
        cfg, trk = self.cfg, self.track
        hold = PositionController(self.drone)
        # after a race at 10-20 m/s: damp the velocity at constant height (BrakeController: 60 deg tilt cap,
        # thrust never below altitude hold) before descending; braking and descending at once overturned it
        z_brake = 1.0
        start = self.policy.task.start_centre()
        phase, t_phase, near_since, hover_thr = PHASE_TAKEOFF, time.monotonic(), None, []
        t_next = time.monotonic()
        last_tick = t_next
        race_t0 = None
        race_limit = trk.time_limit * (cfg.laps or trk.laps) * 2.0
        while True:
            self._tick_wait(t_next)
            now = time.monotonic()
            lateness = now - t_next
            t_next += self.period
            self._periods.append(now - last_tick)
            last_tick = now
            s = self._state()
            trig = self.on_tick() if self.on_tick else None
            trig = trig or self.safety.check(now, s, phase == PHASE_RACE, lateness, self.period,
                                             self.off.tel.last_rx)
            if trig is not None and phase == PHASE_RACE and self.brake_instead(trig, s):
                phase, t_phase, z_brake = PHASE_BRAKE, now, max(float(s.p[2]), 1.0)
                trig = None
            if trig is not None:
                self._end(trig)
                self._wait_disarmed(20.0)
                return
            if phase == PHASE_TAKEOFF:
                action = hold.act(s, start, yaw_ref=trk.start_yaw)
                near = np.linalg.norm(s.p - start) < 0.3 and np.linalg.norm(s.v) < 0.3
                near_since = (near_since or now) if near else None
                if near:
                    hover_thr.append(float(normalized_thrust(action[0], self.thrust_drone)))
                if near_since is not None and now - near_since > 2.0:
                    self.result.hover_thrust = float(np.mean(hover_thr[-50:]))
                    phase, race_t0 = PHASE_RACE, now
                    self.policy.reset()
                    self.echo(f"at start: hover thrust {self.result.hover_thrust:.3f} "
                              f"(theory {self.result.hover_thrust_theory:.3f}); racing")
                elif now - t_phase > cfg.takeoff_timeout:
                    self._end(Trigger("takeoff", f"did not reach the start point in {cfg.takeoff_timeout:.0f} s"))
                    self._wait_disarmed(20.0)
                    return
            elif phase == PHASE_RACE:
                before = self.policy.gate_idx
                action, trig = self.race_tick(s)
                if trig is not None:
                    self.log.add(now, phase, s, action, float("nan"), self.policy.gate_idx)
                    self._end(trig)
                    self._wait_disarmed(20.0)
                    return
                if self.policy.gate_idx > before and self.policy.gate_idx % max(trk.num_gates, 1) == 0:
                    self.result.lap_times.append(now - race_t0 - sum(self.result.lap_times))
                if self.policy.task.ends_by_time:  # hover: --laps N holds N x the time limit
                    done = now - race_t0 > trk.time_limit * (cfg.laps or trk.laps)
                else:
                    done = self.policy.gate_idx >= self.result.gates_total
                if done or now - race_t0 > race_limit:
                    phase, t_phase, z_brake = PHASE_BRAKE, now, max(float(s.p[2]), 1.0)
                    self.widen_fence_for_braking(s)
                    self.echo(f"race phase over after {now - race_t0:.1f} s at {np.linalg.norm(s.v):.1f} m/s; "
                              "braking, then landing")
            elif phase == PHASE_BRAKE:
                action = self.brake.act(s, z_brake)
                if np.linalg.norm(s.v) < 0.5 or now - t_phase > 5.0:
                    phase, t_phase = PHASE_LAND, now
            else:  # descend over the current x/y, then PX4 Land finishes (its land detector disarms)
                target = np.array([s.p[0], s.p[1], 0.4])
                action = hold.act(s, target, v_ref=np.array([0, 0, -0.5]))
                if s.p[2] < 0.6 or now - t_phase > 15.0:
                    self.off.land()
                    self.result.landed = self._wait_disarmed(30.0)
                    return
            thrust = self._send(action)
            self.log.add(now, phase, s, action, thrust, self.policy.gate_idx)

    def widen_fence_for_braking(self, s: VehicleState) -> float:
        """Let the geofence leave room to stop: the box grows (x, y) by the stopping distance at the current
        speed (BrakeController.stopping_distance, 16.9 m at 20 m/s). Returns that distance."""
        speed = float(np.linalg.norm(s.v[:2]))
        margin = float(self.brake.stopping_distance(speed))
        e = self.safety.env
        lo, hi = np.array(e.box_min), np.array(e.box_max)
        lo[:2] -= margin
        hi[:2] += margin
        self.safety = SafetyMonitor(replace(e, box_min=tuple(lo), box_max=tuple(hi)))
        self.result.notes.append(f"braking from {speed:.1f} m/s: stopping distance <= {margin:.1f} m, geofence "
                                 f"widened to {np.round(lo, 1).tolist()} .. {np.round(hi, 1).tolist()}")
        return margin

    def brake_instead(self, trig: Trigger, s: VehicleState | None) -> bool:
        """A geofence breach at speed in the race phase: brake ourselves (still in OFFBOARD) instead of handing a
        fast vehicle to PX4's Hold, which flew ~75 m on from 20 m/s on SITL. The trigger is recorded (the flight
        is not clean), the fence widened by the stopping distance; a breach of the widened fence is final."""
        if trig.cause != "geofence" or s is None or float(np.linalg.norm(s.v)) < self.cfg.hold_speed:
            return False
        self.result.trigger = self.result.trigger or f"{trig.cause}: {trig.detail} -> brake"
        self.echo(f"SAFETY: {trig.cause}: {trig.detail} at {np.linalg.norm(s.v):.1f} m/s -> brake, then land")
        self.widen_fence_for_braking(s)
        return True

    def _wait_disarmed(self, timeout: float) -> bool:
        ok = self.off.wait_mode(lambda m: not m.armed, timeout)
        if not ok:
            self.result.notes.append(f"still armed {timeout:.0f} s after landing; forcing disarm")
            try:
                self.off.disarm(force=True)
            except (OffboardError, LinkError):
                pass
        return ok

