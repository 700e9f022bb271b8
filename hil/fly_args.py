"""What ``quadrace fly`` is asked to do (``FlyArgs``), its one definition: each field carries its option's flag,
help and type (``quadrace.command_support.option_field``), the ``fly`` command builds its click options from the
fields, and ``validate`` refuses what would disable a check. The defaults a flight shares with ``FlightConfig``
(link, state source, laps, out, fence) are read from it. Light to import: the CLI reads it at start-up."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hil.flight_config import HIL_TARGETS, FlightConfig
from quadrace import ConfigError
from quadrace.command_support import OutFile, OutFolder, option_field

FORCED_ENDINGS = ("tilt", "fence", "abort", "link")


@dataclass
class FlyArgs:
    # the option order of `quadrace fly --help` (its --controller / --reference / --mpc-* and --restore are the
    # command's own, quadrace_cli.flight)
    hil: str = option_field(help="px4-sitl: our MuJoCo world is PX4's lockstep simulator (TCP 4560); px4-sih: "
                            "PX4's built-in SIH dynamics, gates flown virtually; real: a vehicle over --connect with "
                            "--mocap", choices=HIL_TARGETS)
    policy: str = option_field("builtin:gates", "export file from `quadrace export`, a shipped policy's name "
                               "(assets/policies/), or builtin:gates / builtin:hover")
    track: str = option_field("circle")
    drone: str = option_field("4s")
    connect: str = option_field(FlightConfig.connect, "offboard MAVLink link: udpin://host:port, "
                                "serial:///dev/ttyACM0:921600, tcp://host:port (loopback by default; a vehicle on "
                                "the network needs udpin://0.0.0.0:14540 explicitly)")
    mocap: str | None = option_field(None, "real only: BACKEND://HOST (vicon, optitrack, qualisys, vrpn, ...)")
    state_source: str = option_field(FlightConfig.state_source, "policy state: PX4's estimate (ODOMETRY) or mocap "
                                     "(emulated in px4-sitl: the world's pose)", flag="--state",
                                     choices=("px4", "mocap"))
    px4_build: str | None = option_field(None, "start PX4 SITL from this build folder (holds bin/px4, etc/)")
    sitl_ekf2: str = option_field("gps", "px4-sitl: what PX4's EKF2 fuses for --state px4: gps (the simulated GPS, "
                                  "baro and magnetometer: an outdoor vehicle) or mocap (the emulated mocap as vision, "
                                  "GPS off: the mocap-lab setup of --hil real --mocap)", choices=("gps", "mocap"))
    model: str = option_field("realistic", "px4-sitl aero model: nominal|realistic")
    laps: int | None = option_field(FlightConfig.laps, "laps to fly (default: the track's); hover: hold for N x the "
                                    "track's time_limit")
    max_tilt_deg: float | None = option_field(None, "race tilt limit (deg) above which the flight brakes and lands; "
                                              "default: the policy's envelope (its card) + 25 deg, 80 for built-in "
                                              "controllers", flag="--max-tilt")  # None: hil.flight_envelope
    max_speed: float | None = option_field(None, "race speed limit (m/s); default: the policy's envelope x 1.25 + "
                                           "2 m/s")
    force_ending: str | None = option_field(None, "SITL test of an ending: tilt|fence|abort|link forced at this race "
                                            "time (s)", metavar="KIND@SECONDS")  # hil.runtime Flight._force
    other_track: bool = option_field(False, "fly a policy on a track other than the one it was trained for")
    dry_run: bool = option_field(FlightConfig.dry_run, "everything but arming")
    keep_logs: bool = option_field(False, "keep PX4's work folder (default: its log and ULog go to --out)")
    video: str | None = option_field(None, "after landing, render the flight log to this .mp4/.gif (MUJOCO_GL=egl)",
                                     type=OutFile("flight.mp4"))
    operator: str | None = option_field(FlightConfig.operator, "second MAVLink link to PX4 for MAVSDK: PX4's own "
                                        "geofence is uploaded and read back before arming, the ULog downloaded after "
                                        "landing (SITL: udpin://127.0.0.1:14550); needed on real")  # hil.px4_operator
    no_px4_fence: bool = option_field(False, "real: fly without PX4's own geofence (no --operator link)")
    fence_speed: float = option_field(FlightConfig.fence_speed, "m/s: PX4's geofence = our envelope + the stopping "
                                      "distance from this speed + 1 m")
    yes: bool = option_field(False, "skip the interactive pre-flight confirmation")  # `fly` sets it but on real
    out: str = option_field(FlightConfig.out, "folder for flight.npz/.csv/.png, result.json", type=OutFolder())
    # set by code, not options
    realtime_factor: float = option_field(1.0, "PX4 SITL's and the bridge's speed factor", command_line=False)
    seed: int = option_field(0, "the SITL bridge's sensor-noise seed", command_line=False)
    tracking: Any = option_field(None, "--controller mpc|l1mpc: acmpc.baselines.tracking_mpc.TrackingSettings "
                                 "(None: defaults), from the command's --mpc-* options", command_line=False)

    def validate(self) -> None:
        """Refuse flight arguments that would silently disable a check or never end (ConfigError -> exit 2)."""
        tilt = self.max_tilt_deg
        if tilt is not None and not (math.isfinite(tilt) and 0.0 < tilt <= 180.0):
            raise ConfigError(f"--max-tilt must be a number in (0, 180] degrees, got {self.max_tilt_deg}")
        if self.max_speed is not None and not (math.isfinite(self.max_speed) and 0.0 < self.max_speed <= 100.0):
            raise ConfigError(f"--max-speed must be a number in (0, 100] m/s, got {self.max_speed}")
        if self.force_ending is not None:
            parse_force_ending(self.force_ending)
            if self.hil == "real":
                raise ConfigError("--force-ending is a test of SITL's endings; refused on a real vehicle")
        if self.laps is not None and not (1 <= self.laps <= 1000):
            raise ConfigError(f"--laps must be an integer in [1, 1000], got {self.laps}")
        if not (math.isfinite(self.realtime_factor) and self.realtime_factor > 0):
            raise ConfigError(f"realtime factor must be a positive number, got {self.realtime_factor}")
        if self.hil not in HIL_TARGETS:
            raise ConfigError(f"unknown --hil target {self.hil!r} (choose {', '.join(HIL_TARGETS)})")
        if self.state_source not in ("px4", "mocap"):
            raise ConfigError(f"--state must be px4 or mocap, got {self.state_source!r}")
        if self.sitl_ekf2 != "gps" and not (self.hil == "px4-sitl" and self.px4_build):
            raise ConfigError(f"--sitl-ekf2 {self.sitl_ekf2} sets the EKF2 of a PX4 SITL that fly starts "
                              "(--hil px4-sitl --px4-build DIR); a real vehicle keeps its owner's EKF2 setup")
        if self.hil == "real" and self.operator is None and not self.no_px4_fence:
            raise ConfigError("a real flight installs PX4's own geofence through --operator URL (a second MAVLink "
                              "link to PX4, e.g. a mavlink-router endpoint); --no-px4-fence flies without it")
        if self.operator is not None and self.no_px4_fence:
            raise ConfigError("--operator and --no-px4-fence contradict each other")
        if not (math.isfinite(self.fence_speed) and 0.0 <= self.fence_speed <= 60.0):
            raise ConfigError(f"--fence-speed must be in [0, 60] m/s, got {self.fence_speed}")
        if self.video is not None and not self.video.lower().endswith((".mp4", ".gif")):
            raise ConfigError(f"--video must name a .mp4 or .gif file, got {self.video!r}")


def parse_force_ending(text: str) -> tuple[str, float]:
    """``KIND@SECONDS`` (race time) -> (kind, seconds); ConfigError naming the value otherwise."""
    kind, _, at = text.partition("@")
    try:
        t = float(at)
    except ValueError:
        t = float("nan")
    if kind not in FORCED_ENDINGS or not (math.isfinite(t) and 0.0 <= t <= 600.0):
        raise ConfigError(f"--force-ending must be KIND@SECONDS with KIND one of {', '.join(FORCED_ENDINGS)} and "
                          f"SECONDS in [0, 600], got {text!r}")
    return kind, t
