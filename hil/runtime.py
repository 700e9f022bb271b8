"""The flight loop: state source -> observation -> policy -> (c, body rates) -> normalized thrust -> the target.

The vehicle is a ``hil.flight_target.FlightTarget`` (PX4 offboard over MAVLink: ``hil.offboard.Offboard``); this
module uses only the protocol's members, never MAVLink.

Phases (50 Hz, deadline-monitored, safety-checked every tick):
    connect -> parameters -> wait for a state -> stream idle >= 1 s -> arm -> OFFBOARD -> take off to the track
    start (hand-written position controller) -> race (the policy) -> descend -> PX4 Land -> disarmed.
Any trigger in the air (tilt, speed, geofence, crash, policy failure, lost mocap, Ctrl-C) is recorded and the
vehicle is stopped by our own brake in OFFBOARD (on PX4's estimate if our source is gone), then descends and lands;
PX4's Land / Hold only when quadrace has no state or no link. quadrace disarms only on the ground, or on a second
Ctrl-C (a kill the operator asked for).
``--hil px4-sitl`` runs our MuJoCo world as PX4's lockstep simulator in a thread (``hil.px4_bridge``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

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
from hil.flight_log import FlightLog, race_summary, save_result, stats_ms
from hil.flight_target import FlightTarget, TargetError
from hil.param_journal import ParamChange, ParamJournal, apply_changes, plan_changes, restore
from hil.policy_runner import PolicyRunner
from hil.px4_params import hover_thrust, normalized_thrust, px4_params_for
from hil.safety import DISARM, HOLD, LAND, PX4, Envelope, SafetyMonitor, Trigger
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.track import Track

PARTIAL_LOG = "flight_partial.csv"  # the streamed log; replaced by flight.npz / flight.csv when the flight ends
HOLD_PATIENCE_S = 20.0  # s to wait for the autopilot's Hold to stop the vehicle before quadrace's own Land wait
HELD_SPEED = 0.3  # m/s: the autopilot's estimate this slow in Hold = stopped, time to land
LAND_PATIENCE_S = 60.0  # s more to wait for PX4's Land before handing the vehicle over to it
HOLD_SLACK = 0.2  # periods the lockstep world may run ahead of the loop (+ one 5 ms step: < half a period late)
LINK_CUT_S = 2.0  # a forced link cut: longer than COM_OF_LOSS_T (0.5 s) + PX4's detection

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
        dt = policy.controller.control_dt  # the period the controller declares (an AC-MPC export: its MPC step)
        if dt is not None and abs(dt - self.period) > 1e-9:
            raise ConfigError(f"{policy.spec}: the policy's MPC was trained with a {dt} s step, this flight's "
                              f"control loop runs at {cfg.rate_hz:g} Hz ({self.period} s)")
        self.env = cfg.envelope or Envelope.for_track(track.box_min, track.box_max, rate_limits=drone.rate_limits)
        self.safety = SafetyMonitor(self.env)
        self.brake = BrakeController(drone)
        out = Path(cfg.out)  # fly creates it before the flight: the log streams into it (a kill leaves it)
        self.log = FlightLog(stream=out / PARTIAL_LOG if out.is_dir() else None)
        self.result = FlightResult(target=cfg.hil, gates_total=track.num_gates * (cfg.laps or track.laps),
                                   hover_thrust_theory=hover_thrust(self.thrust_drone))
        self.target: FlightTarget | None = None  # the vehicle, from ``run``
        # PX4's estimate lives in its local frame (origin = first GPS fix / vision origin): world = local + offset
        self.origin_offset = np.zeros(3)
        self.origin_from_lla: Callable[[float, float, float], np.ndarray] | None = None
        # world ENU (3,) -> (lat, lon, alt): the SITL bridge's home; None = PX4's GPS_GLOBAL_ORIGIN (real, SIH)
        self.lla_from_world: Callable[[np.ndarray], tuple[float, float, float]] | None = None
        # (lat, lon, alt) given to the vehicle as its local origin while it has none (an estimator without GPS)
        self.set_origin_lla: tuple[float, float, float] | None = None
        self.operator = None  # hil.px4_operator.Px4Operator while cfg.operator is set
        self.fence = None  # hil.px4_operator.FenceSpec planned for this flight (uploaded unless a dry run)
        self.fence_margin = 0.0  # m beyond the envelope's box: stopping distance from cfg.fence_speed + 1 m
        self.param_changes: list[ParamChange] = []
        self.journal: ParamJournal | None = None  # old values of what this flight changed (put back at the end)
        self.sim_clock: Callable[[], float] | None = None  # lockstep SITL: the simulation's clock (s)
        # the flight loop's clock (s): its ticks, state ages, link timeouts; lockstep SITL sets
        # hil.px4_bridge.LockstepClock (simulation time), everything else flies on wall time. ``run`` takes the
        # target's clock (fly builds PX4's Offboard on this one), so what the target reports and the ticks agree
        self.clock: Callable[[], float] = time.monotonic
        # lockstep SITL: hold the world at this flight-clock time until the loop catches up (None: run free)
        self.hold_world_at: Callable[[float | None], None] | None = None
        self._interrupts = 0
        self._forced = False
        self._periods: list[float] = []
        self._policy_s: list[float] = []

    # ------------------------------------------------------------------ helpers
    def _state(self) -> VehicleState | None:
        if self.state_fn is not None:
            origin = self.target.origin_lla()
            if self.result.px4_origin_world is None and self.origin_from_lla is not None \
                    and origin is not None:  # PX4's estimate (ULog, fallback) in our world
                self.origin_offset = self.origin_from_lla(*origin)
                self.result.px4_origin_world = [float(x) for x in self.origin_offset]
            return self.state_fn()
        est, origin = self.target.estimate(), self.target.origin_lla()
        if est is None or (self.origin_from_lla is not None and origin is None):
            return None  # no estimate yet, or not yet placed in our world
        if self.origin_from_lla is not None:
            self.origin_offset = self.origin_from_lla(*origin)
        self.result.px4_origin_world = [float(x) for x in self.origin_offset]
        return VehicleState(t=est.t, p=est.p + self.origin_offset, q=est.q, v=est.v, omega=est.omega)

    def _ask_origin(self, target: FlightTarget) -> None:
        """Ask for the vehicle's local origin, first giving it ours where it has none of its own (no GPS)."""
        if self.set_origin_lla is not None:
            target.set_origin(*self.set_origin_lla)
        target.request_origin()

    def _send(self, action: np.ndarray) -> float:
        thrust = float(normalized_thrust(action[0], self.thrust_drone))
        rates = np.clip(action[1:], -self.drone.rate_limits, self.drone.rate_limits)
        self.target.send_rates(rates, thrust)
        return thrust

    def _end(self, trigger: Trigger) -> None:
        """Hand the vehicle to PX4 (Land/Hold) or disarm; record the cause."""
        self._hold_world(None)  # PX4 answers and flies on from here: the world runs free
        self.result.trigger = self.result.trigger or str(trigger)
        self.echo(f"SAFETY: {trigger}")
        try:
            if trigger.action == PX4:
                pass  # PX4 (its failsafe) or the safety pilot has the vehicle: quadrace stops commanding
            elif trigger.action == DISARM:
                self._force_disarm()
            elif trigger.action == HOLD:
                self.target.hold()
            else:
                self.target.land()
        except TargetError as exc:
            self.result.notes.append(f"failsafe command failed: {exc}")

    def _force_disarm(self) -> None:
        """Motors off through our link; if that link fails, through the operator's (MAVSDK kill)."""
        try:
            self.target.disarm(force=True)
        except TargetError as exc:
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
        while self.target.origin_lla() is None and time.monotonic() - t0 < 3.0:
            self.target.request_origin()
            self.target.pump(0.2)
        if self.target.origin_lla() is None:
            raise TargetError("PX4 has no global origin (GPS_GLOBAL_ORIGIN), so its geofence cannot be placed: "
                              "set one (SET_GPS_GLOBAL_ORIGIN) on a mocap-only vehicle, or fly with --no-px4-fence")
        lat, lon, alt = self.target.origin_lla()
        plane = SensorModel(SensorConfig(home_lat=lat, home_lon=lon, home_alt=alt))
        return lambda p: plane.geodetic(np.asarray(p, dtype=float) - self.origin_offset)

    def _plan_px4_fence(self) -> None:
        """Connect the operator link and work out PX4's geofence for this flight (nothing is uploaded yet)."""
        from hil.px4_operator import Px4Operator, fence_for_envelope

        cfg = self.cfg
        self.operator = Px4Operator(cfg.operator, timeout=cfg.connect_timeout, log=self.echo)
        self.fence_margin = float(self.brake.stopping_distance(cfg.fence_speed)) + 1.0
        self.fence = fence_for_envelope(self.env.box_min, self.env.box_max, self.fence_margin,
                                        self._world_to_lla(), action=cfg.fence_action)
        self.result.operator = vars(self.operator.report).copy()
        self.result.operator["fence_planned"] = [list(v) for v in self.fence.vertices]

    def _install_px4_fence(self) -> None:
        """Upload the planned geofence to PX4, read it back and compare (``_plan_px4_fence`` first)."""
        try:
            self.operator.install_fence(self.fence)
        finally:
            self.result.operator = vars(self.operator.report).copy()
        self.echo(f"PX4 geofence installed and read back: envelope + {self.fence_margin:.1f} m (stopping from "
                  f"{self.cfg.fence_speed:g} m/s), ceiling {self.fence.max_height:.1f} m, action {self.fence.action}")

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
    def run(self, target: FlightTarget) -> FlightResult:
        """Fly on ``target`` (PX4: ``hil.offboard.Offboard(link, clock=flight.clock)``); the loop ticks on the
        target's clock, the time base of what it reports."""
        self.target, self.clock = target, target.clock
        try:
            return self._run()
        finally:
            try:
                self._clear_px4_fence()
                self._restore_params()
            finally:
                if self.operator is not None:
                    self.operator.close()

    def _clear_px4_fence(self) -> None:
        """The fence this flight uploaded is removed again (its GF_ parameters are journaled and put back)."""
        from hil.px4_operator import OperatorError

        if self.operator is None or not self.operator.report.fence_vertices:
            return
        try:
            self.operator.clear_fence()
        except OperatorError as exc:
            self.result.notes.append(f"{exc}: remove it by hand (QGroundControl, Plan -> Geofence)")
            self.echo(f"WARNING: {exc}")
        self.result.operator = vars(self.operator.report).copy()

    # ------------------------------------------------------------------ parameters (hil.param_journal)
    def _plan_params(self) -> None:
        """Read what this flight's parameters are now; put back first what a killed flight left changed."""
        cfg, target = self.cfg, self.target
        if cfg.restore_params:
            left = ParamJournal.load(cfg.hil, target.vehicle_id)
            if left is not None:
                self.echo(f"restoring {len(left.params)} PX4 parameters a previous flight left changed "
                          f"({left.path})")
                failed = restore(left, target.set_param, target.read_param_value)
                if failed:
                    raise TargetError(f"could not restore {', '.join(failed)} from {left.path}")
        params = px4_params_for(self.drone, sitl=cfg.hil == "px4-sitl", real=cfg.hil == "real")
        if "MPC_THR_HOVER" in params:
            params["MPC_THR_HOVER"] = round(hover_thrust(self.thrust_drone), 4)  # SIH: its own airframe
        self.param_changes = plan_changes(params, target.read_param_value)
        if cfg.restore_params and not cfg.dry_run:
            self.journal = ParamJournal(cfg.hil, target.vehicle_id)

    def _journal_fence_params(self) -> None:
        """The operator link sets PX4's geofence parameters: their old values go into the journal first."""
        from hil.px4_operator import GF_PARAM_NAMES

        if self.journal is None:
            return
        for name in GF_PARAM_NAMES:
            if name not in self.journal.params:
                self.journal.params[name] = self.target.read_param_value(name)
        self.journal.write()

    def _restore_params(self) -> None:
        if self.journal is None or not self.journal.params or self.target is None:
            return
        try:
            failed = restore(self.journal, self.target.set_param, self.target.read_param_value)
        except TargetError as exc:
            failed = [str(exc)]
        if failed:
            msg = (f"PX4 parameters not restored: {', '.join(failed)}; the next `quadrace fly` (or `quadrace fly "
                   f"--restore`) on this vehicle puts them back from {self.journal.path}")
            self.result.notes.append(msg)
            self.echo(f"WARNING: {msg}")
        else:
            self.result.params_restored = sorted(self.journal.params)
            self.echo(f"PX4 parameters put back: {', '.join(sorted(self.journal.params))}")

    def _run(self) -> FlightResult:
        cfg, target = self.cfg, self.target
        self.result.hover_thrust_theory = hover_thrust(self.thrust_drone)  # thrust_drone may be set after init
        mode = target.connect(cfg.connect_timeout)
        self.echo(f"autopilot found: system {target.vehicle_id}, mode {mode.name}, armed {mode.armed}")
        target.request_streams()
        if cfg.set_params:
            self._plan_params()
            if not cfg.dry_run:  # a dry run changes nothing on the vehicle: the checklist shows what would change
                apply_changes(self.param_changes, self.journal, target.set_param)
        t_wait = time.monotonic()
        while self._state() is None:
            if self.origin_from_lla is not None and target.origin_lla() is None:
                self._ask_origin(target)
            target.pump(0.2)
            if time.monotonic() - t_wait > cfg.state_timeout:
                raise TargetError(f"no state estimate within {cfg.state_timeout:.0f} s "
                                  f"({'ODOMETRY from PX4' if self.state_fn is None else 'mocap'})")
        t_origin = time.monotonic()  # with mocap as the state PX4's origin is still needed (fallback, ULog)
        while self.origin_from_lla is not None and target.origin_lla() is None and time.monotonic() - t_origin < 5.0:
            self._ask_origin(target)
            target.pump(0.2)
        self._state()
        if cfg.operator:
            self._plan_px4_fence()
            if not cfg.dry_run:  # a dry run uploads nothing: the checklist shows the fence a flight would install
                self._journal_fence_params()
                self._install_px4_fence()
        if mode.offboard or mode.landing:  # PX4 refuses to arm there without a stream
            target.stream_idle(1.0)
            target.hold()
        if self.confirm is not None and not self.confirm(self._checklist()):
            raise ConfigError("pre-flight checklist not confirmed; nothing armed")
        target.stream_idle(1.2)  # proof of life >= 1 s before arming in / switching to OFFBOARD
        if cfg.dry_run:
            result = self._dry_run()
            self._link_summary()
            return result
        target.arm(retry_for=cfg.arm_retry)
        target.start_offboard()
        if not target.wait_mode(lambda m: m.offboard and m.armed, 3.0, keep_streaming=0.0):
            now = target.mode()
            raise TargetError(f"PX4 did not enter armed OFFBOARD (mode {now.name if now else '?'})")
        self.echo("armed, OFFBOARD")
        try:
            try:
                self._fly_phases()
            finally:
                self._hold_world(None)  # landing waits and PX4's own modes run on a free world
        except KeyboardInterrupt:  # outside the loop's braking (take-off, landing) or the second Ctrl-C: kill
            self._interrupts += 1
            if self._interrupts > 1:
                self._end(Trigger("operator", "second Ctrl-C", DISARM))
            else:
                self._end(Trigger("operator", "Ctrl-C", LAND))
                try:
                    self.result.landed = self._wait_disarmed(20.0)
                except KeyboardInterrupt:
                    self._end(Trigger("operator", "second Ctrl-C", DISARM))
        p = np.array(self._periods[1:]) * 1e3 if len(self._periods) > 1 else np.zeros(1)
        self.result.loop_period_ms = stats_ms(p)
        self._policy_summary()
        self.result.setpoints_sent = target.setpoints_sent
        self._link_summary()
        if self.operator is not None:
            self._download_ulog()
        return self.result

    def _link_summary(self) -> None:
        self.result.link, note = self.target.link_report()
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
                 "  offboard link: " + self.target.describe_link(),
                 f"  geofence {self.env.box_min} .. {self.env.box_max} m, max tilt {self.env.max_tilt_deg} deg",
                 "  PX4's own geofence: " + self._fence_line(),
                 "  PX4 parameters this flight changes (put back when it ends): "
                 + (", ".join(str(c) for c in self.param_changes) or "none"),
                 "  offboard loss -> Land (COM_OBL_RC_ACT 4); kill switch in reach; area clear",
                 f"  hover thrust assumed {hover_thrust(self.thrust_drone):.3f} (THR_MDL_FAC matched?)"]
        return "\n".join(lines)

    def _fence_line(self) -> str:
        if self.operator is None:
            return "NONE (no --operator link)"
        done = "installed and read back" if self.operator.report.fence_verified else "a flight would install"
        return (f"{done} through {self.cfg.operator}: envelope + {self.fence_margin:.1f} m, ceiling "
                f"{self.fence.max_height:.1f} m, action {self.fence.action}")

    def _dry_run(self) -> FlightResult:
        """Everything but arming: run the policy on the live state for 2 s and stream idle setpoints."""
        for _ in range(int(2.0 * self.cfg.rate_hz)):
            s = self._state()
            action = self.policy.act(s)
            self.log.add(s.t, PHASE_IDLE, s, action, 0.0, self.policy.gate_idx)
            self.target.send_rates(np.zeros(3), 0.0)
            self.target.pump(self.period)
        self.result.notes.append("dry run: not armed")
        self.result.gates_total = 0
        return self.result

    def _tick_wait(self, t_next: float) -> None:
        while True:
            remaining = t_next - self.clock()
            if remaining <= 0:
                return
            self.target.pump(min(remaining, 0.005))

    def _clock(self) -> float:
        """Seconds on the flight's clock: the simulation's in lockstep SITL (``sim_clock``), else wall time."""
        return self.sim_clock() if self.sim_clock is not None else time.monotonic()

    def _fallback_state(self, now: float) -> VehicleState | None:
        """PX4's own estimate, for braking when our state source (mocap) is gone; None if it is stale too."""
        est = self.target.estimate() if self.target is not None else None
        if est is None or not est.finite() or now - est.t > self.env.max_state_age:
            return None
        return VehicleState(t=est.t, p=est.p + self.origin_offset, q=est.q, v=est.v, omega=est.omega)

    def _recover(self, trig: Trigger, s: VehicleState | None, now: float) -> VehicleState | None:
        """A trigger in the air: the state to brake on (ours, else PX4's estimate), or None when quadrace cannot
        stop the vehicle itself (no state, PX4 silent, the simulator gone): then PX4's failsafe takes over."""
        if trig.action in (DISARM, PX4) or trig.cause == "link_lost":
            return None
        if s is not None and s.finite() and now - s.t <= self.env.max_state_age:
            return s
        return self._fallback_state(now)

    def _fly_phases(self) -> None:
        cfg, trk = self.cfg, self.track
        hold = PositionController(self.drone)
        # after a race at 10-20 m/s: damp the velocity at constant height (BrakeController: 60 deg tilt cap,
        # thrust never below altitude hold) before descending; braking and descending at once overturned it
        z_brake = 1.0
        start = self.policy.task.start_centre()
        phase, t_phase, near_since, hover_thr = PHASE_TAKEOFF, self.clock(), None, []
        t_next = self.clock()
        last_tick = t_next
        race_t0 = race_clock0 = None
        race_limit = trk.time_limit * (cfg.laps or trk.laps) * 2.0
        abort: Trigger | None = None  # an operator abort (Ctrl-C) waiting for the next tick
        silent_until = 0.0  # a forced link cut: no setpoints until then
        while True:
            try:
                self._tick_wait(t_next)
            except KeyboardInterrupt:
                self._interrupts += 1
                if self._interrupts > 1 or phase == PHASE_TAKEOFF:
                    raise
                abort = Trigger("operator", "Ctrl-C (again: motors off)", LAND)
            now = self.clock()
            lateness = now - t_next
            t_next += self.period
            self._hold_world(now + HOLD_SLACK * self.period)  # the world waits while this tick is computed
            self._periods.append(now - last_tick)
            last_tick = now
            s = self._state()
            recovering = phase in (PHASE_BRAKE, PHASE_LAND)
            trig = abort or (self.on_tick() if self.on_tick else None)
            abort = None
            if trig is not None and recovering and trig.action != DISARM:
                trig = None  # a crash flag seen again while already stopping: the stop goes on
            trig = trig or self._px4_took_over()
            if phase == PHASE_RACE and cfg.force_ending is not None and trig is None:
                trig, silent_until = self._force(cfg.force_ending, now - race_t0, s, now, silent_until)
            trig = trig or self.safety.check(now, s, phase == PHASE_RACE, lateness, self.period,
                                             self.target.last_heard())
            if trig is not None and phase != PHASE_TAKEOFF:
                s_brake = self._recover(trig, s, now)
                if s_brake is not None and not recovering:
                    self._begin_brake(trig, s_brake)
                    phase, t_phase, z_brake, trig, s = PHASE_BRAKE, now, max(float(s_brake.p[2]), 1.0), None, s_brake
                elif s_brake is not None and trig.cause in ("no_state", "nan", "stale_state"):
                    trig, s = None, s_brake  # our source dropped out while stopping: go on with PX4's estimate
            if trig is not None:
                self._end(trig)
                self._land_once_held()
                self.result.landed = self._wait_disarmed(30.0)
                return
            if phase == PHASE_TAKEOFF:
                action = hold.act(s, start, yaw_ref=trk.start_yaw)
                near = np.linalg.norm(s.p - start) < 0.3 and np.linalg.norm(s.v) < 0.3
                near_since = (near_since or now) if near else None
                if near:
                    hover_thr.append(float(normalized_thrust(action[0], self.thrust_drone)))
                if near_since is not None and now - near_since > 2.0:
                    self.result.hover_thrust = float(np.mean(hover_thr[-50:]))
                    phase, race_t0, race_clock0 = PHASE_RACE, now, self._clock()
                    self.policy.reset()
                    self.echo(f"at start: hover thrust {self.result.hover_thrust:.3f} "
                              f"(theory {self.result.hover_thrust_theory:.3f}); racing")
                elif now - t_phase > cfg.takeoff_timeout:
                    self._end(Trigger("takeoff", f"did not reach the start point in {cfg.takeoff_timeout:.0f} s"))
                    self.result.landed = self._wait_disarmed(30.0)
                    return
            elif phase == PHASE_RACE:
                before = self.policy.gate_idx
                action, trig = self.race_tick(s)
                if trig is not None:  # the policy failed (NaN, MPC): our brake takes over from this tick
                    self.log.add(now, phase, s, action, float("nan"), self.policy.gate_idx)
                    self._begin_brake(trig, s)
                    phase, t_phase, z_brake = PHASE_BRAKE, now, max(float(s.p[2]), 1.0)
                    action = self.brake.act(s, z_brake)
                else:
                    if self.policy.gate_idx > before and self.policy.gate_idx % max(trk.num_gates, 1) == 0:
                        self.result.lap_times.append(self._clock() - race_clock0 - sum(self.result.lap_times))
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
                if np.linalg.norm(s.v) < 0.5 or now - t_phase > 8.0:
                    phase, t_phase = PHASE_LAND, now
                    self.result.stopped_at = [round(float(x), 2) for x in s.p]
            else:  # descend over the current x/y, then PX4 Land finishes (its land detector disarms)
                target = np.array([s.p[0], s.p[1], 0.4])
                action = hold.act(s, target, v_ref=np.array([0, 0, -0.5]))
                if s.p[2] < 0.6 or now - t_phase > 15.0:
                    self._hold_world(None)
                    self.target.land()
                    self.result.landed = self._wait_disarmed(30.0)
                    return
            thrust = self._send(action) if now >= silent_until else float("nan")
            self.log.add(now, phase, s, action, thrust, self.policy.gate_idx)
            self._hold_world(t_next + HOLD_SLACK * self.period)

    def _hold_world(self, t: float | None) -> None:
        if self.hold_world_at is not None:
            self.hold_world_at(t)

    def _px4_took_over(self) -> Trigger | None:
        """PX4 left OFFBOARD while armed (its failsafe, or the safety pilot's switch): it has the vehicle now."""
        m = self.target.mode()
        if m is not None and m.armed and not m.offboard:
            return Trigger("px4_mode", f"PX4 left OFFBOARD (now {m.name}): PX4 / the pilot has the vehicle", PX4)
        return None

    def _force(self, spec: tuple[str, float], t_race: float, s: VehicleState, now: float,
               silent_until: float) -> tuple[Trigger | None, float]:
        """A forced ending for tests on SITL (``FlightConfig.force_ending`` = (kind, race time s)): the real
        check is made to fire (tilt limit 1 deg; the fence moved just behind the vehicle), or an operator abort,
        or the setpoint stream cut for ``LINK_CUT_S`` (PX4's offboard-loss failsafe). Fires once."""
        kind, at = spec
        if t_race < at or self._forced:
            return None, silent_until
        self._forced = True
        self.result.notes.append(f"forced ending '{kind}' at race time {t_race:.2f} s, {np.linalg.norm(s.v):.1f} m/s")
        e = self.safety.env
        if kind == "tilt":
            self.safety = SafetyMonitor(replace(e, max_tilt_deg=1.0))
        elif kind == "fence":
            ax = int(np.argmax(np.abs(s.v[:2])))  # the fence edge the vehicle is flying towards, just behind it
            lo, hi = np.array(e.box_min), np.array(e.box_max)
            if s.v[ax] > 0:
                hi[ax] = s.p[ax] - 0.05
            else:
                lo[ax] = s.p[ax] + 0.05
            self.safety = SafetyMonitor(replace(e, box_min=tuple(lo), box_max=tuple(hi)))
        elif kind == "abort":
            return Trigger("operator", "forced abort", LAND), silent_until
        elif kind == "link":
            return None, now + LINK_CUT_S
        return None, silent_until

    def _begin_brake(self, trig: Trigger, s: VehicleState) -> None:
        """A race-phase trigger with a usable state: record it (the flight is not clean), stop in OFFBOARD with our
        brake at constant height (not PX4's Land/Hold, which flew on at speed on SITL), then descend and land.
        The geofence and tilt limit give the brake room: box + stopping distance, no tilt limit."""
        speed = float(np.linalg.norm(s.v))
        self.result.trigger = self.result.trigger or f"{trig.cause}: {trig.detail} -> brake"
        self.echo(f"SAFETY: {trig.cause}: {trig.detail} at {speed:.1f} m/s -> brake, then land")
        self.widen_fence_for_braking(s)

    def widen_fence_for_braking(self, s: VehicleState) -> float:
        """Let the geofence leave room to stop: the box grows (x, y) by the stopping distance at the current
        speed (BrakeController.stopping_distance, 16.9 m at 20 m/s). Returns that distance."""
        speed = float(np.linalg.norm(s.v[:2]))
        margin = float(self.brake.stopping_distance(speed))
        e = self.safety.env
        lo, hi = np.array(e.box_min), np.array(e.box_max)
        lo[:2] -= margin
        hi[:2] += margin
        # stopping: the brake may pass any tilt on the way round from racing attitude; no speed limit
        self.safety = SafetyMonitor(replace(e, box_min=tuple(lo), box_max=tuple(hi), max_tilt_deg=180.0,
                                            max_speed=None))
        self.result.notes.append(f"braking from {speed:.1f} m/s: stopping distance <= {margin:.1f} m, geofence "
                                 f"widened to {np.round(lo, 1).tolist()} .. {np.round(hi, 1).tolist()}")
        return margin

    def _land_once_held(self) -> None:
        """After the autopilot took over with its Hold (the offboard-loss failsafe ``hil.px4_params`` sets): once
        its estimate says the vehicle has stopped (< ``HELD_SPEED`` m/s), ask it to Land there. Stopping at height
        first, then descending, is what lands a vehicle taken over at racing speed without touching down moving.
        Any other mode (a pilot's, the autopilot's own Land) is left alone."""
        deadline = self.target.clock() + HOLD_PATIENCE_S
        while self.target.clock() < deadline:
            m = self.target.mode()
            if m is None or not m.armed or not m.holding:
                return
            est = self.target.estimate()
            if est is not None and est.finite() and float(np.linalg.norm(est.v)) < HELD_SPEED:
                self.result.notes.append(f"{m.name}: stopped at {np.round(est.p + self.origin_offset, 1).tolist()}"
                                         " -> Land")
                try:
                    self.target.land()
                except TargetError as exc:
                    self.result.notes.append(f"Land after Hold refused: {exc}")
                return
            self.target.wait_mode(lambda m: not m.holding, 0.1)

    def _wait_disarmed(self, timeout: float) -> bool:
        """Wait for PX4's land detector to disarm. Never disarms in the air: past ``timeout`` quadrace disarms only
        if PX4 reports the vehicle on the ground (EXTENDED_SYS_STATE), else it asks for Land again and waits
        (up to ``LAND_PATIENCE_S`` more), then leaves the vehicle to PX4's Land. Returns True once disarmed."""
        self._hold_world(None)
        if self.target.wait_mode(lambda m: not m.armed, timeout):
            return True
        deadline = time.monotonic() + LAND_PATIENCE_S
        while time.monotonic() < deadline:
            m = self.target.mode()
            if m is not None and m.on_ground:  # the autopilot's land detector, never our guess
                self.result.notes.append(f"on the ground but still armed {timeout:.0f} s after Land: disarmed")
                try:
                    self.target.disarm(force=False)
                except TargetError:
                    pass
                return self.target.wait_mode(lambda m: not m.armed, 5.0)
            try:
                self.target.land()
            except TargetError:
                pass
            if self.target.wait_mode(lambda m: not m.armed, 5.0):
                return True
        self.result.notes.append(f"still armed and not on the ground {timeout + LAND_PATIENCE_S:.0f} s after Land: "
                                 "left to PX4's Land (never disarmed in the air)")
        return False
