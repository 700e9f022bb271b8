"""MAVLink codec, loopback links, message builders/decoders, and fuzzing of the parser entry points."""

import threading

import numpy as np
import pytest

from hil import frames, px4_msgs
from hil.mavlink_io import MAV, LinkError, MavCodec, MavLink
from hil.sensors import SensorModel
from hil.state import VehicleState
from quadrace import ConfigError
from quadrace.rotations import quat_from_axis_angle


def _roundtrip(msg):
    tx, rx = MavCodec(1, 51), MavCodec(255, 190)
    out = rx.decode(tx.encode(msg))
    assert len(out) == 1
    return out[0]


def _state(seed=0):
    rng = np.random.default_rng(seed)
    q = quat_from_axis_angle(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 0.7)
    return VehicleState(t=1.0, p=rng.normal(size=3), q=q, v=rng.normal(size=3), omega=rng.normal(size=3))


def test_hil_sensor_roundtrip_keeps_extension_field_and_units():
    s = _state()
    r = SensorModel(seed=1).imu(s, np.zeros(3))
    m = _roundtrip(px4_msgs.hil_sensor(123456, r, sensor_id=0))
    assert m.get_type() == "HIL_SENSOR" and m.time_usec == 123456 and m.id == 0
    np.testing.assert_allclose([m.xacc, m.yacc, m.zacc], r.accel_frd, rtol=1e-6)
    np.testing.assert_allclose([m.xgyro, m.ygyro, m.zgyro], r.gyro_frd, rtol=1e-6)
    assert m.abs_pressure == pytest.approx(r.abs_pressure_hpa, rel=1e-6)
    assert m.fields_updated == px4_msgs.FIELDS_ALL == 0b1101111111111


def test_hil_gps_scaling():
    r = SensorModel().gps(VehicleState(t=0, p=np.array([10.0, 20.0, 3.0]), q=np.array([1.0, 0, 0, 0]),
                                       v=np.array([1.0, 2.0, -0.5])))
    m = _roundtrip(px4_msgs.hil_gps(5000, r))
    assert m.fix_type == 3 and m.satellites_visible >= 6
    assert m.vn == 200 and m.ve == 100 and m.vd == 50  # ENU (1, 2, -0.5) m/s -> NED (2, 1, 0.5) cm/s
    assert m.alt == pytest.approx((488.0 + 3.0) * 1000, abs=1)
    back = SensorModel().local(m.lat / 1e7, m.lon / 1e7, m.alt / 1000)
    np.testing.assert_allclose(back, [10.0, 20.0, 3.0], atol=0.02)


def test_odometry_roundtrip_through_decoder():
    s = _state(3)
    m = _roundtrip(px4_msgs.odometry(77, s))
    assert m.estimator_type == MAV.MAV_ESTIMATOR_TYPE_VISION and m.frame_id == MAV.MAV_FRAME_LOCAL_NED
    back = px4_msgs.decode_odometry(m, t=2.0)
    np.testing.assert_allclose(back.p, s.p, atol=1e-6)
    np.testing.assert_allclose(back.v, s.v, atol=1e-6)
    np.testing.assert_allclose(back.omega, s.omega, atol=1e-6)
    assert abs(np.dot(back.q, s.q)) == pytest.approx(1.0, abs=1e-6)
    m.frame_id = MAV.MAV_FRAME_BODY_FRD  # unknown pose frame -> refused, not misread
    assert px4_msgs.decode_odometry(m, 0.0) is None


def test_set_attitude_target_is_body_rates_frd():
    m = _roundtrip(px4_msgs.set_attitude_target_rates(10, np.array([0.1, 0.2, 0.3]), 0.55))
    assert m.type_mask == 128
    np.testing.assert_allclose([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate], [0.1, -0.2, -0.3], rtol=1e-6)
    assert m.thrust == pytest.approx(0.55)
    assert _roundtrip(px4_msgs.set_attitude_target_rates(0, np.zeros(3), 1.7)).thrust == 1.0


def test_actuator_controls_and_heartbeat_decoding():
    controls = [0.2, 0.3, float("nan"), 1.5] + [0.0] * 12
    msg = MAV.MAVLink_hil_actuator_controls_message(9, controls, 128 | 1, 1)
    c = px4_msgs.decode_actuator_controls(_roundtrip(msg))
    assert c.armed and c.lockstep
    np.testing.assert_allclose(c.motors, [0.2, 0.3, 0.0, 1.0], atol=1e-6)
    hb = MAV.MAVLink_heartbeat_message(2, 12, 128 | 1, px4_msgs.px4_custom_mode(6), 4, 3)
    mode = px4_msgs.decode_heartbeat(_roundtrip(hb))
    assert mode.armed and mode.offboard and mode.name == "OFFBOARD"
    land = px4_msgs.decode_heartbeat(_roundtrip(MAV.MAVLink_heartbeat_message(
        2, 12, 1, px4_msgs.px4_custom_mode(4, 6), 4, 3)))
    assert not land.armed and land.name == "AUTO_LAND"


