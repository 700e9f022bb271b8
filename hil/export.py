"""Policy export for flight, and its loader (needs torch + quadrace and the actor classes of ``acmpc.policy`` /
``acmpc.costmap``, and for AC-MPC the MPC layer ``acmpc.dynamics`` / ``acmpc.solver``; not the PPO training stack).

File: data only, ``hil/policy_file.py`` (a zip of ``manifest.json`` + ``.npy`` weights, sealed by a sha256). The
network is rebuilt from the manifest's ``network`` block by quadrace's own classes, never unpickled or traced:
    "mlp"    network {"type": "mlp_actor", "obs_dim", "hidden", "squash"} = ``acmpc.policy.MLPActor``:
             obs_n (1, obs_dim) -> mean a_n (1, 4) in [-1, 1] (the deterministic action)
    "acmpc"  network {"type": "costmap", "obs_dim", "n_tau", "horizon", "cost", "hidden", "q_min", "q_max",
             "p_max"} = ``acmpc.costmap.CostMap``: obs_n -> (C, c) (C (N, 1, nt) diagonal or (N, 1, nt, nt),
             c (N, 1, nt)); the iLQR is rebuilt from the ``mpc`` block and the drone, and run with a warm start
             (the previous solution shifted by one stage, hover after ``reset``), exactly as the trainer's rollout.
Manifest:
    schema, sha256   3; the seal (policy_file.seal) over everything else and the weights
    kind, task       "mlp" | "acmpc";  a ``quadrace.tasks`` name (which observation to build)
    obs_dim, nx      input sizes; obs_dim = the task's; nx = 13 (p, q, v, omega: rotor, ctbr_loop) or 10 (ctbr)
    obs_norm         {"mean": [obs_dim], "var": [obs_dim], "clip": c, "eps": e} or null
    action           {"low": [4], "high": [4], "centre": [4]} piecewise-linear a_n -> [c, wx, wy, wz]; within the
                     drone's limits (0 <= c <= accel_max, |rates| <= rate_limits)
    network          see above; its arrays' names and shapes must be exactly the rebuilt module's
    mpc              null (mlp) or {"horizon", "model" (rotor|ctbr|ctbr_loop), "integrator" (rk4|euler), "dt" (s, = the
                     flight's control period), "settings" (``MPCSettings`` fields, ranges checked), "cost",
                     "centred": "positions" (x0[:3] zeroed), "warm_start": "shift", "action_map" (= model, or
                     "rotor+rate_loop_inverse" with "rate_lead" [3]: acmpc.policy.mpc_action), "mass",
                     "nu", "tau_ref" (the cost map's reference), and for ctbr_loop "rate_gain" [3] (1/s, = the
                     drone's: the model's rate loop)}
    drone            DroneParams.to_dict(); track: the track as a ``track_from_dict`` mapping
    source           {"run": ..., "created": ...}
Schema history: 1 = one traced graph; 2 = TorchScript cost map + MPC block; 3 = data only (no TorchScript).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
from pathlib import Path
from typing import Any

import numpy as np

from acmpc.mpc_models import ACTOR_MODELS, model_row, state_sizes
from hil.exported_policy import KINDS, ExportedPolicy, MPCRuntime, PolicyOutput
from hil.policy_file import SCHEMA_VERSION, read_manifest, read_policy_file, write_policy_file
from quadrace import ConfigError
from quadrace.drone import DroneParams, drone_from_dict
from quadrace.track import Track, track_from_dict, track_to_dict

__all__ = ["SCHEMA_VERSION", "ExportedPolicy", "MPCRuntime", "PolicyOutput", "export_run", "load_policy",
           "read_manifest", "track_to_dict", "write_policy"]

# ---------------------------------------------------------------------------------------------- networks
NETWORK_KEYS = {"mlp_actor": ("obs_dim", "hidden", "squash"),
                "costmap": ("obs_dim", "n_tau", "horizon", "cost", "hidden", "q_min", "q_max", "p_max")}


MAX_WIDTH, MAX_DEPTH, MAX_PARAMS = 4096, 16, 2**25  # a network file cannot ask for more (build time, memory)


def network_spec(actor: Any) -> dict[str, Any]:
    """The manifest's ``network`` block of a trained actor (MLPActor, or MPCActor's cost map)."""
    if hasattr(actor, "costmap"):
        cm = actor.costmap
        hidden = [m.out_features for m in cm.net if hasattr(m, "out_features")][:-1]
        return {"type": "costmap", "obs_dim": int(cm.net[0].in_features), "n_tau": int(cm.n), "horizon": int(cm.N),
                "cost": cm.kind, "hidden": hidden, "q_min": float(math.exp(cm.log_q_min)),
                "q_max": float(math.exp(cm.log_q_max)), "p_max": float(cm.p_max)}
    hidden = [m.out_features for m in actor.net if hasattr(m, "out_features")][:-1]
    return {"type": "mlp_actor", "obs_dim": int(actor.net[0].in_features), "hidden": hidden, "squash": actor.squash}


def build_network(spec: Any, manifest: dict[str, Any], source: str) -> Any:
    """Rebuild the network from its ``network`` block with quadrace's own classes (nothing from the file runs)."""
    from acmpc.costmap import CostMap
    from acmpc.distributions import SQUASHES
    from acmpc.policy import MLPActor

    kind = {"mlp": "mlp_actor", "acmpc": "costmap"}[manifest["kind"]]
    if not isinstance(spec, dict) or spec.get("type") != kind or set(spec) != {"type", *NETWORK_KEYS[kind]}:
        raise ConfigError(f"{source}: network block must be {{type: {kind}, {', '.join(NETWORK_KEYS[kind])}}}, "
                          f"got {spec!r}")
    hidden = spec["hidden"]
    if not isinstance(hidden, list) or not hidden or any(isinstance(h, bool) or not isinstance(h, int)
                                                         or not 1 <= h <= MAX_WIDTH for h in hidden):
        raise ConfigError(f"{source}: network.hidden must be 1-{MAX_WIDTH} units per layer, got {hidden!r}")
    if len(hidden) > MAX_DEPTH:
        raise ConfigError(f"{source}: network.hidden has {len(hidden)} layers (at most {MAX_DEPTH})")
    params = sum(a * b for a, b in zip(hidden[:-1], hidden[1:], strict=True))
    if params > MAX_PARAMS:
        raise ConfigError(f"{source}: network.hidden {hidden} has {params / 1e6:.0f} M weights between hidden "
                          f"layers (at most {MAX_PARAMS / 1e6:.0f} M)")
    if spec["obs_dim"] != manifest["obs_dim"]:
        raise ConfigError(f"{source}: network.obs_dim {spec['obs_dim']} != obs_dim {manifest['obs_dim']}")
    if kind == "mlp_actor":
        if spec["squash"] not in SQUASHES:
            raise ConfigError(f"{source}: network.squash must be one of {SQUASHES}, got {spec['squash']!r}")
        return MLPActor(spec["obs_dim"], hidden, spec["squash"]).eval()
    mpc = manifest["mpc"]
    if spec["horizon"] != mpc.get("horizon") or spec["cost"] not in ("diag", "cholesky", "full"):
        raise ConfigError(f"{source}: network horizon/cost {spec['horizon']!r}/{spec['cost']!r} do not match the "
                          f"MPC block (horizon {mpc.get('horizon')!r}; cost diag|cholesky|full)")
    for key in ("q_min", "q_max", "p_max"):
        if not isinstance(spec[key], (int, float)) or not (math.isfinite(spec[key]) and spec[key] > 0):
            raise ConfigError(f"{source}: network.{key} must be a positive number, got {spec[key]!r}")
    if not spec["q_min"] < spec["q_max"]:
        raise ConfigError(f"{source}: network.q_min must be < q_max")
    return CostMap(spec["obs_dim"], spec["n_tau"], spec["horizon"], spec["cost"], hidden, spec["q_min"],
                   spec["q_max"], spec["p_max"], tau_ref=np.asarray(mpc["tau_ref"], dtype=np.float32)).eval()


