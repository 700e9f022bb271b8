"""``quadrace fly``: wire a target (px4-sitl | px4-sih | real) to the flight loop and return the result. What it is
asked (``FlyArgs``: its options) lives in ``hil.fly_args``."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.flight_log import render_flight_video
from hil.fly_args import FlyArgs, parse_force_ending
from hil.frames import tilt_angle
from hil.mavlink_io import LinkError, MavLink
from hil.offboard import Offboard, OffboardError
from hil.px4_bridge import BridgeConfig, LockstepClock, Px4Bridge, SimWorld
from hil.px4_params import SITL_EKF2_AIDING
from hil.px4_process import Px4Process
from hil.runtime import Flight, FlightConfig, FlightResult, PolicyRunner, save_result
from hil.safety import DISARM, Envelope, Trigger
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.rotations import quat_from_yaw
from quadrace.track import load_track


def fly(args: FlyArgs, echo: Callable[[str], None] = print,
        confirm: Callable[[str], bool] | None = None) -> FlightResult:
    args.validate()
    drone, track = load_drone(args.drone), load_track(args.track)
    policy = PolicyRunner(args.policy, drone, track, tracking=args.tracking)
    task = policy.task
    if policy.exported is not None:  # one core for the policy (as `bench policy` measures): no thread-pool jitter
        import torch

        torch.set_num_threads(1)
    check_policy_track(policy, track, args.other_track)
    limits = race_limits(args, policy, echo)
    echo(f"race limits: {limits.describe()}")
    envelope = replace(Envelope.for_track(track.box_min, track.box_max, rate_limits=drone.rate_limits),
                       max_tilt_deg=limits.max_tilt_deg,
                       max_speed=limits.max_speed)
    Path(args.out).mkdir(parents=True, exist_ok=True)  # before anything flies: the log streams into it
    cfg = FlightConfig(hil=args.hil, connect=args.connect, dry_run=args.dry_run, laps=args.laps, out=args.out,
                       state_source=args.state_source, envelope=envelope, operator=args.operator,
                       fence_speed=args.fence_speed,
                       restore_params=not (args.hil == "px4-sitl" and args.px4_build),  # that PX4 dies with us
                       force_ending=parse_force_ending(args.force_ending) if args.force_ending else None)
    if args.hil == "real":
        return _fly_real(args, cfg, drone, track, policy, echo, confirm)
    # PX4's work folder lives in --out: a killed `fly` leaves its ULog there, and no later flight deletes it
    px4 = Px4Process(args.px4_build, args.hil, speed_factor=args.realtime_factor, keep=args.keep_logs,
                     parent=args.out, boot_params=SITL_EKF2_AIDING[args.sitl_ekf2]) if args.px4_build else None
    bridge = truth = None
    state_fn = on_tick = None
    if args.hil == "px4-sitl":
        from quadrace.sim import Simulator

        sim = Simulator(drone, track, 1, args.model)
        start = task.start_centre()
        sim.set_state(np.array([0]), np.array([[start[0], start[1], float(drone.collision_half_size[2])]]),
                      quat_from_yaw(track.start_yaw)[None], rotor_speed=np.zeros((1, 4)))
        bridge = Px4Bridge(SimWorld(sim), BridgeConfig(realtime_factor=args.realtime_factor, seed=args.seed))
        clock = LockstepClock(bridge)
        truth, gate = [], {"idx": 0, "clearance": [], "max_tilt": 0.0}

        def observe(prev: VehicleState, s: VehicleState, motors: np.ndarray) -> None:
            if len(truth) == 0 or s.t - truth[-1][3] >= 0.02:
                truth.append(np.array([*s.p, s.t]))
            gate["max_tilt"] = max(gate["max_tilt"], float(np.degrees(tilt_angle(s.q))))
            if bool(task.advance(np.array([gate["idx"]]), prev.p[None], s.p[None])[0]):
                if track.num_gates:  # how close to the frame the true path passed (m, to the opening's edge)
                    c = track.crossing_clearance(np.array([gate["idx"]]), prev.p[None], s.p[None])[0]
                    gate["clearance"].append(round(float(c), 3))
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
                s, t = bridge.latest, clock.sim_now()
                return VehicleState(t=clock() if t is None else t, p=s.p, q=s.q, v=s.v, omega=s.omega)
    if px4 is not None:
        px4.start()
        echo(f"PX4 SITL started ({px4.target}), log {px4.log_path}")
    link = MavLink(args.connect)
    try:
        flight = Flight(cfg, drone, track, policy, state_fn=state_fn, on_tick=on_tick,
                        thrust_drone=None, echo=echo)
        flight.result.limits = limits.describe()
        if bridge is not None:  # PX4's local origin is its first GPS fix; place it in our world through home
            flight.origin_from_lla = lambda lat, lon, alt: bridge.sensors.local(lat, lon, alt)
            flight.lla_from_world = bridge.sensors.geodetic
            if args.sitl_ekf2 == "mocap":  # no GPS fix: EKF2's origin is the world's (its estimate is in that frame)
                flight.set_origin_lla = bridge.sensors.geodetic(np.zeros(3))
            flight.sim_clock = lambda: bridge.time_usec * 1e-6  # lockstep: PX4's clock is the world's
            flight.clock = clock  # the loop ticks on the simulation: a loaded machine slows it, not late
            flight.hold_world_at = clock.hold_at
        else:  # SIH: the virtual track is laid out so that PX4's boot point is the track's start (x, y)
            start = task.start_centre()
            flight.origin_offset = np.array([start[0], start[1], 0.0])
        if args.hil == "px4-sih":
            flight.thrust_drone = _sih_airframe(flight, link, drone, echo)
        result = flight.run(Offboard(link, clock=flight.clock))  # PX4 is the target, on the flight's clock
        if bridge is not None:
            result.gates_passed = gate["idx"]
            result.crashed = bool(bridge.stats.crash)
            result.bridge = bridge.stats.summary() | {"rtf": _rtf(bridge)}
            result.max_tilt_deg = round(gate["max_tilt"], 1)
            result.gate_clearance = clearance_summary(gate["clearance"])
        else:
            result.gates_passed = policy.gate_idx
        if px4 is not None:  # the flight is over: stop PX4 so that its ULog is complete, then copy it to --out
            px4.stop(remove=False)
            result.files |= px4.save_logs(args.out)
            if args.keep_logs:
                result.files["px4_workdir"] = str(px4.workdir)
            result.px4_failsafes = px4_failsafes(px4.log_path)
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


def check_policy_track(policy: PolicyRunner, track, allow_other: bool) -> None:
    """A policy flies the track it was trained for (its manifest's): another one of the same kind is refused
    unless asked for (--other-track), since the observation names gates the policy has never seen."""
    if policy.exported is None:
        return
    trained = policy.exported.manifest.get("track", {}).get("name")
    if trained is not None and trained != track.name:
        if not allow_other:
            raise ConfigError(f"{policy.spec}: the policy was trained on track {trained!r}, not {track.name!r} "
                              f"(--track {trained}, or --other-track to fly it anyway)")


def race_limits(args: FlyArgs, policy: PolicyRunner, echo: Callable[[str], None]):
    """The race-phase tilt / speed limits: from the policy's flight envelope (its card, else measured now in our
    world) with a margin; builtin and model-based controllers keep 80 deg and no speed limit; --max-tilt and
    --max-speed override."""
    from hil.flight_envelope import MIN_TRANSFER_CLEARANCE, SafetyLimits, envelope_for_policy, limits_from_envelope

    if policy.exported is not None:
        env, where = envelope_for_policy(policy.spec, echo=echo)
        limits = limits_from_envelope(env, where)
        if env.min_clearance < MIN_TRANSFER_CLEARANCE:  # NaN (no crossing) is not flagged
            echo(f"WARNING: this policy passes gates {env.min_clearance:.2f} m from the frame in our world "
                 f"(< {MIN_TRANSFER_CLEARANCE} m): a state estimate error of that size hits the frame ({where})")
    else:
        limits = SafetyLimits(max_tilt_deg=80.0, max_speed=None, source="default for built-in controllers")
    if args.max_tilt_deg is not None or args.max_speed is not None:
        limits = SafetyLimits(max_tilt_deg=limits.max_tilt_deg if args.max_tilt_deg is None else args.max_tilt_deg,
                              max_speed=limits.max_speed if args.max_speed is None else args.max_speed,
                              source=f"--max-tilt / --max-speed over {limits.source}")
    return limits


def clearance_summary(values: list[float]) -> dict[str, Any]:
    """Gate clearance of a flight's true crossings (m to the opening's edge): min, mean and each."""
    if not values:
        return {}
    return {"min": min(values), "mean": round(float(np.mean(values)), 3), "each": values}


def px4_failsafes(log_path) -> list[str]:
    """PX4's failsafe messages from its console log ("Failsafe: ..." lines), in order, de-duplicated."""
    out: list[str] = []
    try:
        text = Path(log_path).read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        if "ailsafe" in line:
            msg = line.split("]", 1)[-1].strip() if "]" in line else line.strip()
            if msg not in out:
                out.append(msg)
    return out


