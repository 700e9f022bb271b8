"""The flight envelope: pure checks that turn a state + loop health into "keep flying" or a reason to stop.

Each trigger names its cause and the response PX4 is asked for when quadrace cannot stop the vehicle itself
(LAND: PX4 lands on its own estimate; HOLD: PX4 holds position; DISARM: only for the operator's second Ctrl-C or a
simulator that is gone). In the race phase the runtime first brakes in OFFBOARD on any trigger it still has a
state for (hil.runtime ``Flight``), so these responses are the fallback. The envelope never commands PX4 itself:
the runtime does, so the same checks run in tests, in SITL and on a vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.frames import tilt_angle
from hil.state import VehicleState

LAND, HOLD, DISARM = "land", "hold", "disarm"
PX4 = "px4"  # PX4 (its failsafe) or the safety pilot already has the vehicle: command nothing


@dataclass(frozen=True)
class Trigger:
    cause: str  # short id: geofence, tilt, min_altitude, stale_state, nan, solver, overrun, link_lost, crash, ...
    detail: str
    action: str = LAND

    def __str__(self) -> str:
        return f"{self.cause}: {self.detail} -> {self.action}"


@dataclass(frozen=True)
class Envelope:
    """Limits, SI units, world ENU. ``min_altitude`` is enforced only after take-off (``airborne``)."""

    box_min: tuple[float, float, float] = (-12.0, -12.0, -0.5)
    box_max: tuple[float, float, float] = (12.0, 12.0, 6.0)
    max_tilt_deg: float = 80.0  # fly derives it from the policy's envelope (hil.flight_envelope)
    max_speed: float | None = None  # m/s in the race phase; None: unchecked
    min_altitude: float = 0.3  # m, while airborne in the race phase
    max_state_age: float = 0.1  # s: mocap/estimate older than this -> stale (mocap dropout > 100 ms)
    max_overruns: int = 5  # consecutive control ticks more than half a period late
    max_overrun_factor: float = 3.0  # a single tick later than this many periods
    link_timeout: float = 0.5  # s without any message from PX4
    on_stale: str = LAND  # with mocap gone PX4 cannot hold position; Land uses its own descent logic
    plausible_speed: float = 60.0  # m/s: a finite state faster than this is a broken estimate, not a fast drone
    max_omega: tuple[float, float, float] = (20.0, 20.0, 8.0)  # rad/s body: 2 x the 4s drone's rate limits

    @staticmethod
    def for_track(box_min: np.ndarray, box_max: np.ndarray, margin: float = 1.0,
                  rate_limits: np.ndarray | None = None) -> Envelope:
        """The track's box plus ``margin``; with the drone's ``rate_limits`` the plausible rates are 2x those."""
        lo = np.asarray(box_min, dtype=float) - margin
        hi = np.asarray(box_max, dtype=float) + margin
        extra = {} if rate_limits is None else {"max_omega": tuple(2.0 * np.asarray(rate_limits, dtype=float))}
        return Envelope(box_min=(lo[0], lo[1], min(lo[2], -0.5)), box_max=tuple(hi), **extra)


class SafetyMonitor:
    """Stateful wrapper (overrun counter) around the envelope. ``check`` returns the first trigger or None."""

    def __init__(self, env: Envelope):
        self.env = env
        self.overruns = 0

    def check(self, now: float, state: VehicleState | None, airborne: bool, lateness: float, period: float,
              last_rx: float, action: np.ndarray | None = None, solver_ok: bool = True) -> Trigger | None:
        """``lateness``: how far behind its schedule this control tick started (s); a tick later than half a
        period is an overrun (the previous tick's work ran into this one's slot)."""
        e = self.env
        if state is None:
            return Trigger("no_state", "no state estimate received", e.on_stale)
        if not state.finite():
            return Trigger("nan", "state contains NaN/inf", LAND)
        age = now - state.t
        if age > e.max_state_age:
            return Trigger("stale_state", f"state is {1e3 * age:.0f} ms old (limit {1e3 * e.max_state_age:.0f} ms)",
                           e.on_stale)
        if now - last_rx > e.link_timeout:
            return Trigger("link_lost", f"nothing from PX4 for {now - last_rx:.2f} s (PX4 runs its own "
                                        "offboard-loss failsafe, COM_OBL_RC_ACT)", LAND)
        implausible = self.check_plausible(state)
        if implausible is not None:
            return implausible
        p = state.p
        if np.any(p < e.box_min) or np.any(p > e.box_max):
            lo, hi = (np.round(np.asarray(b, dtype=float), 2).tolist() for b in (e.box_min, e.box_max))
            return Trigger("geofence", f"position {np.round(p, 2).tolist()} outside box {lo}..{hi}", HOLD)
        tilt = float(np.degrees(tilt_angle(state.q)))
        if tilt > e.max_tilt_deg:
            return Trigger("tilt", f"tilt {tilt:.0f} deg > {e.max_tilt_deg:.0f} deg", LAND)
        speed = float(np.linalg.norm(state.v))
        if airborne and e.max_speed is not None and speed > e.max_speed:
            return Trigger("overspeed", f"speed {speed:.1f} m/s > {e.max_speed:.1f} m/s", LAND)
        if airborne and p[2] < e.min_altitude:
            return Trigger("min_altitude", f"altitude {p[2]:.2f} m < {e.min_altitude:.2f} m", HOLD)
        out = self.check_output(action, solver_ok)
        if out is not None:
            return out
        if lateness > e.max_overrun_factor * period:
            return Trigger("overrun", f"control tick {1e3 * lateness:.1f} ms late (period {1e3 * period:.0f} ms)",
                           LAND)
        self.overruns = self.overruns + 1 if lateness > 0.5 * period else 0
        if self.overruns >= e.max_overruns:
            return Trigger("overrun", f"{self.overruns} consecutive ticks over the {1e3 * period:.0f} ms deadline",
                           LAND)
        return None

    def check_plausible(self, state: VehicleState) -> Trigger | None:
        """A finite state no vehicle of ours can be in (a broken or forged estimate): speed above ``plausible_speed``,
        body rates beyond ``max_omega``, or a quaternion far from unit length."""
        e = self.env
        speed = float(np.linalg.norm(state.v))
        if speed > e.plausible_speed:
            return Trigger("implausible_state", f"speed {speed:.3g} m/s > {e.plausible_speed:.0f} m/s", LAND)
        omega = np.abs(np.asarray(state.omega, dtype=float))
        if np.any(omega > np.asarray(e.max_omega)):
            return Trigger("implausible_state", f"body rates {np.round(state.omega, 1).tolist()} rad/s beyond "
                                                f"{list(e.max_omega)} rad/s", LAND)
        qn = float(np.linalg.norm(state.q))
        if not 0.9 < qn < 1.1:
            return Trigger("implausible_state", f"attitude quaternion norm {qn:.3g} (expected 1)", LAND)
        return None

    @staticmethod
    def check_output(action: np.ndarray | None, solver_ok: bool = True, detail: str = "") -> Trigger | None:
        """The policy's own health, checked right after it ran (the runtime calls this every race tick):
        a non-finite action, or an MPC solve the solver flagged as failed (its fallback action is finite but the
        cost map gave it garbage or the solve broke down)."""
        if action is not None and not np.all(np.isfinite(action)):
            return Trigger("nan", f"policy output {action} is not finite", LAND)
        if not solver_ok:
            return Trigger("solver", f"MPC solver reported a failure{detail}", LAND)
        return None