def _load_weights(module: Any, weights: dict[str, np.ndarray], source: str) -> None:
    import torch

    want = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in weights.items()}
    if want != got:
        missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
        wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])
        raise ConfigError(f"{source}: weights do not fit the network (missing {missing}, unexpected {extra}, "
                          f"wrong shape {wrong})")
    if not all(np.all(np.isfinite(a)) for a in weights.values()):
        raise ConfigError(f"{source}: weights contain NaN/inf")
    module.load_state_dict({k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in weights.items()})


# ---------------------------------------------------------------------------------------------- write
def write_policy(path: str | Path, network: dict[str, Any], state: dict[str, Any], *, task: str, obs_dim: int,
                 nx: int, drone: DroneParams, track: Track, action_low: np.ndarray, action_high: np.ndarray,
                 action_centre: np.ndarray, obs_norm: dict[str, Any] | None = None, kind: str = "mlp",
                 mpc: dict[str, Any] | None = None, source: dict[str, Any] | None = None) -> Path:
    """Write the export: ``network`` block + ``state`` (the module's state dict, tensors or arrays) + manifest.
    Checked by loading it back (network rebuilt, MPC built, one finite step) before the real name exists."""
    if kind not in KINDS:
        raise ConfigError(f"unknown policy kind {kind!r} ({'|'.join(KINDS)})")
    if (kind == "acmpc") != (mpc is not None):
        raise ConfigError("an acmpc export needs an mpc block, an mlp export none")
    manifest = {
        "kind": kind, "task": task, "obs_dim": int(obs_dim), "nx": int(nx), "obs_norm": obs_norm,
        "action": {"low": list(map(float, action_low)), "high": list(map(float, action_high)),
                   "centre": list(map(float, action_centre))},
        "network": network, "mpc": mpc, "drone": drone.to_dict(), "drone_name": drone.name,
        "track": track_to_dict(track),
        "source": {**(source or {}), "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")},
    }
    weights = {k: np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v, dtype=np.float32)
               for k, v in state.items()}
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"export path {str(path)!r} is a folder; name the file, e.g. {(path / 'policy.qpol')}")
    tmp = path.with_name(f"{path.stem}.check{path.suffix}")
    try:
        write_policy_file(tmp, manifest, weights)
        load_policy(tmp)
        tmp.replace(path)  # atomic: a crash mid-write never leaves a half file under the real name
    except BaseException:
        tmp.unlink(missing_ok=True)  # no stray check file beside a refused or failed export
        raise
    return path


