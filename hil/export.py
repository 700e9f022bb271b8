"""One-file policy export for flight, and its loader (needs torch + quadrace, and for AC-MPC the MPC layer
``acmpc.dynamics`` / ``acmpc.solver`` / ``acmpc.policy``; not the PPO training stack).

File = a TorchScript archive (``torch.jit.save``) plus an embedded manifest ``quadrace_policy.json``
(``_extra_files``). The module depends on ``kind``:
    "mlp"    forward(obs_n (1, obs_dim), x0 (1, nx)) -> a_n (1, 4) in [-1, 1] (the traced deterministic actor)
    "acmpc"  forward(obs_n (1, obs_dim)) -> (C, c): the traced cost map only (C (N, 1, nt) diagonal or
             (N, 1, nt, nt), c (N, 1, nt)); the iLQR (C++ through ctypes, not traceable) is rebuilt at load time
             from the manifest's ``mpc`` block and the drone, and run with a warm start (the previous solution
             shifted by one stage, hover after ``reset``), exactly as the trainer's rollout does.
Manifest:
    schema           SCHEMA_VERSION (int); a loader refuses other versions
    kind, task       "mlp" | "acmpc";  "racing" | "hover" (which ``quadrace.tasks`` observation to build)
    obs_dim, nx      input sizes; nx = 13 (p, q, v, omega) or 10 (ctbr)
    obs_norm         {"mean": [..], "var": [..], "clip": c, "eps": e} or null
    action           {"low": [4], "high": [4], "centre": [4]} piecewise-linear a_n -> [c, wx, wy, wz]
    mpc              null (mlp) or {"horizon", "model" (rotor|ctbr), "integrator", "dt", "settings" (all
                     ``MPCSettings`` fields), "cost", "centred": "positions" (x0[:3] zeroed: drone-centred),
                     "warm_start": "shift", "action_map" (= model: rotor c = sum(u0)/m, rates = x[1, 10:13];
                     ctbr c = u0[0]/m, rates = u0[1:4]; ``acmpc.policy.mpc_action``), "mass", "nu",
                     "tau_ref" (the cost map's reference, also baked into the module as a buffer)}
    drone            DroneParams.to_dict(); track: the track as a ``track_from_dict`` mapping
    source           {"run": ..., "created": ...}
Schema history: 1 = one traced graph for both kinds (AC-MPC could not be exported); 2 = cost map + MPC block.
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
from quadrace.track import Track, track_from_dict, track_to_dict  # noqa: F401  (track_to_dict: part of the format)

SCHEMA_VERSION = 2
KINDS = ("mlp", "acmpc")
MPC_KEYS = ("horizon", "model", "integrator", "dt", "settings", "centred", "warm_start", "action_map", "mass",
            "nu", "tau_ref")
MANIFEST = "quadrace_policy.json"


# ---------------------------------------------------------------------------------------------- manifest pieces
@dataclass(frozen=True)
class ActionMap:
    low: np.ndarray
    high: np.ndarray
    centre: np.ndarray

    def to_physical(self, a_n: np.ndarray) -> np.ndarray:
        a = np.clip(a_n, -1.0, 1.0)
        return self.centre + np.where(a >= 0, a * (self.high - self.centre), a * (self.centre - self.low))


@dataclass
class PolicyOutput:
    """One deterministic policy step: ``action`` [c, wx, wy, wz] (physical) and, for AC-MPC, the solver's flags."""

    action: np.ndarray
    failed: bool = False  # MPC failure (non-finite inputs or numerical breakdown; the action is then the fallback)
    converged: bool = True
    iters: int = 0


