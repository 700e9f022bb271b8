"""Offscreen rendering of recorded flights: a decorated copy of the world, cameras, trail, dashboard, video files.

Nothing here steps physics: a frame sets one drone's recorded pose (``mj_kinematics``) in a *render-only* model
(``build_world`` plus sky, lights, a floor grid, brighter gates and a drone drawn ``marker_scale`` times larger),
so a replay shows exactly the recorded states. Rendering needs an OpenGL context: ``MUJOCO_GL=egl`` (GPU or Mesa)
or ``MUJOCO_GL=osmesa`` (software) on a headless machine. Video files are written by ``imageio`` (extra
``quadrace[video]``: imageio + imageio-ffmpeg for MP4; a ``.gif`` needs only imageio + Pillow).

Shapes: a ``Replay`` holds T recorded control steps: t (T,) s, p (T, 3) m world, q (T, 4) wxyz body->world,
v (T, 3) m/s, action (T, 4) [c m/s^2, wx, wy, wz rad/s] or None, gate (T,) target gate index or None.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.rotations import quat_to_matrix
from quadrace.track import Track
from quadrace.world import build_world

CAMERAS = ("chase", "top", "fpv", "gate")
GATE_RGBA, NEXT_GATE_RGBA = (1.0, 0.5, 0.05, 1.0), (0.1, 0.95, 0.3, 1.0)


@dataclass
class Replay:
    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    v: np.ndarray
    action: np.ndarray | None = None
    gate: np.ndarray | None = None
    label: str = ""
    crash: str | None = None
    lap_time: float | None = None

    def __post_init__(self) -> None:
        T = len(self.t)
        for name, arr, width in (("p", self.p, 3), ("q", self.q, 4), ("v", self.v, 3)):
            if np.shape(arr) != (T, width) or not np.all(np.isfinite(arr)):
                raise ConfigError(f"replay {self.label!r}: {name} must be ({T}, {width}) finite values")


def save_replays(path: str | Path, replays: list[Replay], track: str = "") -> Path:
    """One ``.npz`` of several episodes and the track's name or path (``quadrace replay`` reads it back)."""
    arrays: dict[str, np.ndarray] = {"count": np.array(len(replays)), "track": np.array(track)}
    for i, r in enumerate(replays):
        for key in ("t", "p", "q", "v", "action", "gate"):
            if getattr(r, key) is not None:
                arrays[f"e{i}_{key}"] = np.asarray(getattr(r, key))
        arrays[f"e{i}_meta"] = np.array([r.label, r.crash or "", "" if r.lap_time is None else str(r.lap_time)])
    path = Path(path)
    np.savez_compressed(path, **arrays)
    return path


def replay_track(path: str | Path) -> str | None:
    """The track a replay file was recorded on (None for flight logs, which do not store it)."""
    with np.load(path, allow_pickle=False) as z:
        return (str(z["track"]) or None) if "track" in z.files else None