# ---------------------------------------------------------------------------------------------- read
def _validate(manifest: dict[str, Any], drone: DroneParams, track: Track, source: str) -> None:
    """Every field the runtime uses, checked against what it will do with it."""
    from quadrace.tasks import TASKS

    missing = [k for k in ("kind", "task", "obs_dim", "nx", "action", "drone", "track", "network")
               if k not in manifest]
    if missing:
        raise ConfigError(f"{source}: manifest lacks {', '.join(missing)}")
    if manifest["kind"] not in KINDS:
        raise ConfigError(f"{source}: unknown policy kind {manifest['kind']!r} ({'|'.join(KINDS)})")
    if manifest["kind"] == "acmpc" and not isinstance(manifest.get("mpc"), dict):
        raise ConfigError(f"{source}: AC-MPC export without its mpc block")
    task = manifest["task"]
    if not isinstance(task, str) or task not in TASKS:
        raise ConfigError(f"{source}: task {task!r} is not one of {', '.join(TASKS)}")
    if task != track.task:
        raise ConfigError(f"{source}: task {task!r} does not match the manifest track's task {track.task!r}")
    if manifest["obs_dim"] != TASKS[task].obs_dim:
        raise ConfigError(f"{source}: obs_dim {manifest['obs_dim']!r} is not the {task} observation's "
                          f"{TASKS[task].obs_dim}")
    sizes = state_sizes(ACTOR_MODELS)
    if manifest["nx"] not in sizes:
        raise ConfigError(f"{source}: nx {manifest['nx']!r} must be one of the MPC models' state sizes: "
                          + ", ".join(f"{nx} ({', '.join(names)})" for nx, names in sizes.items()))
    a = manifest["action"]
    try:
        low, high, centre = (np.asarray(a[k], dtype=float) for k in ("low", "high", "centre"))
    except (KeyError, TypeError, ValueError):
        raise ConfigError(f"{source}: action must have low/high/centre of 4 numbers, got {a!r}") from None
    limit_hi = np.array([drone.accel_max, *drone.rate_limits]) * (1 + 1e-6)
    if any(v.shape != (4,) or not np.all(np.isfinite(v)) for v in (low, high, centre)) \
            or not (np.all(low <= centre) and np.all(centre < high)) or low[0] < 0 \
            or np.any(high > limit_hi) or np.any(low[1:] < -limit_hi[1:]):
        raise ConfigError(f"{source}: action bounds must be 4 finite values with low <= centre < high within the "
                          f"drone's limits (0 <= c <= {drone.accel_max:.2f} m/s^2, |rates| <= "
                          f"{drone.rate_limits.tolist()} rad/s), got {a}")
    n = manifest.get("obs_norm")
    if n is not None:
        try:
            mean, var = np.asarray(n["mean"], dtype=float), np.asarray(n["var"], dtype=float)
            clip, eps = float(n["clip"]), float(n.get("eps", 1e-8))
        except (KeyError, TypeError, ValueError):
            raise ConfigError(f"{source}: obs_norm must be {{mean, var, clip, eps}}") from None
        if mean.shape != (manifest["obs_dim"],) or var.shape != mean.shape or not np.all(np.isfinite(mean)) \
                or not np.all(np.isfinite(var)) or np.any(var < 0) or not (0 < clip < 1e6) or not (0 < eps < 1):
            raise ConfigError(f"{source}: obs_norm needs mean/var of {manifest['obs_dim']} finite values, "
                              "var >= 0, 0 < clip, 0 < eps < 1")