class MPCRuntime:
    """The MPC half of an AC-MPC export, rebuilt from the manifest: ``DiffMPC`` on ``make_model(model, drone)`` with
    the trained settings, a drone-centred x0 and the warm start of the trainer's rollout (previous u shifted by one
    stage; hover after ``reset``). Action mapping and normalization: ``acmpc.policy.mpc_mean`` (the actor's code)."""

    def __init__(self, mpc: dict[str, Any], drone: DroneParams, action: ActionMap, source: str = "<policy>"):
        import dataclasses

        import torch

        from acmpc.dynamics import make_model
        from acmpc.policy import ActionScale
        from acmpc.solver import DiffMPC, MPCSettings

        missing = [k for k in MPC_KEYS if k not in mpc]
        if missing:
            raise ConfigError(f"{source}: AC-MPC manifest lacks mpc.{', mpc.'.join(missing)}")
        if mpc["model"] not in ("rotor", "ctbr") or mpc["action_map"] != mpc["model"]:
            raise ConfigError(f"{source}: unsupported MPC model / action map {mpc['model']!r} / {mpc['action_map']!r}")
        if mpc["integrator"] not in ("rk4", "euler"):
            raise ConfigError(f"{source}: unsupported integrator {mpc['integrator']!r} (rk4|euler)")
        if mpc["centred"] != "positions" or mpc["warm_start"] != "shift":
            raise ConfigError(f"{source}: unsupported MPC convention centred={mpc['centred']!r}, "
                              f"warm_start={mpc['warm_start']!r} (this quadrace runs 'positions' / 'shift')")
        h = mpc["horizon"]
        if isinstance(h, bool) or not isinstance(h, int) or h < 2:
            raise ConfigError(f"{source}: mpc.horizon must be an integer >= 2, got {h!r}")
        known = {f.name for f in dataclasses.fields(MPCSettings)}
        if not isinstance(mpc["settings"], dict) or set(mpc["settings"]) - known:
            extra = sorted(set(mpc["settings"]) - known) if isinstance(mpc["settings"], dict) else mpc["settings"]
            raise ConfigError(f"{source}: unknown MPC solver settings {extra} (exported by a newer quadrace?)")
        if not np.isclose(float(mpc["mass"]), drone.mass, rtol=1e-9):
            raise ConfigError(f"{source}: mpc.mass {mpc['mass']} differs from the manifest drone's {drone.mass}")
        self.model = make_model(mpc["model"], drone, dt=float(mpc["dt"]), integrator=mpc["integrator"])
        if int(mpc["nu"]) != self.model.nu:
            raise ConfigError(f"{source}: mpc.nu {mpc['nu']} does not match the {mpc['model']} model ({self.model.nu})")
        self.settings = MPCSettings(**mpc["settings"])
        self.mpc = DiffMPC(self.model, horizon=h, settings=self.settings)
        self.kind, self.N, self.mass = mpc["model"], h, float(mpc["mass"])
        self.scale = ActionScale(action.low, action.high, action.centre)
        self.tau_ref = np.asarray(mpc["tau_ref"], dtype=float)
        self._hover = torch.as_tensor(np.asarray(self.model.hover_u), dtype=torch.float32).expand(h, 1, -1).clone()
        self.u_prev: Any = None

    def reset(self) -> None:
        """Forget the warm start (next solve starts from hover), as after an env reset."""
        self.u_prev = None

    def step(self, C: Any, c: Any, x0: Any) -> tuple[Any, Any]:
        """C, c from the cost map, x0 (1, nx) float32 world state -> (a_n (1, 4), MPCSolution); shifts the warm
        start."""

        from acmpc.policy import centre_state, mpc_mean, shift_warm_start

        u_init = self._hover.clone() if self.u_prev is None else self.u_prev
        mean, sol = mpc_mean(self.mpc, self.kind, self.mass, self.scale, C, c, centre_state(x0), u_init)
        self.u_prev = shift_warm_start(sol.u)  # the trainer's rollout warm start
        return mean, sol


@dataclass
class ExportedPolicy:
    """A loaded export: ``step(obs (obs_dim,), x0 (nx,)) -> PolicyOutput`` (action [c, wx, wy, wz] in physical units
    plus the MPC flags); ``act`` returns the action only. ``stats`` counts steps, MPC failures and unconverged."""

    module: Any
    manifest: dict[str, Any]
    drone: DroneParams
    track: Track
    action: ActionMap
    sha256: str
    mpc: MPCRuntime | None = None

    def __post_init__(self) -> None:
        self.reset_stats()

    def reset_stats(self) -> None:
        self.stats = {"steps": 0, "mpc_failures": 0, "mpc_unconverged": 0, "mpc_iters": 0}

    @property
    def kind(self) -> str:
        return str(self.manifest["kind"])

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

    def reset(self) -> None:
        if self.mpc is not None:
            self.mpc.reset()

    def step(self, obs: np.ndarray, x0: np.ndarray) -> PolicyOutput:
        import torch

        obs_t = torch.as_tensor(self.normalize(np.asarray(obs))[None])
        x0_t = torch.as_tensor(np.asarray(x0, dtype=np.float32)[None])
        with torch.no_grad():
            if self.mpc is None:
                out = PolicyOutput(self.action.to_physical(self.module(obs_t, x0_t).numpy()[0].astype(float)))
            else:
                C, c = self.module(obs_t)
                a_n, sol = self.mpc.step(C, c, x0_t)
                out = PolicyOutput(self.action.to_physical(a_n.numpy()[0].astype(float)), failed=bool(sol.failed[0]),
                                   converged=bool(sol.converged[0]), iters=int(sol.iters[0]))
        st = self.stats
        st["steps"] += 1
        st["mpc_failures"] += int(out.failed)
        st["mpc_unconverged"] += int(not out.converged and not out.failed)
        st["mpc_iters"] += out.iters
        return out

    def act(self, obs: np.ndarray, x0: np.ndarray) -> np.ndarray:
        return self.step(obs, x0).action