def load_replays(path: str | Path) -> list[Replay]:
    """Episodes from ``save_replays`` (flight logs and PX4's ULogs: ``hil.flight_log.load_recorded``)."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a replay file ({exc})") from None
    if "count" not in z:
        raise ConfigError(f"{path}: not a replay file (quadrace eval --video)")
    out = []
    for i in range(int(z["count"])):
        label, crash, lap = (str(x) for x in z[f"e{i}_meta"])
        out.append(Replay(z[f"e{i}_t"], z[f"e{i}_p"], z[f"e{i}_q"], z[f"e{i}_v"],
                          z[f"e{i}_action"] if f"e{i}_action" in z else None,
                          z[f"e{i}_gate"] if f"e{i}_gate" in z else None,
                          label, crash or None, float(lap) if lap else None))
    return out


#: per MUJOCO_GL backend, why this process has no OpenGL context (MuJoCo may abort if it is asked twice)
_gl_failures: dict[str, str] = {}


def _gl_error(reason: str) -> ConfigError:
    gl = os.environ.get("MUJOCO_GL", "<unset>")
    return ConfigError(f"offscreen rendering needs an OpenGL context; MUJOCO_GL={gl} gave: {reason}. On a headless "
                       "machine set MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (software)")


def _renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """A MuJoCo offscreen renderer, or a ConfigError saying how to get an OpenGL context. A failed context is
    remembered: a second attempt in the same process (GLFW half initialised) would abort Python, not raise."""
    backend = os.environ.get("MUJOCO_GL", "glfw").lower()
    if (backend == "glfw" and os.name == "posix" and os.uname().sysname == "Linux"
            and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))):
        _gl_failures.setdefault(backend, "no display for MuJoCo's default GLFW context (DISPLAY is unset)")
    if backend in _gl_failures:
        raise _gl_error(_gl_failures[backend])
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # no display / no EGL: MuJoCo raises a RuntimeError or a GL-specific error
        _gl_failures[backend] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise _gl_error(_gl_failures[backend]) from None


class TrackRenderer:
    """Frames of one drone flying ``track``. ``frame(replay, k, camera)`` -> (H, W, 3) uint8."""

    def __init__(self, drone: DroneParams, track: Track, width: int = 640, height: int = 480,
                 marker_scale: float = 2.5, trail: int = 150):
        if not (16 <= width <= 4096 and 16 <= height <= 4096):
            raise ConfigError(f"video size {width}x{height} must be within 16..4096 pixels")
        self.track, self.trail = track, trail
        world = build_world(drone, track, 1, scenery=True)
        self.model, self.data = world.model, world.data
        self._decorate(world, marker_scale)
        self.r = _renderer(self.model, width, height)
        self.gate_geoms = [[self.model.geom(f"gate{g}_bar{k}").id for k in range(4)] for g in range(track.num_gates)]
        self._az: float | None = None
        centre = 0.5 * (track.box_min + track.box_max)
        self._top = (centre, float(np.max(track.box_max[:2] - track.box_min[:2])))

    def _decorate(self, world, scale: float) -> None:
        """Visual-only changes to the render copy (never simulated): sky, light, floor, visible drone."""
        m = self.model
        m.vis.headlight.ambient[:] = 0.45
        m.vis.headlight.diffuse[:] = 0.6
        m.vis.map.znear = 0.005
        # no MSAA: on software (Mesa llvmpipe) GL 2x MSAA costs 3x the frame time (11.7 vs 32.3 frames/s at 640x480)
        # for edges that look the same at this size; mjr_readPixels is where that time goes
        m.vis.quality.offsamples = 0
        m.vis.rgba.haze[:] = (0.55, 0.7, 0.9, 1.0)
        for gid in range(m.ngeom):
            if world.geom_drone[gid] >= 0 or m.geom_bodyid[gid] == world.body_ids[0]:
                m.geom_size[gid] *= scale
                m.geom_pos[gid] *= scale
                if m.geom_group[gid] == 3:  # the collision box stays invisible
                    m.geom_rgba[gid, 3] = 0.0
                elif m.geom_rgba[gid, 0] < 0.2:  # dark arms: a visible colour
                    m.geom_rgba[gid] = (0.1, 0.35, 0.9, 1.0)

    # ------------------------------------------------------------------ one frame
    def frame(self, rep: Replay, k: int, camera: str = "chase") -> np.ndarray:
        if camera not in CAMERAS:
            raise ConfigError(f"unknown camera {camera!r} (choose {', '.join(CAMERAS)})")
        d, m = self.data, self.model
        d.qpos[:3], d.qpos[3:7] = rep.p[k], rep.q[k]
        mujoco.mj_kinematics(m, d)
        nxt = int(rep.gate[k]) % max(self.track.num_gates, 1) if rep.gate is not None else -1
        for g, ids in enumerate(self.gate_geoms):
            m.geom_rgba[ids] = NEXT_GATE_RGBA if g == nxt else GATE_RGBA
        cam = self._camera(rep, k, camera)
        self.r.update_scene(d, cam)
        self._trail(rep, k)
        return self.r.render()

    def _camera(self, rep: Replay, k: int, kind: str) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        p, v = rep.p[k], rep.v[k]
        if kind == "top":
            centre, span = self._top
            cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = centre, 1.1 * span, 90.0, -89.0
            return cam
        if kind == "fpv":  # from the drone along its body x axis (tilted 0: the camera sits at p)
            fwd = quat_to_matrix(rep.q[k])[:, 0]
            cam.lookat[:] = p + 2.0 * fwd
            cam.distance = 2.0
            cam.azimuth = float(np.degrees(np.arctan2(fwd[1], fwd[0])))
            cam.elevation = float(np.degrees(np.arcsin(np.clip(fwd[2], -1, 1))))
            return cam
        if kind == "gate":  # from the first gate, following the drone
            eye = self.track.gate_pos[0] + np.array([0.0, 0.0, 1.5]) if self.track.num_gates else \
                self.track.start_pos + np.array([3.0, 0.0, 1.0])
            rel = p - eye
            cam.lookat[:] = p
            cam.distance = float(max(np.linalg.norm(rel), 0.5))
            cam.azimuth = float(np.degrees(np.arctan2(rel[1], rel[0])))
            cam.elevation = float(np.degrees(np.arcsin(np.clip(rel[2] / cam.distance, -1, 1))))
            return cam
        speed = float(np.linalg.norm(v[:2]))  # chase: behind along the (smoothed) horizontal velocity
        az = float(np.degrees(np.arctan2(v[1], v[0]))) if speed > 0.5 else (self._az or 0.0)
        if self._az is None or k == 0:
            self._az = az
        else:
            self._az += 0.15 * ((az - self._az + 180.0) % 360.0 - 180.0)
        cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = p, 3.0, self._az, -18.0
        return cam

    def _trail(self, rep: Replay, k: int) -> None:
        scn = self.r.scene
        first = max(0, k - self.trail)
        speeds = np.linalg.norm(rep.v[first:k + 1], axis=1)
        vmax = max(float(np.linalg.norm(rep.v, axis=1).max()), 1.0)
        for i, pos in enumerate(rep.p[first:k + 1:3]):
            if scn.ngeom >= scn.maxgeom:
                break
            x = float(speeds[3 * i] / vmax)  # blue (slow) -> red (fast)
            mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.025, 0, 0]),
                                pos, np.eye(3).reshape(-1), np.array([x, 0.3, 1.0 - x, 0.9], dtype=np.float32))
            scn.ngeom += 1


def dashboard(img: np.ndarray, rep: Replay, k: int, total_gates: int) -> np.ndarray:
    """Text overlay (time, speed, commands, gates, lap time, crash reason) in the top-left corner."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    lines = [rep.label, f"t {rep.t[k]:5.2f} s   speed {np.linalg.norm(rep.v[k]):5.1f} m/s"]
    if rep.action is not None:
        c, wx, wy, wz = rep.action[k]
        lines.append(f"c {c:5.1f} m/s2  rates {wx:+5.1f} {wy:+5.1f} {wz:+5.1f} rad/s")
    if rep.gate is not None and total_gates:
        lines.append(f"gate {min(int(rep.gate[k]), total_gates)}/{total_gates}")
    if k == len(rep.t) - 1:
        if rep.lap_time is not None:
            lines.append(f"lap {rep.lap_time:.2f} s")
        if rep.crash:
            lines.append(f"crash: {rep.crash}")
    draw.rectangle([4, 4, 330, 10 + 14 * len(lines)], fill=(0, 0, 0))
    for i, text in enumerate(lines):
        draw.text((8, 6 + 14 * i), text, fill=(255, 255, 255))
    return np.asarray(im)