def _rtf(bridge: Px4Bridge) -> float:
    """Real-time factor of the lockstep run: simulated seconds per wall second."""
    wall = time.monotonic() - bridge.wall_start if bridge.wall_start else 0.0
    return bridge.stats.steps * bridge.dt / wall if wall > 0 else 0.0


def _sih_airframe(flight: Flight, link: MavLink, drone, echo):
    """SIH flies PX4's own airframe (SIH_MASS, SIH_T_MAX): map c to thrust with those numbers."""
    off = Offboard(link)
    off.connect(flight.cfg.connect_timeout)
    vals = {}
    for name in ("SIH_MASS", "SIH_T_MAX"):
        try:
            vals[name] = off.read_param_value(name, 3.0)  # REAL32 parameters: the value PX4 sent
        except OffboardError:
            raise LinkError(f"PX4 SIH did not report {name}") from None
        if not (math.isfinite(vals[name]) and vals[name] > 0):
            raise LinkError(f"PX4 SIH reported {name} = {vals[name]}: not a positive number")
    echo(f"SIH airframe: mass {vals['SIH_MASS']:.3f} kg, T_max {vals['SIH_T_MAX']:.2f} N per rotor")
    return drone.replace(mass=vals["SIH_MASS"], thrust_max=vals["SIH_T_MAX"])


