"""What a flight is asked to do (``FlightConfig``) and what it reports (``FlightResult``, written to
``result.json`` by ``hil.flight_log.save_result``); the phase codes of the flight log."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from hil.safety import Envelope

HIL_TARGETS = ("px4-sitl", "px4-sih", "real")


@dataclass
class FlightConfig:
    hil: str = "px4-sitl"
    connect: str = "udpin://127.0.0.1:14540"
    rate_hz: float = 50.0
    connect_timeout: float = 30.0
    state_timeout: float = 30.0  # s to wait for the first state estimate
    takeoff_timeout: float = 25.0
    arm_retry: float = 30.0  # s of re-trying while PX4's preflight checks settle after boot
    laps: int | None = None  # default: the track's
    state_source: str = "px4"  # px4 (ODOMETRY telemetry) | mocap (emulated in SITL: world truth; real: mocap)
    dry_run: bool = False
    set_params: bool = True
    restore_params: bool = True  # journal and put back what the flight changes (off: a PX4 that dies with us)
    out: str = "flight"
    envelope: Envelope | None = None
    hold_speed: float = 3.0  # m/s: a geofence breach faster than this brakes first (PX4's Hold only below it)
    # The operator link (hil.px4_operator, MAVSDK): PX4's own geofence before arming, the ULog after landing.
    operator: str | None = None  # MAVLink URL of a second link to PX4, e.g. udpin://127.0.0.1:14550 (SITL's GCS port)
    fence_speed: float = 25.0  # m/s: PX4's fence = our envelope + the stopping distance from this speed + 1 m
    force_ending: tuple[str, float] | None = None  # SITL tests: (tilt|fence|abort|link, race time s), runtime._force
    fence_action: str = "land"  # PX4's GF_ACTION when its fence is breached (hil.px4_operator.GF_ACTIONS)


@dataclass
class FlightResult:
    target: str
    gates_passed: int = 0
    gates_total: int = 0
    lap_times: list[float] = field(default_factory=list)
    crashed: bool = False
    trigger: str | None = None
    landed: bool = False
    hover_thrust: float | None = None  # measured mean normalized thrust while holding the start point
    hover_thrust_theory: float | None = None
    loop_period_ms: dict[str, float] = field(default_factory=dict)
    policy_ms: dict[str, float] = field(default_factory=dict)  # wall time of one policy step (obs -> action)
    mpc_failures: int = 0  # AC-MPC solves flagged failed (each one also ends the flight: trigger "solver")
    mpc_unconverged: int = 0  # solves that stopped at max_iter without meeting tol / u_tol (acmpc.solver)
    mpc_iters_mean: float | None = None
    hold_error_m: dict[str, float] = field(default_factory=dict)  # hover: |p - target| in the policy phase
    setpoints_sent: int = 0
    files: dict[str, str] = field(default_factory=dict)
    bridge: dict[str, Any] = field(default_factory=dict)
    link: dict[str, Any] = field(default_factory=dict)  # offboard link counters (Flight._link_summary)
    smoothness: dict[str, float] = field(default_factory=dict)  # race-phase commands (quadrace.smoothness)
    operator: dict[str, Any] = field(default_factory=dict)  # hil.px4_operator.OperatorReport: fence, ULog
    max_tilt_deg: float | None = None  # deg, the world's truth over the flight (px4-sitl)
    gate_clearance: dict[str, Any] = field(default_factory=dict)  # m to the opening's edge at each true crossing
    px4_failsafes: list[str] = field(default_factory=list)  # PX4's "Failsafe: ..." messages (its console log)
    stopped_at: list[float] | None = None  # m, world: where the brake brought the vehicle to a stop
    params_restored: list[str] = field(default_factory=list)  # PX4 parameters put back after the flight
    limits: str | None = None  # the race-phase safety limits and where they came from (hil.flight_envelope)
    px4_origin_world: list[float] | None = None  # m: where PX4's local origin lies in our world (world = local + it)
    ulog_compare: dict[str, Any] = field(default_factory=dict)  # hil.ulog.compare_with_flight: PX4's log vs ours
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.crashed and self.trigger is None and self.gates_passed >= self.gates_total


PHASE_IDLE, PHASE_TAKEOFF, PHASE_RACE, PHASE_LAND, PHASE_BRAKE = 0, 1, 2, 3, 4
