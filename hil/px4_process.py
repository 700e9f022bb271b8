"""Start/stop an already-built PX4 SITL binary (``px4_sitl_default``) for ``fly --px4-build`` and the integration
test. This does not build PX4; point it at a build folder (the one holding ``bin/px4`` and ``etc/``).

PX4 never outlives us: on Linux the child gets ``PR_SET_PDEATHSIG = SIGKILL`` (the kernel kills it when the
process that started it dies, ``kill -9`` included), and ``stop`` ends it. Its work folder (~8 MB per flight;
``fly`` puts it in the flight's --out) is removed by ``stop`` unless ``keep`` is set; temp-folder ones left by a
killed run are removed by the next start (each holds ``owner.pid``; one whose owner is gone is stale), folders in
a flight's --out never.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from quadrace import ConfigError

AIRFRAMES = {"px4-sitl": "none_iris", "px4-sih": "sihsim_quadx"}
WORKDIR_PREFIX = "quadrace_px4_"
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_workdirs(root: str | Path | None = None) -> list[Path]:
    """Delete ``quadrace_px4_*`` folders whose owner process is gone; returns what was removed."""
    removed = []
    for d in Path(root or tempfile.gettempdir()).glob(f"{WORKDIR_PREFIX}*"):
        try:
            pid = int((d / "owner.pid").read_text().strip())
        except (OSError, ValueError):
            continue  # not ours, or still being created: leave it
        if not _pid_alive(pid):
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


class Px4Process:
    """PX4 SITL as a child process: stdout/stderr to ``<workdir>/px4.log``; ULogs under ``<workdir>/rootfs/log``."""

    def __init__(self, build_dir: str | Path, target: str, workdir: str | Path | None = None,
                 speed_factor: float = 1.0, keep: bool = False, parent: str | Path | None = None,
                 boot_params: dict[str, float | int] | None = None):
        """``workdir``: a folder of the caller's (kept); else a new ``quadrace_px4_*`` folder in ``parent`` (a
        flight's --out: never swept, so a killed flight's ULog stays) or in the temp folder (swept when stale);
        removed by ``stop`` unless ``keep``. ``boot_params``: PX4 parameters set when PX4 starts (its
        ``PX4_PARAM_<name>`` environment), before any module reads them."""
        self.build = Path(build_dir)
        self.binary = self.build / "bin" / "px4"
        if not self.binary.exists() or not (self.build / "etc").is_dir():
            raise ConfigError(f"{self.build} is not a PX4 SITL build folder (expected bin/px4 and etc/; e.g. "
                              "PX4-Autopilot/build/px4_sitl_default)")
        if target not in AIRFRAMES:
            raise ConfigError(f"no PX4 SITL airframe for target {target!r}")
        self.target, self.speed_factor = target, speed_factor
        self.boot_params = dict(boot_params or {})
        self.own_workdir = workdir is None
        self.keep = keep or workdir is not None  # a folder the caller named is the caller's
        if self.own_workdir and parent is None:
            remove_stale_workdirs()
        if workdir is None and parent is not None:
            Path(parent).mkdir(parents=True, exist_ok=True)
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix=WORKDIR_PREFIX, dir=parent))
        self.workdir.mkdir(parents=True, exist_ok=True)  # a caller's folder may not exist yet
        (self.workdir / "owner.pid").write_text(str(os.getpid()))
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        rootfs = self.workdir / "rootfs"
        rootfs.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, PX4_SIM_MODEL=AIRFRAMES[self.target], PX4_SIM_SPEED_FACTOR=str(self.speed_factor))
        env |= {f"PX4_PARAM_{name}": str(value) for name, value in self.boot_params.items()}
        log = open(self.workdir / "px4.log", "w")  # noqa: SIM115 - owned by the child for its lifetime
        self.proc = subprocess.Popen([str(self.binary), "-d", str(self.build / "etc"), "-w", str(rootfs)],
                                     env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True, preexec_fn=_die_with_parent)
        log.close()  # the child holds its own descriptor

    @property
    def log_path(self) -> Path:
        return self.workdir / "px4.log"

    def ulog(self) -> Path | None:
        logs = sorted((self.workdir / "rootfs" / "log").glob("**/*.ulg"), key=lambda p: p.stat().st_mtime)
        return logs[-1] if logs else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 10.0, remove: bool = True) -> None:
        """End PX4 (SIGTERM, then SIGKILL after ``timeout`` s) and remove the work folder unless kept."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            deadline = time.monotonic() + timeout
            while self.proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(5)
        if remove and not self.keep:
            with contextlib.suppress(OSError):
                shutil.rmtree(self.workdir)

    def save_logs(self, out: str | Path) -> dict[str, str]:
        """Copy PX4's console log and newest ULog into ``out`` (after ``stop(remove=False)``: a finished ULog)."""
        out, files = Path(out), {}
        out.mkdir(parents=True, exist_ok=True)
        for name, src in (("px4_log", self.log_path), ("ulog", self.ulog())):
            if src is not None and src.exists():
                dst = out / ("px4.log" if name == "px4_log" else "px4.ulg")
                shutil.copyfile(src, dst)
                files[name] = str(dst)
        return files