def frames(renderer: TrackRenderer, replays: list[Replay], camera: str, fps: float,
           overlay: bool = True) -> Iterator[np.ndarray]:
    """Frames of every replay in turn, resampled from the recorded control rate to ``fps``."""
    for rep in replays:
        if len(rep.t) == 0:
            continue
        times = np.arange(0.0, float(rep.t[-1]) + 1e-9, 1.0 / fps)
        for k in np.searchsorted(rep.t, times).clip(0, len(rep.t) - 1):
            img = renderer.frame(rep, int(k), camera)
            yield dashboard(img, rep, int(k), renderer.track.total_gates) if overlay else img


def write_video(path: str | Path, images: Iterator[np.ndarray], fps: float) -> int:
    """Encode ``images`` to ``path`` (.mp4 needs imageio-ffmpeg, .gif imageio + Pillow). Returns the frame count."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ConfigError(f"video file must end in .mp4 or .gif, got {path.name}")
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ConfigError("writing videos needs imageio: pip install 'quadrace[video]' (imageio, imageio-ffmpeg)") \
            from None
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ConfigError("MP4 needs imageio-ffmpeg: pip install 'quadrace[video]' (or write a .gif)") from None
    path.parent.mkdir(parents=True, exist_ok=True)
    kw = {"fps": fps, "macro_block_size": 8, "quality": 7} if suffix == ".mp4" else {"duration": 1000.0 / fps,
                                                                                         "loop": 0}
    n = 0
    with imageio.get_writer(path, **kw) as w:
        for img in images:
            w.append_data(img)
            n += 1
    return n


def render_video(replays: list[Replay], track_name: str, out: str | Path, camera: str = "chase", fps: float = 50.0,
                 drone: str = "4s", width: int = 640, height: int = 480) -> tuple[int, float]:
    """Render ``replays`` on ``track_name`` to the video file ``out`` (.mp4 / .gif); returns (frames, wall s)."""
    import time

    from quadrace.drone import load_drone
    from quadrace.track import load_track

    if not (0 < fps <= 120):
        raise ConfigError(f"--fps must be in (0, 120], got {fps}")
    renderer = TrackRenderer(load_drone(drone), load_track(track_name), width, height)
    t0 = time.perf_counter()
    n = write_video(out, frames(renderer, replays, camera, fps), fps)
    return n, time.perf_counter() - t0
