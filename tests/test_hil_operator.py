"""The operator side through MAVSDK (hil.px4_operator) against a scripted PX4 GCS link on loopback UDP: the
geofence uploaded, read back and compared, its parameters, a refused or corrupted fence, the ULog download."""

import socket

import numpy as np
import pytest

from hil.px4_operator import FenceSpec, OperatorError, Px4Operator, fence_for_envelope
from hil.sensors import SensorConfig, SensorModel
from hil.testing import ScriptedPx4Operator


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def operator_pair():
    made = []

    def make(**kw):
        port = _free_port()
        peer = ScriptedPx4Operator(port, **kw)
        peer.start()
        op = Px4Operator(f"udpin://127.0.0.1:{port}", timeout=5.0)
        made.append((op, peer))
        return op, peer

    yield make
    for op, peer in made:
        op.close()
        peer.stop_flag.set()
        peer.join(2)


def _fence() -> FenceSpec:
    sensors = SensorModel(SensorConfig())
    return fence_for_envelope((-12, -12, -0.5), (12, 12, 6), 26.0, sensors.geodetic)


def test_fence_geometry_is_the_widened_box_in_geodetic_coordinates():
    sensors = SensorModel(SensorConfig())
    f = _fence()
    back = np.array([sensors.local(lat, lon, 488.0)[:2] for lat, lon in f.vertices])
    np.testing.assert_allclose(back, [[-38, -38], [38, -38], [38, 38], [-38, 38]], atol=1e-6)
    assert f.max_height == 8.0 and f.params() == {"GF_ACTION": 5, "GF_MAX_VER_DIST": 8.0, "GF_PREDICT": 0}
    from quadrace import ConfigError
    with pytest.raises(ConfigError, match="action 'explode'"):
        fence_for_envelope((0, 0, 0), (1, 1, 1), 1.0, sensors.geodetic, action="explode")


def test_fence_upload_read_back_and_parameters(operator_pair):
    op, peer = operator_pair()
    op.install_fence(_fence())
    assert [it.command for it in peer.fence] == [5001] * 4  # MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    assert [it.x for it in peer.fence] == [round(v[0] * 1e7) for v in _fence().vertices]
    assert op.report.fence_verified and len(op.report.fence_vertices) == 4
    assert peer.params["GF_ACTION"][1] == 6 and peer.params["GF_PREDICT"][1] == 6  # int32 params
    assert peer.params["GF_MAX_VER_DIST"] == (pytest.approx(8.0), 9)  # float
    assert op.report.fence_params == {"GF_ACTION": 5, "GF_MAX_VER_DIST": pytest.approx(8.0), "GF_PREDICT": 0}


def test_refused_fence_names_px4s_answer(operator_pair):
    op, peer = operator_pair(deny_fence="too many vertices")
    with pytest.raises(OperatorError, match="PX4 refused the geofence upload: ERROR; PX4 said: Geofence: too many"):
        op.install_fence(_fence())
    assert not op.report.fence_verified and "GF_ACTION" not in peer.params  # nothing else was changed


def test_fence_that_reads_back_different_is_refused(operator_pair):
    op, _ = operator_pair(shift_fence=50)  # 5e-6 deg = 0.5 m north
    with pytest.raises(OperatorError, match="reads back different"):
        op.install_fence(_fence())
    assert not op.report.fence_verified


def test_ulog_download_is_complete_and_atomic(operator_pair, tmp_path):
    data = b"ULog\x01\x12" + bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8))
    op, _ = operator_pair(ulog=data)
    path = op.download_latest_ulog(tmp_path / "flight" / "px4.ulg", timeout=20.0)
    assert path.read_bytes() == data and op.report.ulog_bytes == len(data)
    assert not list((tmp_path / "flight").glob("*.tmp"))


def test_kill_sends_the_forced_disarm(operator_pair):
    op, peer = operator_pair()
    op.kill()
    assert any(c == 400 and p2 == 21196 for c, _, p2 in peer.commands)  # MAV_CMD_COMPONENT_ARM_DISARM, force


def test_no_autopilot_is_a_clear_error():
    with pytest.raises(OperatorError, match="no autopilot heartbeat within 1 s"):
        Px4Operator(f"udpin://127.0.0.1:{_free_port()}", timeout=1.0)


# ---------------------------------------------------------------- the operator inside a flight
def _peers(**operator_kw):
    from hil.testing import ScriptedPx4Offboard

    off_port, op_port = _free_port(), _free_port()
    off, op = ScriptedPx4Offboard(off_port), ScriptedPx4Operator(op_port, **operator_kw)
    off.start()
    op.start()
    return off_port, op_port, off, op


def _stop(*peers):
    for p in peers:
        p.stop_flag.set()
        p.join(2)


def _real_dry_run(tmp_path, **operator_kw):
    """`quadrace fly --hil real --dry-run` against a scripted offboard PX4 and a scripted operator link."""
    from click.testing import CliRunner

    from cli import main

    off_port, op_port, off, op = _peers(**operator_kw)
    try:
        r = CliRunner().invoke(main, ["fly", "--hil", "real", "--dry-run", "--yes", "--policy", "builtin:hover",
                                      "--track", "hover", "--connect", f"udpin://127.0.0.1:{off_port}",
                                      "--operator", f"udpin://127.0.0.1:{op_port}", "--out", str(tmp_path / "f")])
    finally:
        _stop(off, op)
    return r, off, op


