"""What a loaded checkpoint must hold before anything uses it: a wrong key, type or shape, or a NaN/inf weight, is a
``ConfigError`` naming the file and the key (``acmpc.checkpoint`` has already checked that the file is an intact
data-only archive; this checks what is inside it).

``check_policy``: what eval / export / replay need (config, agent weights, normalizer). ``check_resume``: what
``quadrace train --resume`` needs on top (counters, optimizer). ``check_like``: a saved state against the state a
freshly built trainer has (same keys, types and shapes), before it is restored.
"""

from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Any

import numpy as np
import torch

from quadrace import ConfigError

#: env / simulator state keys that states written before they existed lack (restored with their defaults)
OPTIONAL_STATE_KEYS = frozenset({"prev_action", "pending_reset", "noise_std", "pos_drift", "measured", "sim_time",
                                 "v_induced", "rate_loop", "aero_drag_lin", "aero_drag_quad", "aero_inflow_scale",
                                 "gain"})
#: mappings whose contents the restoring code takes as they come (counters: any it knows, missing ones at 0)
FREE_MAPPINGS = frozenset({"stats"})


def _fail(src: str, key: str, what: str, got: Any) -> ConfigError:
    return ConfigError(f"{src}: checkpoint key '{key}' {what}, got {got}")


def _describe(v: Any) -> str:
    if isinstance(v, (np.ndarray, torch.Tensor)):
        return f"{type(v).__name__} of shape {tuple(v.shape)} ({v.dtype})"
    text = repr(v)
    return f"{text[:60] + '...' if len(text) > 60 else text} ({type(v).__name__})"


def require_mapping(ckpt: dict[str, Any], key: str, src: str) -> dict[str, Any]:
    if key not in ckpt:
        raise ConfigError(f"{src}: checkpoint key '{key}' is missing")
    value = ckpt[key]
    if not isinstance(value, dict):
        raise _fail(src, key, "must be a mapping", _describe(value))
    return value


def _count(ckpt: dict[str, Any], key: str, src: str, required: bool = True) -> None:
    if key not in ckpt and not required:
        return
    v = ckpt.get(key)
    if key not in ckpt:
        raise ConfigError(f"{src}: checkpoint key '{key}' is missing (a non-negative integer)")
    if isinstance(v, bool) or not isinstance(v, Integral) or v < 0:
        raise _fail(src, key, "must be a non-negative integer", _describe(v))


def _finite_tensors(tree: Any, key: str, src: str) -> None:
    """Every floating tensor / array under ``tree`` finite (the first bad one named)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            _finite_tensors(v, f"{key}.{k}", src)
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            _finite_tensors(v, f"{key}.{i}", src)
    elif isinstance(tree, torch.Tensor) and tree.is_floating_point():
        bad = int((~torch.isfinite(tree)).sum())
        if bad:
            raise _fail(src, key, "holds NaN/inf weights (a diverged or damaged run: not usable)",
                        f"{bad} of {tree.numel()} values non-finite")
    elif isinstance(tree, np.ndarray) and tree.dtype.kind == "f":
        bad = int((~np.isfinite(tree)).sum())
        if bad:
            raise _fail(src, key, "holds NaN/inf values", f"{bad} of {tree.size} values non-finite")


def check_normalizer(norm: Any, src: str, obs_dim: int | None = None) -> None:
    """The running mean/std: 1-D finite ``mean`` and ``var`` (>= 0) of one length (``obs_dim`` when given),
    positive finite ``count`` and ``clip``."""
    if not isinstance(norm, dict):
        raise _fail(src, "normalizer", "must be a mapping (mean, var, count, clip)", _describe(norm))
    for name in ("mean", "var"):
        v = norm.get(name)
        if not isinstance(v, np.ndarray) or v.ndim != 1 or v.dtype.kind not in "fiu":
            raise _fail(src, f"normalizer.{name}", "must be a 1-D numeric array", _describe(v))
        if obs_dim is not None and v.shape != (obs_dim,):
            raise _fail(src, f"normalizer.{name}", f"must have the observation size ({obs_dim},)", _describe(v))
        _finite_tensors(v, f"normalizer.{name}", src)
    if norm["mean"].shape != norm["var"].shape:
        raise _fail(src, "normalizer.var", f"must have the shape of normalizer.mean {norm['mean'].shape}",
                    _describe(norm["var"]))
    if np.any(norm["var"] < 0):
        raise _fail(src, "normalizer.var", "must be >= 0 (a variance)", f"min {float(norm['var'].min())}")
    for name in ("count", "clip"):
        v = norm.get(name)
        if isinstance(v, bool) or not isinstance(v, Real) or not math.isfinite(v) or v <= 0:
            raise _fail(src, f"normalizer.{name}", "must be a positive finite number", _describe(v))


def check_policy(ckpt: dict[str, Any], src: str) -> None:
    """What a policy needs: ``config`` (a mapping), ``agent`` (named finite tensors), ``normalizer``."""
    require_mapping(ckpt, "config", src)
    agent = require_mapping(ckpt, "agent", src)
    for name, v in agent.items():
        if not isinstance(v, torch.Tensor):
            raise _fail(src, f"agent.{name}", "must be a tensor", _describe(v))
    _finite_tensors(agent, "agent", src)
    if "normalizer" not in ckpt:
        raise ConfigError(f"{src}: checkpoint key 'normalizer' is missing")
    check_normalizer(ckpt["normalizer"], src)


def check_resume(ckpt: dict[str, Any], src: str) -> None:
    """What a resume needs on top of ``check_policy``: the counters, the optimizer, the rank states' types."""
    check_policy(ckpt, src)
    _count(ckpt, "iteration", src)
    if ckpt.get("policy_only"):
        return  # a selected policy: ``acmpc.trainer_state.restore_trainer`` says why it does not resume
    _count(ckpt, "samples", src)
    for key in ("mpc_failures", "mpc_unconverged"):
        _count(ckpt, key, src, required=False)
    lap = ckpt.get("best_lap", 0.0)
    if isinstance(lap, bool) or not isinstance(lap, Real):
        raise _fail(src, "best_lap", "must be a number (NaN: no lap yet)", _describe(lap))
    opt = require_mapping(ckpt, "optimizer", src)
    if not isinstance(opt.get("state"), dict) or not isinstance(opt.get("param_groups"), list):
        raise _fail(src, "optimizer", "must be an optimizer state (state, param_groups)", _describe(opt))
    _finite_tensors(opt["state"], "optimizer.state", src)
    if "world_size" in ckpt:
        world = ckpt["world_size"]
        if isinstance(world, bool) or not isinstance(world, Integral) or world < 1:
            raise _fail(src, "world_size", "must be a positive integer", _describe(world))
        others = ckpt.get("other_ranks")
        if not isinstance(others, list) or len(others) != world - 1 or not all(isinstance(o, dict) for o in others):
            raise _fail(src, "other_ranks", f"must be a list of {world - 1} rank states (world_size {world})",
                        _describe(others))


