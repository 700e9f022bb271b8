"""PX4 lockstep bridge (hil.px4_bridge) + sensor model against a scripted PX4 and the real MuJoCo world."""

import threading

import numpy as np
import pytest

from hil.mavlink_io import LinkError
from hil.px4_bridge import BridgeConfig, Px4Bridge, SimWorld
from hil.sensors import SensorModel, isa_pressure
from hil.state import VehicleState
from hil.testing import ScriptedPx4Simulator
from quadrace.drone import load_drone
from quadrace.rotations import quat_from_yaw
from quadrace.sim import Simulator
from quadrace.track import load_track

DRONE = load_drone("4s")
U_HOVER = DRONE.mass * DRONE.gravity / (4 * DRONE.thrust_max)


def _world(z=0.03, yaw=np.pi / 2, hover=False):
    sim = Simulator(DRONE, load_track("circle"), 1, "nominal")
    rotor = None if hover else np.zeros((1, 4))
    sim.set_state(np.array([0]), np.array([[0.0, 0.0, z]]), quat_from_yaw(yaw)[None], rotor_speed=rotor)
    return SimWorld(sim)


def _fly(world, motors, steps, **cfg_kw):
    cfg = BridgeConfig(port=0, realtime_factor=0.0, connect_timeout=5.0, first_reply_timeout=5.0, **cfg_kw)
    bridge = Px4Bridge(world, cfg)
    bridge.listen()
    peer = ScriptedPx4Simulator(bridge.link.port, motors, ask_ground_truth_us=20000)
    peer.start()
    assert bridge.link.wait_connected(5.0)
    v = world.truth().v
    for _ in range(steps):
        v = bridge.step(v)
    peer.stop_flag.set()
    peer.join(2.0)
    bridge.link.close()
    return bridge, peer


def test_lockstep_is_one_to_one_with_strictly_increasing_time():
    bridge, peer = _fly(_world(), lambda m: (np.zeros(4), False), 200)
    sensors = peer.of_type("HIL_SENSOR")
    t = np.array([m.time_usec for m in sensors])
    assert len(sensors) == 200 and t[0] > 0
    assert np.all(np.diff(t) == 5000)  # 2 physics steps of 2.5 ms per lockstep step
    assert bridge.stats.actuator_msgs == 200 and bridge.stats.missed_replies == 0
    # 10 Hz GPS, 50 Hz mocap ODOMETRY, ground truth at the 20 ms PX4 asked for, 1 Hz heartbeat
    assert len(peer.of_type("HIL_GPS")) == 10
    assert len(peer.of_type("ODOMETRY")) == 50
    assert 45 <= len(peer.of_type("HIL_STATE_QUATERNION")) <= 51
    assert len(peer.of_type("HEARTBEAT")) == 1


def test_accelerometer_of_a_spinning_vehicle_reads_its_thrust_along_body_z():
    """Equal motors (no torque) on a vehicle rolling at 5 rad/s in the drag-free nominal world: the specific force
    is the thrust along body z at every attitude. The step's mean world acceleration resolved in its end attitude
    would read omega x f dt / 2 = 0.2 m/s^2 along body y."""
    sim = Simulator(DRONE, load_track("circle"), 1, "nominal")
    sim.set_state(np.array([0]), np.array([[0.0, 0.0, 20.0]]), quat_from_yaw(0.0)[None], omega=np.array([[5.0, 0, 0]]))
    u = 0.5
    bridge, peer = _fly(SimWorld(sim), lambda m: (np.full(4, u), True), 120)
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in peer.of_type("HIL_SENSOR")[40:]])  # rotors spun up
    gyro_x = np.array([m.xgyro for m in peer.of_type("HIL_SENSOR")[40:]])
    assert gyro_x.mean() == pytest.approx(5.0, abs=0.05)
    f = 4 * u * DRONE.thrust_max / DRONE.mass
    np.testing.assert_allclose(acc.mean(axis=0), [0.0, 0.0, -f], atol=0.02)  # FRD: thrust along -z


