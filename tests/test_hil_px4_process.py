"""PX4 SITL child process: dies with its parent (kill -9 included), work folders removed; flight arguments."""

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli import main
from hil.px4_process import Px4Process, remove_stale_workdirs

ROOT = Path(__file__).resolve().parents[1]


def _build(tmp_path, script: str) -> Path:
    """A stand-in for PX4-Autopilot/build/px4_sitl_default whose bin/px4 runs ``script`` (ignoring arguments)."""
    build = tmp_path / "build"
    (build / "bin").mkdir(parents=True)
    (build / "etc").mkdir()
    px4 = build / "bin" / "px4"
    px4.write_text(f"#!/bin/sh\n{script}\n")
    px4.chmod(0o755)
    return build


@pytest.fixture
def fake_build(tmp_path, monkeypatch):
    """bin/px4 just sleeps."""
    build = _build(tmp_path, "exec sleep 30")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    return build, tmp


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")  # a zombie waiting for a reaper has already stopped running


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux")
def test_px4_dies_within_2_s_when_fly_is_killed_9_and_the_next_start_removes_its_folder(fake_build):
    build, tmp = fake_build
    code = ("import time; from hil.px4_process import Px4Process; "
            f"p = Px4Process({str(build)!r}, 'px4-sitl'); p.start(); "
            "print(p.proc.pid, p.workdir, flush=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=str(ROOT)))
    pid_s, workdir = parent.stdout.readline().split()
    px4_pid = int(pid_s)
    assert not _gone(px4_pid)
    parent.send_signal(signal.SIGKILL)
    parent.wait(5)
    t0 = time.monotonic()
    while not _gone(px4_pid) and time.monotonic() - t0 < 2.0:
        time.sleep(0.02)
    assert _gone(px4_pid), "PX4 outlived the killed fly process"
    assert Path(workdir).is_dir()  # a killed process cannot clean up ...
    assert remove_stale_workdirs(tmp) == [Path(workdir)]  # ... the next start does
    assert not Path(workdir).exists()


def test_stop_removes_the_work_folder_unless_kept(fake_build):
    build, _ = fake_build
    p = Px4Process(build, "px4-sitl")
    p.start()
    assert p.alive()
    p.stop(timeout=2.0)
    assert not p.alive() and not p.workdir.exists()
    kept = Px4Process(build, "px4-sitl", keep=True)
    kept.start()
    kept.stop(timeout=2.0)
    assert kept.workdir.is_dir() and (kept.workdir / "px4.log").exists()


def test_a_live_owners_folder_is_not_removed(fake_build):
    build, tmp = fake_build
    p = Px4Process(build, "px4-sitl")  # owner = this test process, alive
    assert remove_stale_workdirs(tmp) == [] and p.workdir.is_dir()
    p.stop()


@pytest.mark.parametrize("flags,message", [
    (["--max-tilt", "nan"], "--max-tilt must be a number in (0, 180]"),
    (["--max-tilt", "inf"], "--max-tilt must be a number in (0, 180]"),
    (["--max-tilt", "-5"], "--max-tilt must be a number in (0, 180]"),
    (["--laps", "-1"], "--laps must be an integer in [1, 1000]"),
    (["--laps", "0"], "--laps must be an integer in [1, 1000]"),
])
def test_fly_refuses_arguments_that_disable_checks(flags, message):
    r = CliRunner().invoke(main, ["fly", "--hil", "px4-sitl", "--dry-run", *flags])
    assert r.exit_code == 2, r.output
    assert message in r.output


def test_boot_params_reach_px4_as_its_environment_and_mocap_aiding_is_sitl_only(tmp_path):
    """``--sitl-ekf2 mocap``: EKF2's aiding set when PX4 starts (PX4_PARAM_<name>, read by its rcS before the
    estimator starts); refused where fly does not start PX4."""
    from hil.px4_params import SITL_EKF2_AIDING

    build = _build(tmp_path, "env | grep '^PX4_PARAM_' | sort")
    p = Px4Process(build, "px4-sitl", workdir=tmp_path / "w", boot_params=SITL_EKF2_AIDING["mocap"])
    p.start()
    p.proc.wait(5)
    got = p.log_path.read_text().split()
    assert "PX4_PARAM_EKF2_EV_CTRL=15" in got and "PX4_PARAM_EKF2_GPS_CTRL=0" in got
    assert len(got) == len(SITL_EKF2_AIDING["mocap"])
    r = CliRunner().invoke(main, ["fly", "--hil", "px4-sih", "--sitl-ekf2", "mocap", "--dry-run"])
    assert r.exit_code == 2 and "--sitl-ekf2 mocap sets the EKF2 of a PX4 SITL that fly starts" in r.output
