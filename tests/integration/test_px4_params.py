"""PX4's parameters are the same before and after `quadrace fly` on a PX4 that outlives it (skipped unless
QUADRACE_PX4_BUILD names a PX4 SITL build folder).

    QUADRACE_PX4_BUILD=~/PX4-Autopilot/build/px4_sitl_default pytest tests/integration/test_px4_params.py -s

The vehicle is PX4 SIH (its own dynamics, ``sihsim_quadx``) started by the test, not by `fly`, so it keeps running
when `fly` ends or is killed, as a real vehicle does. Every parameter is read over PX4's GCS link (UDP 14550)
before and after: a dry run, a clean flight of the built-in gate follower, and a flight killed with SIGKILL in
the race followed by `quadrace fly --restore`. ~4 min of wall time.
"""

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

BUILD = os.environ.get("QUADRACE_PX4_BUILD")
pytestmark = pytest.mark.skipif(not BUILD, reason="set QUADRACE_PX4_BUILD to a PX4 SITL build folder")
GCS = "udpin:127.0.0.1:14550"  # PX4 SITL's GCS link; `fly` uses the offboard one (14540)
# What PX4 writes itself in any flight (not quadrace): the flight counter and total flight time on arming / landing,
# and, after a disarm, the sensor biases EKF2 learned in flight saved as calibration (SENS_IMU_AUTOCAL: measured
# here, CAL_ACC0_X/Y/ZOFF and CAL_ACC0_PRIO after a flight).
PX4_OWN = ("LND_FLIGHT_T_HI", "LND_FLIGHT_T_LO", "COM_FLIGHT_UUID", "CAL_ACC", "CAL_GYRO", "CAL_MAG")


def not_px4s_own(names) -> set[str]:
    return {n for n in names if not n.startswith(PX4_OWN)}


def _decoded(value: float, param_type: int) -> float:
    """PX4 sends an integer parameter's bytes in PARAM_VALUE's float field (MAVLink's bytewise encoding): read
    them back as the integer; REAL32 (type 9) stays a float."""
    if param_type == 9:
        return float(value)
    return float(struct.unpack("<i", struct.pack("<f", value))[0])


def read_all_params(url: str = GCS, timeout: float = 60.0) -> dict[str, float]:
    """Every PX4 parameter (name -> value as sent, float) over ``url``: PARAM_REQUEST_LIST, then the missing
    indices one by one until the count is complete."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(url, source_system=245, dialect="common")
    try:
        if m.wait_heartbeat(timeout=30) is None:
            raise AssertionError(f"no heartbeat from PX4 on {url}")
        m.mav.param_request_list_send(m.target_system, m.target_component)
        by_index: dict[int, tuple[str, float]] = {}
        count, deadline = None, time.monotonic() + timeout
        while time.monotonic() < deadline and (count is None or len(by_index) < count):
            msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if msg is None and count is not None:  # a lost message: ask for the missing ones
                for i in sorted(set(range(count)) - set(by_index))[:20]:
                    m.mav.param_request_read_send(m.target_system, m.target_component, b"", i)
                continue
            if msg is not None and 0 <= msg.param_index < 65535:
                count = msg.param_count
                by_index[msg.param_index] = (msg.param_id, _decoded(msg.param_value, msg.param_type))
        assert count is not None and len(by_index) == count, f"read {len(by_index)} of {count} parameters"
        return dict(by_index.values())
    finally:
        m.close()


def changed(before: dict[str, float], after: dict[str, float]) -> dict[str, tuple]:
    from hil.param_journal import same_value

    keys = set(before) | set(after)
    return {k: (before.get(k), after.get(k)) for k in sorted(keys)
            if k not in before or k not in after or not same_value(before[k], after[k])}


def fly_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "quadrace", "fly", "--hil", "px4-sih", "--yes", "--out", str(out), *extra]


@pytest.fixture
def sih(tmp_path, monkeypatch):
    from hil.px4_process import Px4Process

    monkeypatch.setenv("QUADRACE_STATE_DIR", str(tmp_path / "state"))  # the restore files of this test only
    px4 = Px4Process(BUILD, "px4-sih", workdir=tmp_path / "px4")
    px4.start()
    time.sleep(8.0)  # PX4 boots and EKF2 aligns
    yield px4
    px4.stop()


def test_parameters_are_put_back_after_a_dry_run_a_flight_and_a_kill(tmp_path, sih):
    before = read_all_params()
    assert len(before) > 500

    dry = subprocess.run(fly_cmd(tmp_path / "dry", "--dry-run"), capture_output=True, text=True, timeout=120)
    assert dry.returncode == 0, dry.stdout[-2000:] + dry.stderr[-2000:]
    assert changed(before, read_all_params()) == {}, "a dry run changed PX4's parameters"

    clean = subprocess.run(fly_cmd(tmp_path / "clean"), capture_output=True, text=True, timeout=240)
    print(clean.stdout[-1500:])
    after_clean = changed(before, read_all_params())
    print(f"{len(before)} parameters; after the dry run: none changed; after the flight: {after_clean}")
    assert not not_px4s_own(after_clean), f"a flight left parameters changed: {after_clean}"

    # a flight killed in the race: its changes are still on the vehicle, the restore file puts them back
    log = open(tmp_path / "killed.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(fly_cmd(tmp_path / "killed"), stdout=log, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 120
    while "racing" not in (tmp_path / "killed.log").read_text() and time.monotonic() < deadline:
        assert proc.poll() is None, (tmp_path / "killed.log").read_text()[-2000:]
        time.sleep(0.2)
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    log.close()
    left = changed(before, read_all_params())
    assert not_px4s_own(left), "the killed flight's parameter changes should still be on the vehicle"
    journals = list((tmp_path / "state").glob("px4_params_px4-sih_*.json"))
    assert journals, "no restore file written before the first change"
    time.sleep(15.0)  # offboard lost -> PX4 holds (COM_OBL_RC_ACT = Hold; nobody left to land it)
    restore = subprocess.run([sys.executable, "-m", "quadrace", "fly", "--hil", "px4-sih", "--restore"],
                             capture_output=True, text=True, timeout=120)
    assert restore.returncode == 0, restore.stdout[-2000:] + restore.stderr[-2000:]
    after = changed(before, read_all_params())
    print(f"changed by the killed flight: {sorted(left)}; after --restore: {after}")
    assert not not_px4s_own(after), f"--restore left parameters changed: {after}"
    assert not list((tmp_path / "state").glob("px4_params_px4-sih_*.json")), "the restore file should be gone"