def load_policy(path: str | Path, expect_drone: DroneParams | None = None,
                control_dt: float | None = None) -> ExportedPolicy:
    """Load and check an export. ``expect_drone``: refuse a policy trained for other drone parameters;
    ``control_dt``: refuse an AC-MPC whose model step differs from the flight's control period."""
    from acmpc.normalizer import RunningMeanStd
    from acmpc.policy import ActionScale

    path = Path(path)
    manifest, weights = read_policy_file(path)  # the seal is verified here
    src = str(path)
    drone = drone_from_dict(manifest.get("drone"), source=f"{path}:drone")
    track = track_from_dict(manifest.get("track"), source=f"{path}:track")
    _validate(manifest, drone, track, src)
    if expect_drone is not None:
        diff = _param_diff(expect_drone.to_dict(), drone.to_dict())
        if diff:
            raise ConfigError(f"{path}: policy was trained for drone '{drone.name}' whose {', '.join(diff)} differ "
                              f"from the drone flown ('{expect_drone.name}')")
    a = manifest["action"]
    action = ActionScale(np.asarray(a["low"], float), np.asarray(a["high"], float), np.asarray(a["centre"], float))
    mpc = None
    if manifest["kind"] == "acmpc":
        mpc = MPCRuntime(manifest["mpc"], drone, action, source=src)
        if int(manifest["nx"]) != mpc.model.nx:
            raise ConfigError(f"{path}: nx {manifest['nx']} does not match the {mpc.kind} MPC model ({mpc.model.nx})")
        if control_dt is not None and abs(mpc.dt - control_dt) > 1e-9:
            raise ConfigError(f"{path}: the MPC was trained with a {mpc.dt} s step; this flight runs at "
                              f"{control_dt} s")
    module = build_network(manifest["network"], manifest, src)
    _load_weights(module, weights, src)
    norm = None
    if manifest.get("obs_norm"):
        n = manifest["obs_norm"]
        norm = RunningMeanStd((manifest["obs_dim"],), clip=float(n["clip"]), eps=float(n.get("eps", 1e-8)))
        norm.mean, norm.var = np.asarray(n["mean"], dtype=float), np.asarray(n["var"], dtype=float)
    pol = ExportedPolicy(module, manifest, drone, track, action, str(manifest["sha256"]), mpc, norm)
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
        if not same and key != "name" and prefix + key not in NOT_AIRFRAME:
            out.append(prefix + key)
    return out


