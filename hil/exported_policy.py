"""A loaded policy export, ready to fly: the network (rebuilt by ``hil.export.load_policy``), the observation
normalization, the action map, and for AC-MPC the iLQR rebuilt from the manifest's ``mpc`` block with the
trainer's warm start. The file format and its checks are in ``hil/export.py`` and ``hil/policy_file.py``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from quadrace import ConfigError
from quadrace.drone import DroneParams
from quadrace.track import Track

KINDS = ("mlp", "acmpc")
MPC_KEYS = ("horizon", "model", "integrator", "dt", "settings", "centred", "warm_start", "action_map", "mass",
            "nu", "tau_ref")
SETTING_RANGES = {"max_iter": (1, 1000), "tol": (0.0, 1e6), "u_tol": (0.0, 1e6), "step_tol": (0.0, 1e6),
                  "ls_decay": (0.0, 1.0),
                  "ls_max_iter": (1, 100), "reg_init": (0.0, 1e12), "reg_max": (0.0, 1e12),
                  "reg_factor": (1.0, 1e6), "qp_max_iter": (1, 1000)}


@dataclass
class PolicyOutput:
    """One deterministic policy step: ``action`` [c, wx, wy, wz] (physical) and, for AC-MPC, the solver's flags."""

    action: np.ndarray
    failed: bool = False  # MPC failure (non-finite inputs or numerical breakdown; the action is then the fallback)
    converged: bool = True
    iters: int = 0


def _three_numbers_close(value: Any, want: Any, rtol: float) -> bool:
    """A manifest entry that must be a list of 3 real numbers (no booleans) close to ``want``."""
    return (isinstance(value, list) and len(value) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            and bool(np.allclose(value, want, rtol=rtol)))


class MPCRuntime:
    """The MPC half of an AC-MPC export, rebuilt from the manifest: ``DiffMPC`` on ``make_model(model, drone)`` with
    the trained settings, a drone-centred x0 and the warm start of the trainer's rollout (previous u shifted by one
    stage; hover after ``reset``). Action mapping and normalization: ``acmpc.policy.mpc_mean`` (the actor's code)."""

    def __init__(self, mpc: dict[str, Any], drone: DroneParams, action: Any, source: str = "<policy>"):
        import torch

        from acmpc.dynamics import make_model
        from acmpc.mpc_models import ACTOR_MODELS, model_row
        from acmpc.solver import DiffMPC, MPCSettings

        missing = [k for k in MPC_KEYS if k not in mpc]
        if missing:
            raise ConfigError(f"{source}: AC-MPC manifest lacks mpc.{', mpc.'.join(missing)}")
        if mpc["model"] not in ACTOR_MODELS or mpc["action_map"] not in (
                mpc["model"], "rotor+rate_loop_inverse" if mpc["model"] == "rotor" else None):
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
        for key, value in mpc["settings"].items():
            lo, hi = SETTING_RANGES.get(key, (None, None))
            if lo is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi \
                    or (isinstance(lo, int) and not isinstance(value, int)):
                raise ConfigError(f"{source}: mpc.settings.{key} = {value!r} is outside [{lo}, {hi}]")
        dt = mpc["dt"]
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0.0 < dt <= 0.1:
            raise ConfigError(f"{source}: mpc.dt = {dt!r} s must be in (0, 0.1]")
        if not isinstance(mpc["mass"], (int, float)) or not np.isclose(float(mpc["mass"]), drone.mass, rtol=1e-9):
            raise ConfigError(f"{source}: mpc.mass {mpc['mass']} differs from the manifest drone's {drone.mass}")
        self.dt = float(dt)
        self.model = make_model(mpc["model"], drone, dt=self.dt, integrator=mpc["integrator"])
        if int(mpc["nu"]) != self.model.nu:
            raise ConfigError(f"{source}: mpc.nu {mpc['nu']} does not match the {mpc['model']} model ({self.model.nu})")
        self.settings = MPCSettings(**mpc["settings"])
        self.mpc = DiffMPC(self.model, horizon=h, settings=self.settings)
        self.kind, self.N, self.mass = mpc["model"], h, float(mpc["mass"])
        self.scale = action
        self.tau_ref = np.asarray(mpc["tau_ref"], dtype=float)
        hover_ref = torch.cat([self.model.hover_state(1)[0], self.model.hover_u]).double().numpy()
        if self.tau_ref.shape != hover_ref.shape or not np.allclose(self.tau_ref, hover_ref, rtol=1e-5, atol=1e-6):
            raise ConfigError(f"{source}: mpc.tau_ref must be the {mpc['model']} model's hover reference "
                              f"(state, input) for this drone, {np.round(hover_ref, 4).tolist()}")
        if "rate_gain" in model_row(mpc["model"]).params:  # omega' = K (omega_cmd - omega): the drone's rate loop
            gain = mpc.get("rate_gain")
            if not _three_numbers_close(gain, drone.rate_gain, rtol=1e-9):
                raise ConfigError(f"{source}: mpc.rate_gain must be the manifest drone's rate_gain "
                                  f"{np.asarray(drone.rate_gain).tolist()} (the ctbr_loop model's), got {gain!r}")
        self.rate_lead = None
        if mpc["action_map"] == "rotor+rate_loop_inverse":  # the rate command inverts the world's P rate loop
            from quadrace.rate_controller import rate_loop_lead

            want = rate_loop_lead(drone, self.dt)
            lead = mpc.get("rate_lead")
            if not _three_numbers_close(lead, want, rtol=1e-6):
                raise ConfigError(f"{source}: mpc.rate_lead must be 1 / (1 - exp(-rate_gain dt)) of the manifest "
                                  f"drone, {np.round(want, 6).tolist()}, got {lead!r}")
            self.rate_lead = torch.as_tensor(want)
        self._hover = torch.as_tensor(np.asarray(self.model.hover_u), dtype=torch.float32).expand(h, 1, -1).clone()
        self.u_prev: Any = None

    def reset(self) -> None:
        """Forget the warm start (next solve starts from hover), as after an env reset."""
        self.u_prev = None

    def step(self, C: Any, c: Any, x0: Any) -> tuple[Any, Any]:
        """C, c from the cost map, x0 (B, nx) float32 world states (B = 1 in flight, any B in an evaluation) ->
        (a_n (B, 4), MPCSolution); shifts the warm start (per drone)."""

        from acmpc.policy import centre_state, mpc_mean, shift_warm_start

        B = x0.shape[0]
        if self.u_prev is None or self.u_prev.shape[1] != B:
            u_init = self._hover.expand(-1, B, -1).clone()
        else:
            u_init = self.u_prev
        mean, sol = mpc_mean(self.mpc, self.kind, self.mass, self.scale, C, c, centre_state(x0), u_init,
                             self.rate_lead)
        self.u_prev = shift_warm_start(sol.u)  # the trainer's rollout warm start
        return mean, sol