def test_fuzz_garbage_and_truncated_bytes_never_raise():
    rng = np.random.default_rng(42)
    tx = MavCodec(1, 1)
    good = [tx.encode(px4_msgs.gcs_heartbeat()) for _ in range(20)]
    rx = MavCodec(255, 190)
    decoded = 0
    for i in range(300):
        junk = rng.integers(0, 256, rng.integers(0, 300)).astype(np.uint8).tobytes()
        frame = good[i % 20]
        if i % 3 == 0:
            frame = frame[: rng.integers(1, len(frame))]  # truncated
        elif i % 3 == 1:
            b = bytearray(frame)
            b[rng.integers(0, len(b))] ^= 0xFF  # bit flips -> CRC failure
            frame = bytes(b)
        # start-of-frame bytes inside junk make the parser wait for absurd lengths; that must still not raise
        decoded += len(rx.decode(junk + frame + b"\xfd" + junk[:3]))
    assert rx.stats.bad_msgs > 50
    # the parser recovers: a clean stream afterwards decodes fully
    rx.decode(b"\x00" * 600)
    clean = sum(len(rx.decode(g)) for g in good)
    assert clean >= 18


def test_tcp_server_and_udp_links_on_loopback():
    srv = MavLink("tcpin://127.0.0.1:0", 1, 51)
    port = srv.port
    client_box = {}
    th = threading.Thread(target=lambda: client_box.setdefault("c", MavLink(f"tcp://127.0.0.1:{port}", 1, 1)))
    th.start()
    assert srv.wait_connected(5.0)
    th.join()
    cli = client_box["c"]
    cli.send(px4_msgs.gcs_heartbeat())
    cli.send_bytes(b"\xfd\xff garbage")
    got = srv.poll(2.0)
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    cli.close()
    with pytest.raises(LinkError, match="closed"):
        for _ in range(50):
            srv.poll(0.05)
    srv.close()

    a = MavLink("udpin://127.0.0.1:0")
    b = MavLink(f"udpout://127.0.0.1:{a.port}")
    b.send(px4_msgs.gcs_heartbeat())
    assert a.poll(2.0)[0].get_type() == "HEARTBEAT"
    a.send(px4_msgs.gcs_heartbeat())  # udpin replies to the last sender
    assert b.poll(2.0)[0].get_type() == "HEARTBEAT"
    a.close()
    b.close()


def test_bad_urls():
    with pytest.raises(ConfigError, match="bad MAVLink URL"):
        MavLink("localhost")
    with pytest.raises(ConfigError, match="unknown MAVLink URL scheme"):
        MavLink("ftp://1.2.3.4:5")
    with pytest.raises(LinkError, match="cannot connect"):
        MavLink("tcp://127.0.0.1:1", connect_timeout=1.0)


def test_frames_used_by_messages_are_consistent():
    s = _state(5)
    m = _roundtrip(px4_msgs.hil_state_quaternion(1, s, np.zeros(3), 47.0, 8.0, 500.0))
    np.testing.assert_allclose(m.attitude_quaternion, frames.quat_enu_flu_to_ned_frd(s.q), atol=1e-6)
    np.testing.assert_allclose([m.rollspeed, m.pitchspeed, m.yawspeed], frames.flu_to_frd(s.omega), rtol=1e-6)


def test_a_newer_autopilots_unknown_message_is_counted_by_id_not_as_bad():
    """A well-formed frame whose id our dialect lacks (PX4 main sends some) is skipped whole and counted by id;
    the frames around it decode, nothing counts as bad."""
    tx, rx = MavCodec(1, 1), MavCodec(255, 190)
    hb = tx.encode(px4_msgs.gcs_heartbeat())
    unknown = bytearray(tx.encode(px4_msgs.gcs_heartbeat()))
    unknown[7:10] = (60001).to_bytes(3, "little")  # no such message in the common dialect
    out = rx.decode(hb + bytes(unknown) + hb)
    assert len(out) == 2 and rx.stats.bad_msgs == 0
    assert rx.stats.unknown_msgs == 1 and rx.stats.unknown_ids == {60001: 1}
    noisy = bytes(unknown) + b"\x11"  # not followed by a frame boundary: noise, as before
    rx.decode(noisy + hb)
    assert rx.stats.unknown_msgs == 1 and rx.stats.bad_msgs > 0