#: drone-file fields that describe the simulated flight stack, not the airframe a policy was trained for: a
#: policy flown on the same airframe with another latency setting is the same policy (the manifest keeps its own)
NOT_AIRFRAME = {"aero.latency", "source"}


def _smoke(pol: ExportedPolicy, path: Path) -> None:
    """Run once on a hover-like input: the shapes must fit and the output must be finite (for AC-MPC this also
    builds the native MPC core, so the first control tick does not pay for it). Leaves the policy reset."""
    x0 = np.zeros(pol.nx)
    if pol.nx >= 7:
        x0[3] = 1.0
    try:
        out = pol.step(np.zeros(pol.obs_dim), x0)
    except Exception as exc:  # a shape error in the network or the MPC is a RuntimeError / ValueError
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

    m = actor.model
    return {"horizon": int(actor.N), "model": actor.kind, "integrator": m.integrator, "dt": float(m.dt),
            "settings": dataclasses.asdict(actor.mpc.settings), "cost": actor.costmap.kind, "centred": "positions",
            "warm_start": "shift", "action_map": actor.kind if getattr(actor, "rate_lead", None) is None
            else f"{actor.kind}+{actor.rate_map}", "mass": float(actor.mass), "nu": int(m.nu),
            "hover_u": [float(x) for x in m.hover_u], "tau_ref": [float(x) for x in actor.costmap.tau_ref],
            **({} if getattr(actor, "rate_lead", None) is None
               else {"rate_lead": [float(v) for v in actor.rate_lead]}),
            **({"rate_gain": [float(v) for v in m.params.rate_gain]} if "rate_gain" in model_row(actor.kind).params
               else {})}


def export_run(run: str | Path, out: str | Path) -> Path:
    """``quadrace export runs/NAME``: the trained actor (AC-MLP: the actor network; AC-MPC: the cost map + the MPC
    block) and everything flight needs, in one data-only file."""
    from acmpc.build import load_run, make_env  # the actor and its env, not the PPO trainer
    from acmpc.policy import state_size

    cfg, agent, norm = load_run(run)
    env = make_env(cfg, num_envs=1)
    is_mpc = cfg.agent == "acmpc"
    nx = state_size(agent.actor)
    obs_norm = None
    if getattr(cfg, "normalize_obs", False):
        sd = norm.state_dict()
        obs_norm = {"mean": np.asarray(sd["mean"]).tolist(), "var": np.asarray(sd["var"]).tolist(),
                    "clip": float(sd["clip"]), "eps": float(getattr(norm, "eps", 1e-8))}
    actor = agent.actor
    module = actor.costmap if is_mpc else actor
    state = {k: v for k, v in module.state_dict().items()}
    return write_policy(out, network_spec(actor), state, task=env.track.task, obs_dim=env.obs_dim, nx=nx,
                        drone=env.drone, track=env.track, action_low=env.action_low, action_high=env.action_high,
                        action_centre=env.hover_action, obs_norm=obs_norm, kind="acmpc" if is_mpc else "mlp",
                        mpc=mpc_block(actor) if is_mpc else None, source={"run": str(run), "agent": cfg.agent})