# ---------------------------------------------------------------------------------------------- write
def costmap_module(costmap: Any) -> Any:
    """Wrap a trained ``CostMap`` for export: forward(obs_n) -> (C, c), ``tau_ref`` kept as a persistent buffer (the
    cost map's own is non-persistent: rebuilt by the actor, so a state dict alone would lose it)."""
    import torch

    class CostMapExport(torch.nn.Module):
        def __init__(self, cm: Any):
            super().__init__()
            self.costmap = cm
            self.register_buffer("tau_ref", cm.tau_ref.detach().clone())

        def forward(self, obs_n: Any) -> Any:
            return self.costmap(obs_n)

    return CostMapExport(costmap)


def _trace(module: Any, kind: str, obs_dim: int, nx: int, check_inputs: int, seed: int) -> Any:
    """TorchScript trace of ``module`` checked against the eager module on random inputs (a data-dependent branch
    frozen by tracing shows up as a mismatch)."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    ex_obs, ex_x0 = torch.randn(1, obs_dim, generator=gen), torch.zeros(1, nx)
    if nx >= 7:
        ex_x0[0, 3] = 1.0  # unit quaternion
    args = (ex_obs,) if kind == "acmpc" else (ex_obs, ex_x0)
    module = module.eval()
    with torch.no_grad():
        scripted = torch.jit.trace(module, args, check_trace=False)
        for _ in range(check_inputs):
            o, x = torch.randn(1, obs_dim, generator=gen), ex_x0 + 0.1 * torch.randn(1, nx, generator=gen)
            a = (o,) if kind == "acmpc" else (o, x)
            ref, got = module(*a), scripted(*a)
            ref, got = (ref, got) if kind == "acmpc" else ((ref,), (got,))
            if kind == "mlp" and ref[0].shape != (1, 4):
                raise ConfigError(f"the policy returns shape {tuple(ref[0].shape)}, expected (1, 4)")
            if not all(torch.allclose(r, g, atol=1e-4, rtol=1e-4) for r, g in zip(ref, got, strict=True)):
                raise ConfigError("the traced policy does not reproduce the eager policy (data-dependent control "
                                  "flow in forward?); make forward traceable or torch.jit.script-able")
    return scripted


def write_policy(path: str | Path, module: Any, *, task: str, obs_dim: int, nx: int, drone: DroneParams,
                 track: Track, action_low: np.ndarray, action_high: np.ndarray, action_centre: np.ndarray,
                 obs_norm: dict[str, Any] | None = None, kind: str = "mlp", mpc: dict[str, Any] | None = None,
                 source: dict[str, Any] | None = None, check_inputs: int = 16, seed: int = 0) -> Path:
    """Trace ``module`` to TorchScript, verify the trace, write the one-file export. ``kind="mlp"``: module maps
    (obs_n, x0) -> a_n; ``kind="acmpc"``: module is the cost map obs_n -> (C, c) and ``mpc`` the MPC block (see the
    module doc; it is validated by building the MPC and running the export once before the file is written)."""
    import torch

    if kind not in KINDS:
        raise ConfigError(f"unknown policy kind {kind!r} ({'|'.join(KINDS)})")
    if (kind == "acmpc") != (mpc is not None):
        raise ConfigError("an acmpc export needs an mpc block, an mlp export none")
    scripted = _trace(module, kind, obs_dim, nx, check_inputs, seed)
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
    try:
        load_policy(tmp)  # the loader's checks (MPC rebuilt, shapes, finite output) before the real name exists
    except ConfigError:
        tmp.unlink(missing_ok=True)
        raise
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
    missing = [k for k in ("kind", "task", "obs_dim", "nx", "action", "drone", "track") if k not in manifest]
    if missing:
        raise ConfigError(f"{path}: manifest lacks {', '.join(missing)}")
    if manifest["kind"] not in KINDS:
        raise ConfigError(f"{path}: unknown policy kind {manifest['kind']!r} ({'|'.join(KINDS)})")
    if manifest["kind"] == "acmpc" and not isinstance(manifest.get("mpc"), dict):
        raise ConfigError(f"{path}: AC-MPC export without its mpc block")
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
    mpc = None
    if manifest["kind"] == "acmpc":
        mpc = MPCRuntime(manifest["mpc"], drone, action, source=str(path))
        if int(manifest["nx"]) != mpc.model.nx:
            raise ConfigError(f"{path}: nx {manifest['nx']} does not match the {mpc.kind} MPC model ({mpc.model.nx})")
        ref = getattr(module, "tau_ref", None)
        if ref is None or ref.shape != mpc.tau_ref.shape or not np.allclose(ref.numpy(), mpc.tau_ref, atol=1e-6):
            raise ConfigError(f"{path}: the cost map's tau_ref buffer is missing or differs from the manifest's")
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    pol = ExportedPolicy(module, manifest, drone, track, action, sha, mpc)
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
    """Run once on a hover-like input: the shapes must fit and the output must be finite (for AC-MPC this also
    builds the native MPC core, so the first control tick does not pay for it). Leaves the policy reset."""
    x0 = np.zeros(pol.nx)
    if pol.nx >= 7:
        x0[3] = 1.0
    try:
        out = pol.step(np.zeros(pol.obs_dim), x0)
    except Exception as exc:  # a TorchScript / MPC shape error is a RuntimeError or ValueError with a long trace
        raise ConfigError(f"{path}: the policy does not run on obs ({pol.obs_dim},), x0 ({pol.nx},): "
                          f"{str(exc).splitlines()[0]}") from None
    a = out.action
    if a.shape != (4,) or not np.all(np.isfinite(a)) or out.failed:
        raise ConfigError(f"{path}: the policy returned {a!r} (MPC failed: {out.failed}) on a hover input "
                          "(expected 4 finite values)")
    pol.reset()
    pol.reset_stats()  # the smoke step does not count


def mpc_block(actor: Any) -> dict[str, Any]:
    """The manifest's ``mpc`` block from a trained ``acmpc.policy.MPCActor``."""
    import dataclasses

    m = actor.model
    return {"horizon": int(actor.N), "model": actor.kind, "integrator": m.integrator, "dt": float(m.dt),
            "settings": dataclasses.asdict(actor.mpc.settings), "cost": actor.costmap.kind, "centred": "positions",
            "warm_start": "shift", "action_map": actor.kind, "mass": float(actor.mass), "nu": int(m.nu),
            "hover_u": [float(x) for x in m.hover_u], "tau_ref": [float(x) for x in actor.costmap.tau_ref]}