@dataclass
class ExportedPolicy:
    """A loaded export: ``step(obs (obs_dim,), x0 (nx,)) -> PolicyOutput`` (action [c, wx, wy, wz] in physical units
    plus the MPC flags); ``act`` returns the action only. ``stats`` counts steps, MPC failures and unconverged."""

    module: Any  # the rebuilt network (MLPActor or CostMap), eval mode
    manifest: dict[str, Any]
    drone: DroneParams
    track: Track
    action: Any  # acmpc.policy.ActionScale
    sha256: str  # the file's seal (manifest["sha256"])
    mpc: MPCRuntime | None = None
    norm: Any = None  # acmpc.normalizer.RunningMeanStd or None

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
        return obs.astype(np.float32) if self.norm is None else self.norm.normalize(obs)

    def reset(self) -> None:
        if self.mpc is not None:
            self.mpc.reset()

    def step(self, obs: np.ndarray, x0: np.ndarray) -> PolicyOutput:
        """One vehicle: obs (obs_dim,), x0 (nx,) -> its ``PolicyOutput``."""
        a, failed, converged, iters = self.step_batch(np.asarray(obs)[None], np.asarray(x0)[None])
        return PolicyOutput(a[0], failed=bool(failed[0]), converged=bool(converged[0]), iters=int(iters[0]))

    def step_batch(self, obs: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, ...]:
        """B vehicles at once (an evaluation of the export in our world): obs (B, obs_dim), x0 (B, nx) ->
        actions (B, 4) physical, failed (B,), converged (B,), iterations (B,); the MPC warm start is per vehicle
        (``reset`` puts all back to hover). Counted in ``stats`` per vehicle step."""
        import torch

        obs_t = torch.as_tensor(self.normalize(np.asarray(obs)))
        x0_t = torch.as_tensor(np.asarray(x0, dtype=np.float32))
        B = obs_t.shape[0]
        with torch.no_grad():
            if self.mpc is None:
                a = self.action.to_physical(self.module(obs_t).mean.numpy().astype(float))
                failed, converged, iters = np.zeros(B, bool), np.ones(B, bool), np.zeros(B, np.int64)
            else:
                C, c = self.module(obs_t)
                a_n, sol = self.mpc.step(C, c, x0_t)
                a = self.action.to_physical(a_n.numpy().astype(float))
                failed, converged = np.asarray(sol.failed, bool), np.asarray(sol.converged, bool)
                iters = np.asarray(sol.iters, np.int64)
        st = self.stats
        st["steps"] += B
        st["mpc_failures"] += int(failed.sum())
        st["mpc_unconverged"] += int((~converged & ~failed).sum())
        st["mpc_iters"] += int(iters.sum())
        return a, failed, converged, iters

    def act(self, obs: np.ndarray, x0: np.ndarray) -> np.ndarray:
        return self.step(obs, x0).action