def test_sensors_at_rest_on_the_ground_facing_north():
    bridge, peer = _fly(_world(yaw=np.pi / 2), lambda m: (np.zeros(4), False), 300)
    s = peer.of_type("HIL_SENSOR")[20:]
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in s])
    gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in s])
    mag = np.array([[m.xmag, m.ymag, m.zmag] for m in s])
    np.testing.assert_allclose(acc.mean(axis=0), [0, 0, -9.81], atol=0.02)  # FRD: specific force points up = -z
    assert 0.01 < acc[:, 2].std() < 0.04
    np.testing.assert_allclose(gyro.mean(axis=0), 0.0, atol=2e-3)
    np.testing.assert_allclose(mag.mean(axis=0), [0.2147, 0.0113, 0.4292], atol=2e-3)  # nose north: FRD = NED
    assert np.all(np.diff(mag, axis=0) != 0)  # no repeated readings (PX4 marks 100 identical in a row stale)
    assert s[0].abs_pressure == pytest.approx(isa_pressure(488.03) / 100, abs=0.05)
    assert bridge.stats.crash == 0  # resting on the ground is not a crash


def test_motor_commands_drive_the_rotor_model_px4_hover_thrust():
    """u = m g / (4 T_max) per motor holds altitude: the thrust model the offboard side assumes."""
    world = _world(z=2.0, hover=True)
    bridge, _ = _fly(world, lambda m: (np.full(4, U_HOVER), True), 400)
    s = world.truth()
    assert abs(s.p[2] - 2.0) < 0.05 and np.linalg.norm(s.v) < 0.1
    assert bridge.stats.armed_seen


def test_disarmed_means_zero_thrust_and_a_fall_is_a_crash():
    world = _world(z=2.0, hover=True)
    bridge, _ = _fly(world, lambda m: (np.full(4, 0.9), False), 400)  # nonzero controls but disarmed
    assert world.truth().p[2] < 0.1
    assert bridge.stats.crash == 1 and bridge.stats.crash_time is not None


def test_rotor_order_roll_torque_sign():
    """More thrust on the left rotors (1 rear-left, 2 front-left) rolls right-side down: +wx in FLU."""
    world = _world(z=3.0, hover=True)
    u = np.full(4, U_HOVER)
    u[[1, 2]] += 0.02
    _fly(world, lambda m: (u, True), 20)
    assert world.truth().omega[0] > 0.5


def test_px4_going_silent_raises_and_no_px4_times_out():
    world = _world()
    cfg = BridgeConfig(port=0, realtime_factor=0.0, actuator_timeout=0.3)
    bridge = Px4Bridge(world, cfg)
    bridge.listen()
    peer = ScriptedPx4Simulator(bridge.link.port, lambda m: (np.zeros(4), False), answer_steps=30)
    peer.start()
    assert bridge.link.wait_connected(5.0)
    v = world.truth().v
    with pytest.raises(LinkError, match="no HIL_ACTUATOR_CONTROLS"):
        for _ in range(200):
            v = bridge.step(v)
    peer.stop_flag.set()
    bridge.link.close()

    lonely = Px4Bridge(_world(), BridgeConfig(port=0, connect_timeout=0.2))
    with pytest.raises(LinkError, match="did not connect"):
        lonely.run()


def test_sensor_model_geodetic_roundtrip():
    m = SensorModel()
    p = np.array([35.0, -12.0, 4.0])
    np.testing.assert_allclose(m.local(*m.geodetic(p)), p, atol=1e-6)
    s = VehicleState(t=0, p=p, q=np.array([1.0, 0, 0, 0]), v=np.zeros(3))
    assert m.gps(s).alt_m == pytest.approx(492.0)


