"""A Stable-Baselines3 model (``model.save("model.zip")``) behind the one controller contract
(``quadrace.controller``), so ``quadrace eval --sb3 model.zip`` scores it with the one episode loop
(``acmpc.evaluate.fly_episodes``), the same starts (chunk k: seed + k), world and metrics as our own policies.

    quadrace eval --sb3 model.zip --track hover [--sb3-normalize vecnormalize.pkl] [--model nominal]
    quadrace eval model.zip --track hover          # the same: a run argument ending in .zip

Only the policy is rebuilt (its class, spaces and kwargs from the zip's ``data``, its weights from ``policy.pth``):
any SB3 algorithm whose policy is feed-forward (PPO, A2C, SAC, TD3, DDPG) works without naming the algorithm, and
no optimizer or replay buffer is loaded. It flies its deterministic action (``policy.predict(obs,
deterministic=True)``: the mean, clipped to its action space). The model's action space says what the action
means: Box [-1, 1]^4 is the normalized space (0 = hover, ``quadrace.action_map``: what the gymnasium ids and
``quadrace.sb3_vec_env`` give a learner by default), the env's physical bounds are physical units. Observations:
the env's (obs_dim,) vector, normalized by a ``VecNormalize`` statistics file when one is given (SB3's
``VecNormalize.save``), as in training.

A zip (and a VecNormalize pickle) can run code when loaded, as any pickle: load only files you trust.
Needs the optional ``stable-baselines3`` package (``pip install 'quadrace[sb3]'``).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from quadrace import ConfigError
from quadrace.extras import import_extra


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def load_sb3_policy(path: str | Path):
    """The policy (``stable_baselines3.common.policies.BasePolicy``, eval mode, CPU) of an SB3 model zip; a file
    that is missing or not such a zip is a one-line ``ConfigError`` naming it."""
    save_util = import_extra("stable_baselines3.common.save_util", "evaluating a Stable-Baselines3 model")
    src = Path(path)
    if not src.is_file():
        raise ConfigError(f"{src}: no such Stable-Baselines3 model file")
    try:
        data, params, _ = save_util.load_from_zip_file(src, device="cpu")
    except Exception as exc:  # noqa: BLE001 - whatever the loader hit (zip, JSON, pickle, torch), one line
        raise ConfigError(f"{src}: not a Stable-Baselines3 model .zip ({_first_line(exc)})") from None
    if not data or "policy_class" not in data or "policy" not in params:
        raise ConfigError(f"{src}: not a Stable-Baselines3 model .zip (no policy class or policy weights in it)")
    kwargs = dict(data.get("policy_kwargs") or {})
    kwargs.pop("device", None)  # as SB3's own load: the device is ours (CPU)
    try:
        policy = data["policy_class"](data["observation_space"], data["action_space"], lambda _: 0.0, **kwargs)
        policy.load_state_dict(params["policy"])
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(f"{src}: its policy could not be rebuilt ({_first_line(exc)})") from None
    policy.set_training_mode(False)
    return policy


def load_vecnormalize(path: str | Path):
    """A ``VecNormalize`` saved by SB3 (``VecNormalize.save``), frozen (no statistics updates): its
    ``normalize_obs`` is what the policy saw in training."""
    import_extra("stable_baselines3", "evaluating a Stable-Baselines3 model")
    src = Path(path)
    try:
        with open(src, "rb") as f:
            vn = pickle.load(f)  # noqa: S301 - SB3's own format (VecNormalize.load unpickles the same way)
    except Exception as exc:  # noqa: BLE001
        raise ConfigError(f"{src}: not a VecNormalize statistics file ({_first_line(exc)})") from None
    if not hasattr(vn, "normalize_obs") or not hasattr(vn, "obs_rms"):
        raise ConfigError(f"{src}: not a VecNormalize statistics file (a {type(vn).__name__})")
    vn.training = False
    return vn


class SB3Controller:
    """An SB3 model's deterministic policy flying B drones at once (a ``quadrace.controller.Controller``): the task
    observation (B, obs_dim) of the states -> (B, 4) physical commands [c (m/s^2), wx, wy, wz (rad/s)]."""

    name = "sb3"
    inputs = ("obs",)
    control_dt = None  # a zip does not say at which period it was trained

    def __init__(self, path: str | Path, vecnormalize: str | Path | None = None):
        self.sb3_model = str(path)
        self.policy = load_sb3_policy(path)
        self.vecnormalize = None if vecnormalize is None else load_vecnormalize(vecnormalize)
        self.sb3_normalize = None if vecnormalize is None else str(vecnormalize)
        self.failures = 0  # no solver inside: never fails (the harness's contract counts MPC failures)
        self.world = None
        box = self.policy.action_space
        if getattr(box, "shape", None) != (4,):
            raise ConfigError(f"{path}: its action space is {box}, quadrace's is a Box of 4 ([c, wx, wy, wz])")
        self.normalized = bool(np.all(box.low == -1.0) and np.all(box.high == 1.0))

    def describe(self) -> dict[str, str | None]:
        return {"sb3_model": self.sb3_model, "sb3_normalize": self.sb3_normalize, "run": f"sb3 {self.sb3_model}"}

    def reset(self, world, num: int) -> None:
        shape = self.policy.observation_space.shape
        if shape != (world.obs_dim,):
            raise ConfigError(f"{self.sb3_model}: the model observes {shape}, track '{world.track.name}' gives "
                              f"({world.obs_dim},) (trained on another task?)")
        amap = world.action_map
        if not self.normalized:
            box = self.policy.action_space
            if not (np.allclose(box.low, amap.low) and np.allclose(box.high, amap.high)):
                raise ConfigError(f"{self.sb3_model}: its action space [{box.low}, {box.high}] is neither the "
                                  f"normalized [-1, 1] nor this drone's physical bounds [{amap.low}, "
                                  f"{amap.high}]")
        self.world = world
        self.failures = 0

    def act(self, states, active: np.ndarray | None = None) -> np.ndarray:
        assert self.world is not None, "reset(world, num) first"
        x = np.asarray(self.world.observation(states), dtype=np.float32)
        if self.vecnormalize is not None:
            x = self.vecnormalize.normalize_obs(x).astype(np.float32)
        a, _ = self.policy.predict(x, deterministic=True)  # clipped to the model's action space
        return self.world.action_map.to_physical(a) if self.normalized else np.asarray(a, dtype=np.float64)


def sb3_setup(path: str | Path, track: str | None, aero: str | None = None, start_cube: float | None = None,
              env_overrides: dict[str, Any] | None = None, vecnormalize: str | Path | None = None):
    """``quadrace eval --sb3 model.zip``: the model and the world it flies (``track``: required, a zip does not
    name its track; the nominal model unless ``aero``, as the gymnasium ids), as ``acmpc.evaluate.ControllerSetup``."""
    from acmpc.evaluate import ControllerSetup, start_cube_overrides

    if track is None:
        raise ConfigError("an SB3 model does not name its track: pass --track (e.g. --track hover)")
    ctl = SB3Controller(path, vecnormalize)
    return ControllerSetup(ctl, None, track, aero or "nominal", "4s", start_cube_overrides(env_overrides, start_cube))


def evaluate_sb3(path: str | Path, track: str, episodes: int = 64, aero: str | None = None, seed: int = 12345,
                 vecnormalize: str | Path | None = None, start_cube: float | None = None, chunk: int = 1024,
                 out: str | Path | None = None) -> dict[str, Any]:
    """The summary of ``quadrace eval --sb3 PATH --track TRACK`` (``acmpc.evaluate.evaluate_controller``)."""
    from acmpc.evaluate import evaluate_controller

    setup = sb3_setup(path, track, aero, start_cube, vecnormalize=vecnormalize)
    return evaluate_controller("sb3", track=track, episodes=episodes, aero=aero, seed=seed, chunk=chunk, out=out,
                               setup=setup)