def _fly_real(args: FlyArgs, cfg: FlightConfig, drone, track, policy, echo, confirm) -> FlightResult:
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
            est = flight.target.estimate() if flight.target else None
            s = mocap.filter.estimate(now, omega=None if est is None else est.omega)  # gyro rates from PX4
            if s is not None and now - last_fwd[0] >= 0.02:  # forward to EKF2 at 50 Hz
                flight.target.send_external_state(s)
                last_fwd[0] = now
            return s

        flight.state_fn = mocap_state if args.state_source == "mocap" else None
    try:
        result = flight.run(Offboard(link, clock=flight.clock))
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


def restore_params(args: FlyArgs, echo: Callable[[str], None] = print) -> list[str]:
    """``quadrace fly --restore``: connect, put back the parameters a killed flight journaled for this vehicle
    (hil.param_journal), exit. Returns the names restored."""
    from hil.param_journal import ParamJournal, restore

    link = MavLink(args.connect)
    try:
        off = Offboard(link)
        off.connect(30.0)
        journal = ParamJournal.load(args.hil, off.vehicle_id)
        if journal is None:
            echo(f"nothing to restore for {args.hil} system {off.vehicle_id}")
            return []
        failed = restore(journal, off.set_param, off.read_param_value)
        if failed:
            raise OffboardError(f"could not restore {', '.join(failed)} (kept in {journal.path})")
        echo(f"PX4 parameters put back: {', '.join(sorted(journal.params))}")
        return sorted(journal.params)
    finally:
        link.close()
