"""The flight-target protocol: what the flight loop (``hil.runtime.Flight``) needs from the vehicle it flies.

A target is an autopilot that takes body-rate + collective setpoints from us (PX4 in OFFBOARD over MAVLink:
``hil.offboard.Offboard``; an in-process stand-in for tests: ``hil.testing.InProcessTarget``). The flight loop,
the safety envelope (``hil.safety``, pure checks) and the race-end logic use only the members below, so a second
autopilot (Betaflight over MSP, ArduPilot GUIDED, a Crazyflie) is one more class implementing them.

Units and frames are quadrace's (docs/conventions.md): SI, world ENU (the target's local frame, which the runtime
places in our world by ``Flight.origin_offset``), body FLU, quaternions w-x-y-z. Every time a target reports
(an estimate's ``t``, ``last_heard``) is on its ``clock``, which is the flight loop's clock too.

What is not here: PX4's geofence upload and ULog download go through the separate operator link
(``hil.px4_operator``, MAVSDK), which the runtime opens when ``FlightConfig.operator`` is set.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hil.state import VehicleState


class TargetError(RuntimeError):
    """The target refused a command, did not answer in time, or its link failed (the message says which and why).
    Implementations raise this or a subclass (PX4: ``hil.offboard.OffboardError``, ``hil.mavlink_io.LinkError``)."""


@dataclass(frozen=True)
class TargetMode:
    """What the autopilot says it is doing, as the flight loop reads it."""

    armed: bool  # motors may spin
    offboard: bool  # our rate setpoints fly the vehicle (PX4: OFFBOARD)
    landing: bool  # the autopilot's own Land mode flies it down (PX4: AUTO_LAND)
    on_ground: bool | None  # its land detector says on the ground; None: it has not said (yet)
    name: str  # the autopilot's own name for the mode, for messages (PX4: "AUTO_HOLD", "OFFBOARD", ...)
    holding: bool = False  # the autopilot's own Hold flies it: stop and stay where it is (PX4: AUTO_LOITER)


@runtime_checkable
class FlightTarget(Protocol):
    """A vehicle the flight loop can fly. Methods that talk to the vehicle raise ``TargetError`` when it refuses
    or stays silent; none of them disarms in the air unless asked to (``disarm(force=True)``)."""

    clock: Callable[[], float]  # s: the time base of everything the target reports; the flight loop ticks on it

    # ------------------------------------------------------------------ connection
    def connect(self, timeout: float = 10.0) -> TargetMode:
        """Find the vehicle (only one may answer) and take the link; returns its mode at connect."""
        ...

    @property
    def vehicle_id(self) -> int:
        """Which vehicle answered (PX4: MAV_SYS_ID): the key of its parameter journal (``hil.param_journal``)."""
        ...

    def pump(self, timeout: float = 0.0) -> None:
        """Handle what the vehicle sent, waiting up to ``timeout`` s for it, and send keep-alives. The flight
        loop calls it between ticks; every reading below is as of the last pump."""
        ...

    def request_streams(self) -> None:
        """Ask the vehicle to send its state estimate (>= the loop's rate) and its landed state."""
        ...

    def request_origin(self) -> None:
        """Ask once (no wait) for the geodetic origin of the vehicle's local frame (``origin_lla``)."""
        ...

    def set_origin(self, lat: float, lon: float, alt: float) -> None:
        """Give the vehicle's estimator the geodetic origin of its local frame (deg, deg, m AMSL; no wait), as a
        mocap-only vehicle needs: its estimate is in the mocap frame and has no GPS fix to take an origin from."""
        ...

    def describe_link(self) -> str:
        """One line for the pre-flight checklist: who holds the link and what foreign traffic was heard."""
        ...

    def link_report(self) -> tuple[dict[str, Any], str | None]:
        """What the link dropped (counters for ``result.json``), and a warning when anyone else sent on it."""
        ...

    # ------------------------------------------------------------------ state
    def estimate(self) -> VehicleState | None:
        """The vehicle's own state estimate in its local frame (p m ENU, q w-x-y-z body FLU -> ENU, v m/s ENU,
        omega rad/s FLU), ``t`` = when it was received (``clock``); None before the first."""
        ...

    def origin_lla(self) -> tuple[float, float, float] | None:
        """(lat deg, lon deg, alt m) of the local frame's origin; None until the vehicle has sent it."""
        ...

    def mode(self) -> TargetMode | None:
        """The latest mode; None before the vehicle has said."""
        ...

    def last_heard(self) -> float:
        """``clock`` time of the last message from the vehicle (0.0: never): the envelope's link-loss check."""
        ...

    def status_texts(self) -> list[str]:
        """The vehicle's recent warnings and errors (its reasons for refusing), oldest first, bounded."""
        ...

    @property
    def setpoints_sent(self) -> int:
        """Rate setpoints sent so far (for the flight result)."""
        ...

    # ------------------------------------------------------------------ parameters
    def read_param_value(self, name: str, timeout: float = 3.0) -> float:
        """A parameter's value (ints as their value, not their wire encoding)."""
        ...

    def set_param(self, name: str, value: float, timeout: float = 3.0) -> None:
        """Set a parameter and wait until the vehicle confirms the new value."""
        ...

    # ------------------------------------------------------------------ commands
    def arm(self, timeout: float = 3.0, retry_for: float = 0.0) -> None:
        """Arm, retrying for ``retry_for`` s while the vehicle's pre-flight checks settle (streaming idle
        setpoints meanwhile); refused -> ``TargetError`` with the vehicle's reason."""
        ...

    def disarm(self, force: bool = False) -> Any:
        """Motors off. ``force``: even in the air (only for the operator's kill); without it the vehicle may
        refuse while flying. Returns the vehicle's answer (PX4: MAV_RESULT); the flight loop confirms a disarm by
        ``wait_mode``, not by it."""
        ...

    def start_offboard(self) -> None:
        """Hand the vehicle to our setpoints (PX4: OFFBOARD). Needs >= 1 s of setpoints first (``stream_idle``)."""
        ...

    def hold(self) -> None:
        """The vehicle's own position hold."""
        ...

    def land(self) -> Any:
        """The vehicle's own Land (it disarms itself after touchdown). Returns its answer, as ``disarm``."""
        ...

    def wait_mode(self, pred: Callable[[TargetMode], bool], timeout: float,
                  keep_streaming: float | None = None) -> bool:
        """Pump until ``pred(mode())`` or ``timeout`` s; ``keep_streaming`` = thrust of zero-rate setpoints sent
        meanwhile (None: send nothing). True if ``pred`` held."""
        ...

    # ------------------------------------------------------------------ setpoints
    def send_rates(self, rates_flu: np.ndarray, thrust: float) -> None:
        """One setpoint: body rates (3,) rad/s FLU and normalized collective thrust 0..1 (``hil.px4_params``).
        Non-finite values are refused (``TargetError``), out-of-range ones clipped."""
        ...

    def stream_idle(self, seconds: float, rate_hz: float = 50.0, thrust: float = 0.0) -> None:
        """Zero-rate setpoints at ``thrust`` for ``seconds``: the proof of life before arming / offboard."""
        ...

    def send_external_state(self, s: VehicleState) -> None:
        """An external pose + velocity (mocap, world = the target's local frame) for the vehicle's estimator."""
        ...


class PumpedWaits:
    """``wait_mode`` and ``stream_idle`` of the protocol, written once on top of a target's ``clock``, ``pump``,
    ``send_rates`` and ``mode`` (PX4's ``Offboard`` and the in-process target pump their links the same way)."""

    def wait_mode(self, pred: Callable[[TargetMode], bool], timeout: float,
                  keep_streaming: float | None = None) -> bool:
        """Pump until ``pred(mode())`` or ``timeout`` s; ``keep_streaming`` = thrust of zero-rate setpoints sent
        meanwhile (None: send nothing). True if ``pred`` held."""
        deadline = self.clock() + timeout
        while self.clock() < deadline:
            if keep_streaming is not None:
                self.send_rates(np.zeros(3), keep_streaming)
            self.pump(0.02)
            mode = self.mode()
            if mode is not None and pred(mode):
                return True
        return False

    def stream_idle(self, seconds: float, rate_hz: float = 50.0, thrust: float = 0.0) -> None:
        """Zero-rate setpoints at ``thrust`` for ``seconds`` (proof of life before arming or OFFBOARD)."""
        end = self.clock() + seconds
        while self.clock() < end:
            self.send_rates(np.zeros(3), thrust)
            self.pump(1.0 / rate_hz)
