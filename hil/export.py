"""One-file policy export for flight, and its loader (needs torch + quadrace only, not the training stack).

File = a TorchScript archive (``torch.jit.save``) whose module maps
    forward(obs_n (1, obs_dim) float32, x0 (1, nx) float32) -> a_n (1, 4) float32 in [-1, 1]
plus an embedded manifest ``quadrace_policy.json`` (``_extra_files``):
    schema           SCHEMA_VERSION (int); a loader refuses other versions
    kind             "mlp" | "acmpc" (informational: both are one traced graph, the MPC unrolled inside)
    task             "racing" | "hover" (which ``quadrace.tasks`` observation to build)
    obs_dim, nx      input sizes; nx = 13 (p, q, v, omega) or 10 (ctbr)
    obs_norm         {"mean": [..], "var": [..], "clip": c, "eps": e} or null
    action           {"low": [4], "high": [4], "centre": [4]} piecewise-linear a_n -> [c, wx, wy, wz]
    mpc              {"horizon", "model", "dt", "max_iter", ...} or null (what was traced, for the record)
    drone            DroneParams.to_dict(); track: the track as a ``track_from_dict`` mapping
    source           {"run": ..., "step": ..., "created": ...}
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from quadrace import ConfigError
from quadrace.drone import DroneParams, drone_from_dict
from quadrace.track import Track, track_from_dict

SCHEMA_VERSION = 1
MANIFEST = "quadrace_policy.json"


# ---------------------------------------------------------------------------------------------- manifest pieces
def _matrix_to_quat(R: np.ndarray) -> list[float]:
    """(3, 3) rotation -> wxyz (Shepperd's method, stable for all rotations)."""
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return [float(x) for x in q]


def track_to_dict(t: Track) -> dict[str, Any]:
    """A ``Track`` back to the YAML mapping ``track_from_dict`` reads (gate orientation as a quaternion)."""
    d: dict[str, Any] = {
        "name": t.name, "task": t.task, "laps": int(t.laps), "time_limit": float(t.time_limit),
        "start": {"pos": t.start_pos.tolist(), "yaw_deg": float(np.degrees(t.start_yaw))},
        "world_box": {"min": t.box_min.tolist(), "max": t.box_max.tolist()},
    }
    if t.task == "hover":
        d["target"] = t.target.tolist()
    else:
        d["gates"] = [{"pos": t.gate_pos[i].tolist(), "quat": _matrix_to_quat(t.gate_rot[i]),
                       "size": float(t.gate_size[i]), "bar": float(t.gate_bar[i])} for i in range(t.num_gates)]
    return d


@dataclass(frozen=True)
class ActionMap:
    low: np.ndarray
    high: np.ndarray
    centre: np.ndarray

    def to_physical(self, a_n: np.ndarray) -> np.ndarray:
        a = np.clip(a_n, -1.0, 1.0)
        return self.centre + np.where(a >= 0, a * (self.high - self.centre), a * (self.centre - self.low))


@dataclass
class ExportedPolicy:
    """A loaded export: call ``act(obs (obs_dim,), x0 (nx,)) -> action [c, wx, wy, wz]`` (physical units)."""

    module: Any
    manifest: dict[str, Any]
    drone: DroneParams
    track: Track
    action: ActionMap
    sha256: str

    @property
    def obs_dim(self) -> int:
        return int(self.manifest["obs_dim"])

    @property
    def nx(self) -> int:
        return int(self.manifest["nx"])

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        n = self.manifest.get("obs_norm")
        if not n:
            return obs.astype(np.float32)
        x = (obs - np.asarray(n["mean"])) / np.sqrt(np.asarray(n["var"]) + n.get("eps", 1e-8))
        return np.clip(x, -n["clip"], n["clip"]).astype(np.float32)

    def act(self, obs: np.ndarray, x0: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            a_n = self.module(torch.as_tensor(self.normalize(obs)[None]),
                              torch.as_tensor(np.asarray(x0, dtype=np.float32)[None]))
        return self.action.to_physical(a_n.numpy()[0].astype(float))


# ---------------------------------------------------------------------------------------------- write
def write_policy(path: str | Path, module: Any, *, task: str, obs_dim: int, nx: int, drone: DroneParams,
                 track: Track, action_low: np.ndarray, action_high: np.ndarray, action_centre: np.ndarray,
                 obs_norm: dict[str, Any] | None = None, kind: str = "mlp", mpc: dict[str, Any] | None = None,
                 source: dict[str, Any] | None = None, check_inputs: int = 16, seed: int = 0) -> Path:
    """Trace ``module`` (eager nn.Module with forward(obs_n, x0) -> a_n) to TorchScript, verify the trace on random
    inputs (a data-dependent branch frozen by tracing shows up as a mismatch), and write the one-file export."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    ex_obs, ex_x0 = torch.randn(1, obs_dim, generator=gen), torch.zeros(1, nx)
    if nx >= 7:
        ex_x0[0, 3] = 1.0  # unit quaternion
    module = module.eval()
    with torch.no_grad():
        scripted = torch.jit.trace(module, (ex_obs, ex_x0), check_trace=False)
        for _ in range(check_inputs):
            o, x = torch.randn(1, obs_dim, generator=gen), ex_x0 + 0.1 * torch.randn(1, nx, generator=gen)
            ref, got = module(o, x), scripted(o, x)
            if ref.shape != (1, 4) or not torch.allclose(ref, got, atol=1e-4, rtol=1e-4):
                raise ConfigError("the traced policy does not reproduce the eager policy (data-dependent control "
                                  "flow in forward?); make forward traceable or torch.jit.script-able")
    manifest = {
        "schema": SCHEMA_VERSION, "kind": kind, "task": task, "obs_dim": int(obs_dim), "nx": int(nx),
        "obs_norm": obs_norm,
        "action": {"low": list(map(float, action_low)), "high": list(map(float, action_high)),
                   "centre": list(map(float, action_centre))},
        "mpc": mpc, "drone": drone.to_dict(), "drone_name": drone.name, "track": track_to_dict(track),
        "source": {**(source or {}), "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")},
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.jit.save(scripted, str(tmp), _extra_files={MANIFEST: json.dumps(manifest, indent=1)})
    tmp.replace(path)  # atomic: a crash mid-write never leaves a half file under the real name
    return path


# ---------------------------------------------------------------------------------------------- read
def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest alone (no torch needed): validates the container and the schema."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"policy file not found: {path}")
    try:
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if n.endswith("/extra/" + MANIFEST)]
            if not names:
                raise ConfigError(f"{path}: not a quadrace policy export (no {MANIFEST} inside)")
            manifest = json.loads(zf.read(names[0]))
    except (zipfile.BadZipFile, OSError) as exc:
        raise ConfigError(f"{path}: corrupt or not a policy export ({exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: corrupt manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA_VERSION:
        got = manifest.get("schema") if isinstance(manifest, dict) else manifest
        raise ConfigError(f"{path}: export schema {got!r} is not supported (this quadrace reads schema "
                          f"{SCHEMA_VERSION}); re-export with `quadrace export`")
    missing = [k for k in ("task", "obs_dim", "nx", "action", "drone", "track") if k not in manifest]
    if missing:
        raise ConfigError(f"{path}: manifest lacks {', '.join(missing)}")
    return manifest


def load_policy(path: str | Path, expect_drone: DroneParams | None = None) -> ExportedPolicy:
    """Load and check an export. ``expect_drone``: refuse a policy trained for other drone parameters."""
    import torch

    path = Path(path)
    manifest = read_manifest(path)
    drone = drone_from_dict(manifest["drone"], source=f"{path}:drone")
    track = track_from_dict(manifest["track"], source=f"{path}:track")
    if expect_drone is not None:
        diff = _param_diff(expect_drone.to_dict(), drone.to_dict())
        if diff:
            raise ConfigError(f"{path}: policy was trained for drone '{drone.name}' whose {', '.join(diff)} differ "
                              f"from the drone flown ('{expect_drone.name}')")
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except RuntimeError as exc:
        raise ConfigError(f"{path}: corrupt TorchScript archive ({str(exc).splitlines()[0]})") from None
    a = manifest["action"]
    action = ActionMap(np.asarray(a["low"], float), np.asarray(a["high"], float), np.asarray(a["centre"], float))
    if action.low.shape != (4,) or not np.all(action.low <= action.centre) or not np.all(action.centre <= action.high):
        raise ConfigError(f"{path}: action bounds must be 4 values with low <= centre <= high, got {a}")
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    pol = ExportedPolicy(module, manifest, drone, track, action, sha)
    _smoke(pol, path)
    return pol


def _param_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Names of parameters that differ (numbers compared with a relative tolerance of 1e-6)."""
    out = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _param_diff(x, y, f"{prefix}{key}.")
            continue
        try:
            same = np.shape(x) == np.shape(y) and np.allclose(np.asarray(x, float), np.asarray(y, float), rtol=1e-6)
        except (TypeError, ValueError):
            same = x == y
        if not same and key != "name":
            out.append(prefix + key)
    return out


def _smoke(pol: ExportedPolicy, path: Path) -> None:
    """Run once on a hover-like input: the shapes must fit and the output must be finite."""
    x0 = np.zeros(pol.nx)
    if pol.nx >= 7:
        x0[3] = 1.0
    try:
        a = pol.act(np.zeros(pol.obs_dim), x0)
    except Exception as exc:  # a TorchScript shape error is a RuntimeError with a long trace
        raise ConfigError(f"{path}: the policy does not run on obs ({pol.obs_dim},), x0 ({pol.nx},): "
                          f"{str(exc).splitlines()[0]}") from None
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"{path}: the policy returned {a!r} on a hover input (expected 4 finite values)")


def export_run(run: str | Path, out: str | Path) -> Path:
    """``quadrace export runs/NAME``: trace the trained actor's deterministic action and write the export."""
    import torch

    from acmpc.evaluate import load_policy as load_run  # training stack: needed to export, not to fly

    cfg, agent, norm = load_run(run)
    from acmpc.ppo import make_env

    env = make_env(cfg, num_envs=1)
    is_mpc = cfg.agent == "acmpc"
    nx = 13 if (not is_mpc or cfg.mpc_model == "rotor") else 10

    class Deployed(torch.nn.Module):
        def __init__(self, actor: Any):
            super().__init__()
            self.actor = actor

        def forward(self, obs_n: Any, x0: Any) -> Any:
            u_init = self.actor.hover_u(obs_n.shape[0]) if is_mpc else None
            return self.actor(obs_n, x0, u_init).mean

    obs_norm = None
    if getattr(cfg, "normalize_obs", False):
        sd = norm.state_dict()
        obs_norm = {"mean": sd["mean"].tolist(), "var": sd["var"].tolist(), "clip": float(sd["clip"]), "eps": 1e-8}
    mpc = {"horizon": cfg.horizon, "model": cfg.mpc_model, "dt": 0.02} if is_mpc else None
    return write_policy(out, Deployed(agent.actor), task=env.track.task, obs_dim=env.obs_dim, nx=nx,
                        drone=env.drone, track=env.track, action_low=env.action_low, action_high=env.action_high,
                        action_centre=env.hover_action,
                        obs_norm=obs_norm, kind="acmpc" if is_mpc else "mlp", mpc=mpc, source={"run": str(run)})