def check_like(value: Any, template: Any, key: str, src: str) -> None:
    """``value`` (from the checkpoint) has the keys, types and shapes of ``template`` (what a freshly built trainer
    holds). Keys of ``OPTIONAL_STATE_KEYS`` may be missing; a ``None`` in the template accepts anything (the
    restoring code decides); ``noise_std`` may have fewer columns (states saved before the estimator drift)."""
    if template is None:
        return
    if isinstance(template, dict):
        if not isinstance(value, dict):
            raise _fail(src, key, "must be a mapping", _describe(value))
        if key.rsplit(".", 1)[-1] in FREE_MAPPINGS:
            return
        for k, t in template.items():
            if k not in value:
                if k in OPTIONAL_STATE_KEYS:
                    continue
                raise ConfigError(f"{src}: checkpoint key '{key}.{k}' is missing")
            check_like(value[k], t, f"{key}.{k}", src)
    elif isinstance(template, np.ndarray):
        if not isinstance(value, np.ndarray) or not np.can_cast(value.dtype, template.dtype, "same_kind"):
            raise _fail(src, key, f"must be an array like {_describe(template)}", _describe(value))
        fewer_columns = key.endswith(".noise_std") and value.ndim == template.ndim == 2
        shape_ok = (value.shape[:-1] == template.shape[:-1] and 0 < value.shape[-1] <= template.shape[-1]
                    if fewer_columns else value.shape == template.shape)
        if not shape_ok:
            raise _fail(src, key, f"must have shape {tuple(template.shape)}", _describe(value))
    elif isinstance(template, torch.Tensor):
        if not isinstance(value, torch.Tensor) or value.dtype != template.dtype or value.shape != template.shape:
            raise _fail(src, key, f"must be a {_describe(template)}", _describe(value))
    elif isinstance(template, (list, tuple)):
        if not isinstance(value, (list, tuple)) or len(value) != len(template):
            raise _fail(src, key, f"must be a list of {len(template)}", _describe(value))
        for i, (v, t) in enumerate(zip(value, template, strict=True)):
            check_like(v, t, f"{key}.{i}", src)
    elif isinstance(template, bool):
        if not isinstance(value, (bool, np.bool_)):
            raise _fail(src, key, "must be true or false", _describe(value))
    elif isinstance(template, Integral):
        if isinstance(value, bool) or not isinstance(value, Integral):
            raise _fail(src, key, "must be an integer", _describe(value))
    elif isinstance(template, Real):
        if isinstance(value, bool) or not isinstance(value, Real):
            raise _fail(src, key, "must be a number", _describe(value))
    elif isinstance(template, str) and not isinstance(value, str):
        raise _fail(src, key, "must be a string", _describe(value))
