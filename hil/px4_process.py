"""Start/stop an already-built PX4 SITL binary (``px4_sitl_default``) for ``fly --px4-build`` and the integration
test. This does not build PX4; point it at a build folder (the one holding ``bin/px4`` and ``etc/``)."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from pathlib import Path

from quadrace import ConfigError

AIRFRAMES = {"px4-sitl": "none_iris", "px4-sih": "sihsim_quadx"}


class Px4Process:
    """PX4 SITL as a child process: stdout/stderr to ``<workdir>/px4.log``; ULogs under ``<workdir>/log``."""

    def __init__(self, build_dir: str | Path, target: str, workdir: str | Path | None = None,
                 speed_factor: float = 1.0):
        self.build = Path(build_dir)
        self.binary = self.build / "bin" / "px4"
        if not self.binary.exists() or not (self.build / "etc").is_dir():
            raise ConfigError(f"{self.build} is not a PX4 SITL build folder (expected bin/px4 and etc/; e.g. "
                              "PX4-Autopilot/build/px4_sitl_default)")
        if target not in AIRFRAMES:
            raise ConfigError(f"no PX4 SITL airframe for target {target!r}")
        self.target, self.speed_factor = target, speed_factor
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="quadrace_px4_"))
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        rootfs = self.workdir / "rootfs"
        rootfs.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PX4_SIM_MODEL=AIRFRAMES[self.target], PX4_SIM_SPEED_FACTOR=str(self.speed_factor))
        log = open(self.workdir / "px4.log", "w")  # noqa: SIM115 - owned by the child for its lifetime
        self.proc = subprocess.Popen([str(self.binary), "-d", str(self.build / "etc"), "-w", str(rootfs)],
                                     env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)

    @property
    def log_path(self) -> Path:
        return self.workdir / "px4.log"

    def ulog(self) -> Path | None:
        logs = sorted((self.workdir / "rootfs" / "log").glob("**/*.ulg"), key=lambda p: p.stat().st_mtime)
        return logs[-1] if logs else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
