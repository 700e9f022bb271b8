"""The operator side of a flight, through MAVSDK (PyPI ``mavsdk`` 4.x, the native ``libcmavsdk`` binding), on a
MAVLink link of its own to PX4 (PX4 SITL's GCS port ``udpin://127.0.0.1:14550``; on a vehicle, a mavlink-router
endpoint):

- **PX4's own geofence**, an independent safety layer that still holds if quadrace's process dies: one inclusion
  polygon (the flight envelope's x/y box widened by the stopping distance at ``fence_speed``, so our own braking,
  which widens our fence by the same bound, never reaches it), ``GF_MAX_VER_DIST`` above home, ``GF_ACTION``
  (default Land) and ``GF_PREDICT = 0`` (PX4's predictive fence would trigger at racing speed long before the
  boundary). Uploaded through the mission protocol, **downloaded again and compared** vertex by vertex (to PX4's
  1e-7 deg storage), the parameters read back; anything refused or different refuses the flight with PX4's answer.
- **Arm / land / kill** (``Action``): kill is the operator's last resort (motors off, the vehicle falls).
- **The flight's ULog** (``LogFiles``): the newest log entry downloaded into the flight's folder after landing.

Why two libraries: the 50 Hz setpoint stream and the safety monitor stay on ``hil.offboard`` (pymavlink framing
of our own): that link locks to the autopilot's address, drops and counts foreign senders, survives fuzzed input
(tests/test_hil_link_safety.py) and runs in lockstep with the SITL bridge; MAVSDK would re-send setpoints on its
own 20 Hz timer and hide those counters. MAVSDK does what it is best at: the multi-message protocols (mission
transfer with retries, log transfer) that a hand-written version would get subtly wrong.
Geodetic conversion is the caller's (``lla_from_world``): the SITL bridge's home for ``px4-sitl``, PX4's
GPS_GLOBAL_ORIGIN (the EKF's local origin, where the mocap frame is placed) on a real vehicle.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.offboard import OffboardError
from quadrace import ConfigError
from quadrace.extras import import_extra, install_hint

# PX4's GF_ACTION values as PX4's parameter reference lists them (not PX4's MAVLink FENCE_ACTION enum, which
# numbers differently); not checked against a PX4 build here (none could be fetched): verify on the vehicle
GF_PARAM_NAMES = ("GF_ACTION", "GF_MAX_VER_DIST", "GF_PREDICT")  # what install_fence sets (FenceSpec.params)
GF_ACTIONS = {"none": 0, "warning": 1, "hold": 2, "return": 3, "terminate": 4, "land": 5}
LATLON_STEP = 1e-7  # deg: PX4 stores fence vertices as int32 1e7 deg


class OperatorError(OffboardError):
    """The operator link failed or PX4 refused / changed what was asked (the message says which and why)."""


@dataclass(frozen=True)
class FenceSpec:
    """PX4's geofence for one flight: ``vertices`` (lat, lon) deg of the inclusion polygon (counter-clockwise seen
    from above), ``max_height`` m above home (GF_MAX_VER_DIST), ``action`` a key of ``GF_ACTIONS``."""

    vertices: tuple[tuple[float, float], ...]
    max_height: float
    action: str = "land"

    def params(self) -> dict[str, float | int]:
        return {"GF_ACTION": GF_ACTIONS[self.action], "GF_MAX_VER_DIST": float(self.max_height), "GF_PREDICT": 0}


def fence_for_envelope(box_min: Any, box_max: Any, margin: float, lla_from_world: Callable[[np.ndarray], tuple],
                       height_margin: float = 2.0, action: str = "land") -> FenceSpec:
    """The envelope's box (world ENU, m) widened by ``margin`` m in x/y, as a geodetic polygon; the ceiling is the
    box top + ``height_margin`` (home is on the ground, z = 0)."""
    if action not in GF_ACTIONS:
        raise ConfigError(f"PX4 geofence action {action!r} unknown (known: {', '.join(GF_ACTIONS)})")
    if not (np.isfinite(margin) and margin >= 0):
        raise ConfigError(f"PX4 geofence margin must be >= 0 m, got {margin}")
    lo, hi = np.asarray(box_min, dtype=float), np.asarray(box_max, dtype=float)
    x0, y0, x1, y1 = lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]  # counter-clockwise in ENU
    vertices = tuple(tuple(float(c) for c in lla_from_world(np.array([x, y, 0.0]))[:2]) for x, y in corners)
    return FenceSpec(vertices, float(hi[2] + height_margin), action)


@dataclass
class OperatorReport:
    """What the operator link did (``result.json`` ``operator``)."""

    url: str
    connected_s: float | None = None
    fence_vertices: list[list[float]] = field(default_factory=list)
    fence_params: dict[str, float] = field(default_factory=dict)
    fence_verified: bool = False
    fence_cleared: bool = False  # removed again after the flight (the vehicle keeps no fence of ours)
    ulog: str | None = None
    ulog_bytes: int | None = None
    notes: list[str] = field(default_factory=list)


class Px4Operator:
    """One MAVSDK ground-station instance connected to one PX4. Blocking calls; ``close()`` (or ``with``) ends it.

    ``log``: where MAVSDK's own log lines go (default: dropped below warnings; they would interleave with the
    flight's output)."""

    def __init__(self, url: str, timeout: float = 10.0, log: Callable[[str], None] | None = None):
        mavsdk = import_extra("mavsdk", "fly --operator (PX4's geofence, parameters and logs through MAVSDK)")
        try:
            from mavsdk import ComponentType, Configuration, Mavsdk
        except ImportError as exc:  # installed but broken
            raise OperatorError(f"the MAVSDK package is broken ({exc}): {install_hint('mavsdk')}") from None
        self.report = OperatorReport(url)
        self._log = log
        mavsdk.log_subscribe(self._on_log)
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        t0 = time.monotonic()
        result = self._mavsdk.add_any_connection(url)
        if int(result) != 0:  # ConnectionResult.SUCCESS
            self.close()
            raise OperatorError(f"operator link {url}: MAVSDK could not open it ({result!r})")
        self.system = self._mavsdk.first_autopilot(timeout)
        if self.system is None:
            self.close()
            raise OperatorError(f"operator link {url}: no autopilot heartbeat within {timeout:.0f} s "
                                "(PX4 SITL's GCS link is udpin://127.0.0.1:14550)")
        self.report.connected_s = round(time.monotonic() - t0, 3)
        self._plugins: dict[str, Any] = {}
        self.texts: list[str] = []  # PX4's STATUSTEXTs on this link, the last 64 (its reasons for refusals)
        self._plugin("telemetry").subscribe_status_text(self._on_text)

    def _on_text(self, status: Any, _user: Any) -> None:
        self.texts = (self.texts + [str(status.text)])[-64:]

    def _px4_said(self, since: int) -> str:
        """PX4's STATUSTEXTs since index ``since`` (waiting a moment for one that trails its ACK)."""
        deadline = time.monotonic() + 0.3
        while len(self.texts) <= since and time.monotonic() < deadline:
            time.sleep(0.01)
        said = self.texts[since:]
        return f"; PX4 said: {' | '.join(said)}" if said else ""

    def _on_log(self, level: Any, message: str, file: Any, line: int) -> bool:
        if self._log is not None and int(level) >= 2:  # warnings and errors
            self._log(f"MAVSDK: {message}")
        return True  # handled: MAVSDK prints nothing itself

    def _plugin(self, name: str) -> Any:
        if name not in self._plugins:
            if name == "geofence":
                from mavsdk.plugins.geofence import Geofence as cls
            elif name == "param":
                from mavsdk.plugins.param import Param as cls
            elif name == "action":
                from mavsdk.plugins.action import Action as cls
            elif name == "telemetry":
                from mavsdk.plugins.telemetry import Telemetry as cls
            else:
                from mavsdk.plugins.log_files import LogFiles as cls
            self._plugins[name] = cls(self.system)
        return self._plugins[name]

    # ------------------------------------------------------------------ geofence
    def install_fence(self, fence: FenceSpec) -> None:
        """Upload ``fence``, set its parameters, download both again and compare. Raises ``OperatorError`` naming
        PX4's answer if anything is refused or reads back different; nothing else is changed on PX4."""
        from mavsdk.plugins.geofence import FenceType, GeofenceData, Point, Polygon

        geo = self._plugin("geofence")
        polygon = Polygon([Point(lat, lon) for lat, lon in fence.vertices], FenceType.INCLUSION)
        since = len(self.texts)
        try:
            geo.upload_geofence(GeofenceData([polygon], []))
        except Exception as exc:  # GeofenceError carries MAVSDK's result (PX4's MISSION_ACK: DENIED, ...)
            raise OperatorError(f"PX4 refused the geofence upload: {_result_of(exc)}{self._px4_said(since)}") \
                from None
        try:
            back = geo.download_geofence()
        except Exception as exc:
            raise OperatorError(f"the geofence could not be read back from PX4: {_result_of(exc)}") from None
        got = [(p.latitude_deg, p.longitude_deg) for poly in back.polygons for p in poly.points]
        if len(back.polygons) != 1 or len(got) != len(fence.vertices) or back.circles or any(
                abs(a - b) > 1.5 * LATLON_STEP for v, w in zip(got, fence.vertices, strict=True)
                for a, b in zip(v, w, strict=True)):
            raise OperatorError(f"PX4's geofence reads back different from what was uploaded: sent "
                                f"{list(fence.vertices)}, read {got} ({len(back.circles)} circles)")
        self.report.fence_vertices = [list(v) for v in got]
        for name, value in fence.params().items():
            self.report.fence_params[name] = self.set_param(name, value)
        self.report.fence_verified = True

    def clear_fence(self) -> None:
        """Remove the geofence this flight uploaded (PX4 keeps it across reboots otherwise)."""
        try:
            self._plugin("geofence").clear_geofence()
        except Exception as exc:
            raise OperatorError(f"PX4's geofence could not be cleared: {_result_of(exc)}") from None
        self.report.fence_cleared = True

    def set_param(self, name: str, value: float | int) -> float:
        """Set one PX4 parameter (int or float, as PX4 declares it) and read it back; the value PX4 holds."""
        param = self._plugin("param")
        is_int = isinstance(value, int) and not isinstance(value, bool)
        try:
            if is_int:
                param.set_param_int(name, int(value))
                back = param.get_param_int(name)
            else:
                param.set_param_float(name, float(value))
                back = param.get_param_float(name)
        except Exception as exc:
            raise OperatorError(f"PX4 parameter {name} = {value}: {_result_of(exc)}") from None
        if (back != value) if is_int else abs(back - value) > 1e-4 * max(1.0, abs(value)):
            raise OperatorError(f"PX4 parameter {name}: set {value}, reads back {back}")
        return back

    # ------------------------------------------------------------------ vehicle commands
    def kill(self) -> None:
        """Motors off at once (the vehicle falls): the operator's last resort."""
        self._plugin("action").kill()

    def land(self) -> None:
        self._plugin("action").land()

    # ------------------------------------------------------------------ logs
    def download_latest_ulog(self, path: str | Path, timeout: float = 120.0) -> Path:
        """The newest entry of PX4's log list (the flight just flown) downloaded to ``path``."""
        from mavsdk.plugins.log_files import LogFilesResult

        logs = self._plugin("log_files")
        try:
            entries = logs.get_entries()
        except Exception as exc:
            raise OperatorError(f"PX4's log list could not be read: {_result_of(exc)}") from None
        if not entries:
            raise OperatorError("PX4 reports no log files (is SDLOG_MODE logging from boot or arming?)")
        entry = max(entries, key=lambda e: e.id)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        done, outcome = threading.Event(), {}

        def on_progress(result: Any, progress: Any, _user: Any) -> None:
            if result != LogFilesResult.NEXT:
                outcome["result"] = result
                done.set()

        logs.download_log_file_async(entry, str(tmp), on_progress)
        if not done.wait(timeout):
            logs.cancel_download_log_file()
            tmp.unlink(missing_ok=True)
            raise OperatorError(f"ULog download of log {entry.id} ({entry.size_bytes} bytes) timed out after "
                                f"{timeout:.0f} s")
        if outcome["result"] != LogFilesResult.SUCCESS or not tmp.exists():
            tmp.unlink(missing_ok=True)
            raise OperatorError(f"ULog download of log {entry.id} failed: {outcome['result'].name}")
        tmp.replace(path)  # atomic: a partial download never has the real name
        self.report.ulog, self.report.ulog_bytes = str(path), path.stat().st_size
        return path

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        m, self._mavsdk = getattr(self, "_mavsdk", None), None
        self._plugins = {}
        if m is not None:
            m.destroy()

    def __enter__(self) -> Px4Operator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _result_of(exc: Exception) -> str:
    """MAVSDK's result name (e.g. ``TIMEOUT``, ``ERROR``) from one of its plugin exceptions, else the text."""
    result = getattr(exc, "_result", None) or getattr(exc, "result", None)
    return getattr(result, "name", None) or str(exc)
