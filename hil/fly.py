"""``quadrace fly``: wire a target (px4-sitl | px4-sih | real) to the flight loop and return the result."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hil.flight_log import render_flight_video
from hil.mavlink_io import LinkError, MavLink
from hil.offboard import OffboardError
from hil.px4_bridge import BridgeConfig, Px4Bridge, SimWorld
from hil.px4_process import Px4Process
from hil.runtime import HIL_TARGETS, Flight, FlightConfig, FlightResult, PolicyRunner, save_result
from hil.safety import DISARM, Envelope, Trigger
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.rotations import quat_from_yaw
from quadrace.track import load_track


@dataclass
class FlyArgs:
    hil: str
    policy: str = "builtin:gates"
    track: str = "circle"
    drone: str = "4s"
    connect: str = "udpin://127.0.0.1:14540"  # loopback: SITL, or mavlink-router on the companion
    mocap: str | None = None
    px4_build: str | None = None  # start PX4 SITL from this build folder (else: user starts it)
    state_source: str = "px4"
    model: str = "realistic"
    dry_run: bool = False
    laps: int | None = None
    out: str = "flight"
    yes: bool = False  # skip the interactive checklist confirmation (SITL default)
    realtime_factor: float = 1.0
    seed: int = 0
    max_tilt_deg: float = 80.0  # safety envelope tilt limit (racing policies launch at ~88 deg: docs/hil.md)
    keep_logs: bool = False  # keep PX4's temp work folder (else its console log and ULog are copied to out/)
    video: str | None = None  # render the flight log to this .mp4 / .gif after landing
    operator: str | None = None  # MAVSDK link to PX4 for its own geofence and the ULog (hil.px4_operator)
    no_px4_fence: bool = False  # real: fly without PX4's own geofence (must be asked for explicitly)
    fence_speed: float = 25.0  # m/s: PX4's fence leaves room to stop from this speed
    tracking: Any = None  # --controller mpc|l1mpc: acmpc.baselines.tracking_mpc.TrackingSettings (None: defaults)

    def validate(self) -> None:
        """Refuse flight arguments that would silently disable a check or never end (ConfigError -> exit 2)."""
        if not (math.isfinite(self.max_tilt_deg) and 0.0 < self.max_tilt_deg <= 180.0):
            raise ConfigError(f"--max-tilt must be a number in (0, 180] degrees, got {self.max_tilt_deg}")
        if self.laps is not None and not (1 <= self.laps <= 1000):
            raise ConfigError(f"--laps must be an integer in [1, 1000], got {self.laps}")
        if not (math.isfinite(self.realtime_factor) and self.realtime_factor > 0):
            raise ConfigError(f"realtime factor must be a positive number, got {self.realtime_factor}")
        if self.hil not in HIL_TARGETS:
            raise ConfigError(f"unknown --hil target {self.hil!r} (choose {', '.join(HIL_TARGETS)})")
        if self.state_source not in ("px4", "mocap"):
            raise ConfigError(f"--state must be px4 or mocap, got {self.state_source!r}")
        if self.hil == "real" and self.operator is None and not self.no_px4_fence:
            raise ConfigError("a real flight installs PX4's own geofence through --operator URL (a second MAVLink "
                              "link to PX4, e.g. a mavlink-router endpoint); --no-px4-fence flies without it")
        if self.operator is not None and self.no_px4_fence:
            raise ConfigError("--operator and --no-px4-fence contradict each other")
        if not (math.isfinite(self.fence_speed) and 0.0 <= self.fence_speed <= 60.0):
            raise ConfigError(f"--fence-speed must be in [0, 60] m/s, got {self.fence_speed}")
        if self.video is not None and not self.video.lower().endswith((".mp4", ".gif")):
            raise ConfigError(f"--video must name a .mp4 or .gif file, got {self.video!r}")


def fly(args: FlyArgs, echo: Callable[[str], None] = print,
        confirm: Callable[[str], bool] | None = None) -> FlightResult:
    args.validate()
    drone, track = load_drone(args.drone), load_track(args.track)
    policy = PolicyRunner(args.policy, drone, track, tracking=args.tracking)
    task = policy.task
    if policy.exported is not None:  # one core for the policy (as `bench policy` measures): no thread-pool jitter
        import torch

        torch.set_num_threads(1)
    envelope = replace(Envelope.for_track(track.box_min, track.box_max), max_tilt_deg=args.max_tilt_deg)
    cfg = FlightConfig(hil=args.hil, connect=args.connect, dry_run=args.dry_run, laps=args.laps, out=args.out,
                       state_source=args.state_source, envelope=envelope, operator=args.operator,
                       fence_speed=args.fence_speed)
    if args.hil == "real":
        return _fly_real(args, cfg, drone, track, policy, echo, confirm)
    px4 = Px4Process(args.px4_build, args.hil, speed_factor=args.realtime_factor, keep=args.keep_logs) \
        if args.px4_build else None
    bridge = truth = None
    state_fn = on_tick = None
    if args.hil == "px4-sitl":
        from quadrace.sim import Simulator

        sim = Simulator(drone, track, 1, args.model, seed=args.seed) if _takes_seed() else \
            Simulator(drone, track, 1, args.model)
        start = task.start_centre()
        sim.set_state(np.array([0]), np.array([[start[0], start[1], float(drone.collision_half_size[2])]]),
                      quat_from_yaw(track.start_yaw)[None], rotor_speed=np.zeros((1, 4)))
        bridge = Px4Bridge(SimWorld(sim), BridgeConfig(realtime_factor=args.realtime_factor, seed=args.seed))
        truth, gate = [], {"idx": 0}

        def observe(prev: VehicleState, s: VehicleState, motors: np.ndarray) -> None:
            if len(truth) == 0 or s.t - truth[-1][3] >= 0.02:
                truth.append(np.array([*s.p, s.t]))
            if bool(task.advance(np.array([gate["idx"]]), prev.p[None], s.p[None])[0]):
                gate["idx"] += 1

        bridge.add_observer(observe)
        bridge.start_thread()
        echo(f"world listening on tcp 4560 for PX4 ({track.name}, {args.model} aero)")

        def on_tick_sitl() -> Trigger | None:
            if bridge.error is not None:
                return Trigger("simulator", f"PX4 lockstep link failed: {bridge.error}", DISARM)
            if bridge.stats.crash:
                return Trigger("crash", f"{'gate' if bridge.stats.crash == 2 else 'ground'} contact at "
                                        f"t = {bridge.stats.crash_time:.2f} s", DISARM)
            return None

        on_tick = on_tick_sitl
        if args.state_source == "mocap":  # emulated mocap: the world's pose (also sent to EKF2 by the bridge)
            def state_fn() -> VehicleState:
                s = bridge.latest
                return VehicleState(t=bridge.latest_wall, p=s.p, q=s.q, v=s.v, omega=s.omega)
    if px4 is not None:
        px4.start()
        echo(f"PX4 SITL started ({px4.target}), log {px4.log_path}")
    link = MavLink(args.connect)
    try:
        flight = Flight(cfg, drone, track, policy, state_fn=state_fn, on_tick=on_tick,
                        thrust_drone=None, echo=echo)
        if bridge is not None:  # PX4's local origin is its first GPS fix; place it in our world through home
            flight.origin_from_lla = lambda lat, lon, alt: bridge.sensors.local(lat, lon, alt)
            flight.lla_from_world = bridge.sensors.geodetic
        else:  # SIH: the virtual track is laid out so that PX4's boot point is the track's start (x, y)
            start = task.start_centre()
            flight.origin_offset = np.array([start[0], start[1], 0.0])
        if args.hil == "px4-sih":
            flight.thrust_drone = _sih_airframe(flight, link, drone, echo)
        result = flight.run(link)
        if bridge is not None:
            result.gates_passed = gate["idx"]
            result.crashed = bool(bridge.stats.crash)
            result.bridge = bridge.stats.summary() | {"rtf": _rtf(bridge)}
        else:
            result.gates_passed = policy.gate_idx
        if px4 is not None:  # the flight is over: stop PX4 so that its ULog is complete, then keep or copy it
            px4.stop(remove=False)
            result.files |= {"ulog": str(px4.ulog()), "px4_log": str(px4.log_path)} if args.keep_logs else \
                px4.save_logs(args.out)
        result = save_result(result, flight.log, args.out, track, truth)
        if args.video:
            render_flight_video(result, args.video, args.track, args.drone)
        return result
    finally:
        link.close()
        if bridge is not None:
            bridge.stop()
        if px4 is not None:
            px4.stop()


def _takes_seed() -> bool:
    import inspect

    from quadrace.sim import Simulator

    return "seed" in inspect.signature(Simulator.__init__).parameters


def _rtf(bridge: Px4Bridge) -> float:
    """Real-time factor of the lockstep run: simulated seconds per wall second."""
    wall = time.monotonic() - bridge.wall_start if bridge.wall_start else 0.0
    return bridge.stats.steps * bridge.dt / wall if wall > 0 else 0.0


def _sih_airframe(flight: Flight, link: MavLink, drone, echo):
    """SIH flies PX4's own airframe (SIH_MASS, SIH_T_MAX): map c to thrust with those numbers."""
    from hil.offboard import Offboard

    off = Offboard(link)
    off.connect(flight.cfg.connect_timeout)
    vals = {}
    for name in ("SIH_MASS", "SIH_T_MAX"):
        try:
            vals[name] = float(off.read_param(name, 3.0)[0])
        except OffboardError:
            raise LinkError(f"PX4 SIH did not report {name}") from None
        if not (math.isfinite(vals[name]) and vals[name] > 0):
            raise LinkError(f"PX4 SIH reported {name} = {vals[name]}: not a positive number")
    echo(f"SIH airframe: mass {vals['SIH_MASS']:.3f} kg, T_max {vals['SIH_T_MAX']:.2f} N per rotor")
    return drone.replace(mass=vals["SIH_MASS"], thrust_max=vals["SIH_T_MAX"])