def test_real_vehicle_dry_run_uploads_no_fence_and_shows_the_one_a_flight_would_install(tmp_path):
    """`fly --hil real --dry-run` with an operator link changes nothing on the vehicle: no fence, no GF_ parameter;
    the checklist and result.json show the fence, placed through PX4's GPS_GLOBAL_ORIGIN, that a flight installs."""
    r, off, op = _real_dry_run(tmp_path)
    assert r.exit_code == 0, r.output
    assert "a flight would install" in r.output and not off.armed
    assert "offboard link: system 1 locked to 127.0.0.1:" in r.output  # the checklist names who holds the link
    assert op.fence == [] and not any(name.startswith("GF_") for name in op.params)
    assert not any(name.startswith("GF_") for name in off.params)
    import json

    result = json.loads((tmp_path / "f" / "result.json").read_text())
    assert not result["operator"]["fence_verified"] and len(result["operator"]["fence_planned"]) == 4
    lat0, lon0 = 47.397742, 8.545594  # the scripted PX4's GPS_GLOBAL_ORIGIN
    lats = [v[0] for v in result["operator"]["fence_planned"]]
    assert min(lats) < lat0 < max(lats) and all(abs(v[1] - lon0) < 0.01 for v in result["operator"]["fence_planned"])


def _flight_with_operator(tmp_path, op_port):
    """A Flight (not run) whose operator link goes to a scripted PX4 on ``op_port``."""
    from hil.flight_config import FlightConfig
    from hil.policy_runner import PolicyRunner
    from hil.runtime import Flight
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    track = load_track("hover")
    flight = Flight(FlightConfig(hil="real", out=str(tmp_path / "f"), operator=f"udpin://127.0.0.1:{op_port}"),
                    load_drone("4s"), track, PolicyRunner("builtin:hover", load_drone("4s"), track),
                    echo=lambda _: None)
    return flight


def test_refused_fence_refuses_the_flight_with_px4s_reason(tmp_path):
    from hil.px4_operator import FenceSpec

    port = _free_port()
    peer = ScriptedPx4Operator(port, deny_fence="vertices outside the allowed area")
    peer.start()
    try:
        flight = _flight_with_operator(tmp_path, port)
        flight.operator = Px4Operator(flight.cfg.operator, timeout=5.0)
        flight.fence = FenceSpec(((47.3, 8.5), (47.3, 8.6), (47.4, 8.6), (47.4, 8.5)), 12.0)
        with pytest.raises(OperatorError, match="PX4 refused the geofence upload.*vertices outside the allowed area"):
            flight._install_px4_fence()
        flight.operator.close()
    finally:
        _stop(peer)
    assert peer.fence == [] and not flight.result.operator["fence_verified"]


def test_the_fence_a_flight_installed_is_cleared_when_it_ends(tmp_path):
    from hil.px4_operator import FenceSpec

    port = _free_port()
    peer = ScriptedPx4Operator(port)
    peer.start()
    try:
        flight = _flight_with_operator(tmp_path, port)
        flight.operator = Px4Operator(flight.cfg.operator, timeout=5.0)
        flight.fence = FenceSpec(((47.3, 8.5), (47.3, 8.6), (47.4, 8.6), (47.4, 8.5)), 12.0)
        flight._install_px4_fence()
        assert len(peer.fence) == 4
        flight._clear_px4_fence()
        flight.operator.close()
    finally:
        _stop(peer)
    assert peer.fence == [] and flight.result.operator["fence_cleared"]


@pytest.mark.parametrize("extra,needle", [
    ([], "installs PX4's own geofence through --operator"),
    (["--operator", "udpin://127.0.0.1:1", "--no-px4-fence"], "contradict"),
    (["--no-px4-fence", "--fence-speed", "nan"], "--fence-speed"),
])
def test_real_flight_without_a_fence_must_be_asked_for(extra, needle):
    from click.testing import CliRunner

    from cli import main

    r = CliRunner().invoke(main, ["fly", "--hil", "real", "--dry-run", "--yes", *extra])
    assert r.exit_code == 2 and needle in r.output


def test_a_flight_downloads_its_ulog_after_landing(tmp_path):
    from hil.flight_config import FlightConfig
    from hil.policy_runner import PolicyRunner
    from hil.runtime import Flight
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    data = b"ULog\x01" + bytes(range(200)) * 7
    port = _free_port()
    peer = ScriptedPx4Operator(port, ulog=data)
    peer.start()
    try:
        track = load_track("hover")
        flight = Flight(FlightConfig(out=str(tmp_path / "f"), operator=f"udpin://127.0.0.1:{port}"),
                        load_drone("4s"), track, PolicyRunner("builtin:hover", load_drone("4s"), track),
                        echo=lambda _: None)
        flight.operator = Px4Operator(flight.cfg.operator, timeout=5.0)
        flight._download_ulog()
        flight.operator.close()
    finally:
        _stop(peer)
    assert (tmp_path / "f" / "px4.ulg").read_bytes() == data
    assert flight.result.files["ulog"].endswith("px4.ulg") and flight.result.operator["ulog_bytes"] == len(data)
