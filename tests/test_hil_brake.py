"""The end of a race at speed: the brake manoeuvre in the world, its stopping distance, the geofence decision."""

import numpy as np
import pytest

from hil.controllers import BrakeController
from hil.runtime import Flight, FlightConfig, PolicyRunner
from hil.safety import Trigger
from hil.state import VehicleState
from quadrace.drone import load_drone
from quadrace.rotations import quat_from_axis_angle, quat_to_matrix
from quadrace.sim import Simulator
from quadrace.track import load_track

DRONE = load_drone("4s")
TRACK = load_track("circle")


def _brake_in_world(v0: float, model: str, tilt_deg: float = 60.0, z0: float = 1.6):
    """Start at racing attitude (pitched forward ``tilt_deg``, flying +x at ``v0``), brake until < 0.5 m/s."""
    sim = Simulator(DRONE, load_track("hover"), 1, model)  # no gate frames to run into
    q = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), np.radians(tilt_deg))
    sim.set_state(np.array([0]), np.array([[-30.0, 0.0, z0]]), q[None], v=np.array([[v0, 0.0, 0.0]]))
    brake = BrakeController(DRONE)
    z_min, floor_ok = z0, True
    for _ in range(int(8.0 / sim.control_dt)):
        s = VehicleState(t=0.0, p=sim.qpos[0, :3].copy(), q=sim.qpos[0, 3:7].copy(), v=sim.qvel[0, :3].copy(),
                         omega=sim.qvel[0, 3:6].copy())
        if np.linalg.norm(s.v) < 0.5:
            break
        action = brake.act(s, z0)
        cos_tilt = quat_to_matrix(s.q)[2, 2]
        if cos_tilt > 0.25 and s.p[2] <= z0:  # at or below the hold height: thrust holds altitude at this tilt
            floor_ok &= action[0] * cos_tilt >= min(DRONE.gravity - brake.kd * s.v[2],
                                                     DRONE.accel_max * cos_tilt) - 1e-9
        sim.step(action[None])
        z_min = min(z_min, float(sim.qpos[0, 2]))
    return float(s.p[0] + 30.0), float(np.linalg.norm(s.v)), z_min, floor_ok, brake


@pytest.mark.parametrize("model", ["nominal", "realistic"])
@pytest.mark.parametrize("v0", [5.0, 12.0, 20.0, 25.0])  # up to above the fastest circle lap's top speed
def test_brake_stops_within_the_computed_distance_without_losing_height(v0, model):
    dist, v_end, z_min, floor_ok, brake = _brake_in_world(v0, model)
    assert v_end < 0.5
    assert dist <= float(brake.stopping_distance(v0))
    assert z_min > 1.6 - 0.6  # before the thrust floor: 1.5 m lost from 20 m/s (ground contact at 25 m/s)
    assert floor_ok


# [p, q wxyz, v, omega] where our brake took over from a SplitS policy on PX4 SITL at 2 s into the race (operator
# abort, tilt and fence endings): banked 83 deg, 8 m/s, 1.7-1.8 m up
SPLITS_BRAKE_STARTS = {
    "abort": [11.5, 5.412, 1.793, 0.678, 0.657, -0.085, -0.319, 5.317, -6.204, 1.083, 1.178, -0.978, 1.1],
    "tilt": [11.492, 5.467, 1.742, 0.685, 0.649, -0.083, -0.321, 5.816, -5.921, 1.157, 1.223, -0.994, 1.152],
    "fence": [11.383, 5.541, 1.725, 0.688, 0.646, -0.065, -0.325, 5.929, -5.466, 1.087, 0.741, -0.616, 1.188]}


@pytest.mark.parametrize("start", sorted(SPLITS_BRAKE_STARTS))
def test_brake_from_a_steep_bank_turns_round_with_thrust_and_keeps_its_height(start):
    """Banked beyond 75 deg the height-hold floor is off; the collective still stays >= 0.5 g (a PX4 without
    airmode has no torque at zero thrust: there the brake at c = 0 rolled on to 140 deg and hit the ground)."""
    x = np.array(SPLITS_BRAKE_STARTS[start])
    x[3:7] /= np.linalg.norm(x[3:7])
    sim = Simulator(DRONE, load_track("hover"), 1, "realistic")
    sim.set_state(np.array([0]), x[None, :3], x[None, 3:7], v=x[None, 7:10], omega=x[None, 10:13])
    brake, z_min, c_min, tilt_max = BrakeController(DRONE), float(x[2]), np.inf, 0.0
    for _ in range(int(6.0 / sim.control_dt)):
        s = VehicleState(t=0.0, p=sim.qpos[0, :3].copy(), q=sim.qpos[0, 3:7].copy(), v=sim.qvel[0, :3].copy(),
                         omega=sim.qvel[0, 3:6].copy())
        if np.linalg.norm(s.v) < 0.5:
            break
        action = brake.act(s, float(x[2]))
        c_min = min(c_min, float(action[0]))
        tilt_max = max(tilt_max, float(np.degrees(np.arccos(np.clip(quat_to_matrix(s.q)[2, 2], -1, 1)))))
        sim.step(action[None])
        z_min = min(z_min, float(sim.qpos[0, 2]))
    assert np.linalg.norm(s.v) < 0.5 and z_min > x[2] - 0.3
    assert c_min >= 0.5 * DRONE.gravity - 1e-9 and tilt_max < 90.0