def _fly_real(args: FlyArgs, cfg: FlightConfig, drone, track, policy, echo, confirm) -> FlightResult:
    from hil import px4_msgs
    from hil.mocap import MocapClient, MocapConfig

    mocap = None
    if args.mocap:
        mocap = MocapClient(MocapConfig(url=args.mocap))
    elif args.state_source == "mocap":
        raise ConfigError("--state mocap on a real vehicle needs --mocap BACKEND://HOST")
    link = MavLink(args.connect)
    flight = Flight(cfg, drone, track, policy, echo=echo,
                    confirm=confirm or (lambda text: _ask(text, echo, args.yes)))
    if mocap is not None:
        last_fwd = [0.0]

        def mocap_state() -> VehicleState | None:
            mocap.poll()
            now = time.monotonic()
            est = flight.off.tel.estimate if flight.off else None
            s = mocap.filter.estimate(now, omega=None if est is None else est.omega)  # gyro rates from PX4
            if s is not None and now - last_fwd[0] >= 0.02:  # forward to EKF2 at 50 Hz
                flight.off.link.send(px4_msgs.odometry(int(s.t * 1e6), s))
                last_fwd[0] = now
            return s

        flight.state_fn = mocap_state if args.state_source == "mocap" else None
    try:
        result = flight.run(link)
        result.gates_passed = policy.gate_idx
        return save_result(result, flight.log, args.out, track)
    finally:
        link.close()


def _ask(text: str, echo: Callable[[str], None], yes: bool) -> bool:
    echo(text)
    if yes:
        return True
    import click

    return click.confirm("All items checked?", default=False)