def export_run(run: str | Path, out: str | Path) -> Path:
    """``quadrace export runs/NAME``: the trained actor's deterministic action (AC-MLP: traced actor; AC-MPC: traced
    cost map + MPC block) and everything flight needs, in one file."""
    import torch

    from acmpc.evaluate import load_policy as load_run  # training stack: needed to export, not to fly
    from acmpc.ppo import make_env

    cfg, agent, norm = load_run(run)
    env = make_env(cfg, num_envs=1)
    is_mpc = cfg.agent == "acmpc"
    nx = 13 if (not is_mpc or cfg.mpc_model == "rotor") else 10

    class DeployedMLP(torch.nn.Module):
        def __init__(self, actor: Any):
            super().__init__()
            self.actor = actor

        def forward(self, obs_n: Any, x0: Any) -> Any:
            return self.actor(obs_n, x0, None).mean

    obs_norm = None
    if getattr(cfg, "normalize_obs", False):
        sd = norm.state_dict()
        obs_norm = {"mean": np.asarray(sd["mean"]).tolist(), "var": np.asarray(sd["var"]).tolist(),
                    "clip": float(sd["clip"]), "eps": float(getattr(norm, "eps", 1e-8))}
    actor = agent.actor
    module = costmap_module(actor.costmap) if is_mpc else DeployedMLP(actor)
    return write_policy(out, module, task=env.track.task, obs_dim=env.obs_dim, nx=nx,
                        drone=env.drone, track=env.track, action_low=env.action_low, action_high=env.action_high,
                        action_centre=env.hover_action, obs_norm=obs_norm, kind="acmpc" if is_mpc else "mlp",
                        mpc=mpc_block(actor) if is_mpc else None, source={"run": str(run), "agent": cfg.agent})