def test_lockstep_clock_runs_on_the_simulation_and_falls_back_to_wall_time_in_a_stall(monkeypatch):
    """A SITL flight's clock: wall time before lockstep, then its start + simulation time (a machine that runs
    the world at half speed gives the loop half-speed seconds, not late ticks); a world that stops stepping for
    more than 0.5 s of wall time lets the clock go on with wall time (timeouts fire); never backwards."""
    from types import SimpleNamespace

    from hil import px4_bridge
    from hil.px4_bridge import LockstepClock

    wall = [100.0]
    monkeypatch.setattr(px4_bridge.time, "monotonic", lambda: wall[0])
    b = SimpleNamespace(wall_start=None, time_usec=0, latest_wall=100.0)
    clock = LockstepClock(b)
    assert clock() == 100.0 and clock.sim_now() is None
    b.wall_start, wall[0] = 101.0, 101.0  # PX4 connects 1 s after the bridge's last step time: no jump
    assert clock() == 101.0
    for _ in range(10):  # 10 steps of 5 ms of simulation take 10 ms of wall time each: half speed
        wall[0] += 0.010
        b.time_usec += 5000
        b.latest_wall = wall[0]
    assert clock() == pytest.approx(101.05) and clock.sim_now() == pytest.approx(101.05)
    wall[0] += 2.0  # the world stops stepping for 2 s
    assert clock() == pytest.approx(101.05 + 1.5)
    b.time_usec += 5000  # it steps again: the clock holds instead of jumping back
    b.latest_wall = wall[0]
    assert clock() == pytest.approx(101.05 + 1.5)


def test_the_world_waits_at_the_flight_loops_gate_and_runs_on_when_released():
    """LockstepClock.hold_at: the bridge thread steps the world (and so PX4) up to the gate and no further, so a
    flight loop that the machine starves is never late against them; None lets it run free again."""
    import time

    from hil.px4_bridge import LockstepClock

    world = _world()
    bridge = Px4Bridge(world, BridgeConfig(port=0, realtime_factor=0.0, connect_timeout=5.0, first_reply_timeout=5.0))
    clock = LockstepClock(bridge)
    bridge.listen()
    peer = ScriptedPx4Simulator(bridge.link.port, lambda m: (np.zeros(4), False))
    peer.start()
    th = threading.Thread(target=bridge._run_quiet, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 5.0
        while bridge.wall_start is None and time.monotonic() < deadline:
            time.sleep(0.01)
        t0 = bridge.time_usec  # the world already runs (as fast as PX4 answers): gate it 100 ms ahead of now
        clock.hold_at(bridge.wall_start + t0 * 1e-6 + 0.1)  # 100 ms of simulation: 20 lockstep steps
        time.sleep(0.5)
        held = bridge.time_usec
        time.sleep(0.3)
        assert held == bridge.time_usec and t0 + 100_000 <= held <= t0 + 105_000
        clock.hold_at(None)
        time.sleep(0.3)
        assert bridge.time_usec > held + 50_000
    finally:
        bridge.stop()
        peer.stop_flag.set()
        peer.join(2.0)
        th.join(2.0)


def test_emulated_mocap_reaches_px4_as_old_as_its_latency_with_its_noise():
    """ODOMETRY (EKF2's vision input with --sitl-ekf2 mocap): with mocap_latency L each message carries the true
    pose of L earlier (EKF2_EV_DELAY is set to L); the noise is white and of the configured size."""
    def falling():
        return _world(z=5.0, hover=False)

    def odometry(**kw):
        _, peer = _fly(falling(), lambda m: (np.zeros(4), True), 120, **kw)
        return {m.time_usec: np.array([m.x, m.y, m.z, m.vz]) for m in peer.of_type("ODOMETRY")}

    fresh = odometry(mocap_latency=0.0, mocap_pos_noise=0.0, mocap_vel_noise=0.0)
    late = odometry(mocap_latency=0.01, mocap_pos_noise=0.0, mocap_vel_noise=0.0)
    both = [t for t in late if t - 10_000 in fresh]
    assert len(both) >= 20
    for t in both:
        np.testing.assert_array_equal(late[t], fresh[t - 10_000])  # the pose of 10 ms earlier, exactly
    assert np.ptp([v[2] for v in fresh.values()]) > 0.5  # it falls: a pose of another time would differ
    noisy = odometry(mocap_latency=0.0, mocap_pos_noise=0.01, mocap_vel_noise=0.0)
    err = np.array([noisy[t][:3] - fresh[t][:3] for t in fresh if t in noisy])
    assert 0.005 < err.std() < 0.02 and abs(err.mean()) < 0.005