def test_stopping_distance_is_monotone_and_known_values():
    b = BrakeController(DRONE)
    d = b.stopping_distance(np.array([0.0, 5.0, 10.0, 20.0]))
    assert d[0] == 0.0 and np.all(np.diff(d) > 0)
    assert b.decel == pytest.approx(0.8 * 9.81 * np.sqrt(3.0), rel=1e-3)
    v1 = b.decel / 2
    assert d[3] == pytest.approx(1.15 * (20 * 0.3 + (400 - v1 ** 2) / (2 * b.decel) + v1 / 2), rel=1e-9)


def _flight():
    return Flight(FlightConfig(hil="px4-sitl"), DRONE, TRACK, PolicyRunner("builtin:gates", DRONE, TRACK),
                  echo=lambda _: None)


def test_geofence_breach_at_speed_brakes_and_widens_the_fence():
    f = _flight()
    hi_x = f.safety.env.box_max[0]
    s = VehicleState(t=0.0, p=np.array([hi_x + 0.1, 0.0, 2.0]), q=np.array([1.0, 0, 0, 0]),
                     v=np.array([20.0, 0.0, 0.0]))
    trig = f.safety.check(0.0, s, True, 0.0, 0.02, 0.0)
    assert trig is not None and trig.cause == "geofence"
    assert f._recover(trig, s, 0.0) is s  # our state is fresh: quadrace brakes on it
    f._begin_brake(trig, s)
    assert f.safety.env.box_max[0] == pytest.approx(hi_x + float(f.brake.stopping_distance(20.0)))
    assert f.safety.check(0.0, s, True, 0.0, 0.02, 0.0) is None  # braking room: no second trigger
    assert f.safety.env.max_tilt_deg == 180.0 and f.safety.env.max_speed is None
    assert f.result.trigger.startswith("geofence") and "brake" in f.result.trigger


def test_tilt_trigger_brakes_too_but_link_loss_and_px4_takeover_go_to_px4():
    from hil.safety import DISARM, LAND, PX4

    f = _flight()
    fast = VehicleState(t=0.0, p=np.zeros(3), q=np.array([1.0, 0, 0, 0]), v=np.array([20.0, 0.0, 0.0]))
    assert f._recover(Trigger("tilt", "too far", LAND), fast, 0.0) is fast
    assert f._recover(Trigger("link_lost", "PX4 silent", LAND), fast, 0.0) is None
    assert f._recover(Trigger("px4_mode", "PX4 left OFFBOARD", PX4), fast, 0.0) is None
    assert f._recover(Trigger("operator", "kill", DISARM), fast, 0.0) is None


def test_stale_own_state_falls_back_to_px4s_estimate_or_to_px4():
    f = _flight()
    stale = VehicleState(t=-10.0, p=np.zeros(3), q=np.array([1.0, 0, 0, 0]), v=np.array([20.0, 0.0, 0.0]))
    # not connected, so no estimate from PX4 either: quadrace cannot stop the vehicle itself
    assert f._recover(Trigger("stale_state", "mocap silent", "land"), stale, 0.0) is None


def test_flight_summary_reports_the_race_phase_command_smoothness():
    from hil.runtime import PHASE_RACE

    f = _flight()
    s = VehicleState(t=0.0, p=np.zeros(3), q=np.array([1.0, 0, 0, 0]), v=np.zeros(3))
    for k in range(100):  # 2 s at 50 Hz: wx jitters at 10 Hz with amplitude 1 rad/s
        f.log.add(k * 0.02, PHASE_RACE, s, np.array([9.81, np.sin(2 * np.pi * 10 * k * 0.02), 0.0, 0.0]), 0.2, 0)
    f._policy_summary()
    assert f.result.smoothness["rate_hf_rms"] == pytest.approx(1.0 / np.sqrt(6.0), rel=1e-3)
