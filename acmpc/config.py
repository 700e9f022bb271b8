"""All training hyperparameters in one dataclass; defaults are the AC-MPC paper's (Romero et al. 2024)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from acmpc.distributions import SQUASHES
from acmpc.mpc_models import ACTOR_MODELS
from quadrace import ConfigError, data_dir
from quadrace.command_support import option_field as _opt  # a field and its `quadrace train` option, in one

AGENTS = ("acmpc", "acmlp")
COSTS = ("diag", "cholesky", "full")
KL_STOPS = ("epoch", "minibatch", "rollback")
LR_SCHEDULES = ("linear", "adaptive")
MPC_MODELS = ACTOR_MODELS  # the AC-MPC actor's models (acmpc.mpc_models: the one table)
#: the checkout's top-level configs/ (user-facing, as assets/), or ``acmpc/configs`` inside an installed wheel
CONFIGS_DIR = data_dir(Path(__file__).resolve().parent, "configs", "circle_quick.yaml")


def _typed(name: str, value: Any, annotation: str, source: str) -> Any:
    """``value`` checked against a field annotation ("int", "float | None", "list[int]", ...); ints pass as floats."""
    optional = annotation.endswith("| None")
    kind = annotation.replace("| None", "").strip()

    def bad(expected: str) -> ConfigError:
        return ConfigError(f"{source}: config field '{name}' must be {expected}, got {value!r} "
                           f"({type(value).__name__})")

    if value is None:
        if optional:
            return None
        raise bad(kind)
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad("true or false")
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
    elif kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        try:
            value = float(value)
        except OverflowError:  # an integer too large for a float
            raise bad("a finite number") from None
        if not math.isfinite(value):
            raise bad("a finite number")
    elif kind == "str":
        if not isinstance(value, str):
            raise bad("a string")
    elif kind == "list[int]":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise bad("a list of integers, e.g. [256, 256]")
    return value


@dataclass
class TrainConfig:
    # --- task
    track: str = _opt("circle", "track name or YAML path")
    aero_model: str = _opt("nominal", "training simulator", choices=("nominal", "realistic"))
    drone: str = _opt("4s", "drone name (assets/drones/<name>.yaml) or path")
    start_cube: float = _opt(1.0, "side (m) of the start-position cube")
    gate_start_prob: float = _opt(0.0, "curriculum: fraction of resets started before a random gate "
                                       "(quadrace.env.EnvConfig)")
    action_rate_penalty: float = _opt(0.0, "reward -= w * |normalized change of the sampled action|^2 per step "
                                           "(0 = the paper's reward; measured: it mostly penalizes the exploration "
                                           "noise, use --smooth-coef for smoother policies, docs/training.md)")
    clearance_penalty: float = _opt(0.0, "reward -= w * max(0, clearance_margin - c) at each gate pass, c (m) the true "
                                         "crossing point's distance to the opening's edge (0 = the paper's reward; "
                                         "quadrace.tasks.racing)")
    clearance_margin: float = _opt(0.5, "m from the opening's edge a gate pass keeps free of the clearance penalty")
    randomize: str | None = _opt(None, "plant randomization profile (assets/randomization/<name>.yaml or a path), "
                                       "redrawn per drone at every reset; needs the profile's --aero-model")
    rate_loop: str = _opt("quadrace", "body-rate loop of the world: quadrace (ours: P + gyroscopic feed-forward) or "
                                      "px4 (PX4's rate controller as our SITL bridge sets it: 40 Hz gyro low-pass, "
                                      "matched P, docs/aero.md)", choices=("quadrace", "px4"))
    # --- agent
    agent: str = _opt("acmpc", "actor", choices=AGENTS)
    horizon: int = _opt(2, "MPC horizon N >= 2 (mpc.pytorch's T: N cost stages, N-1 dynamics steps)")
    mpc_model: str = _opt("rotor", "MPC dynamics", choices=MPC_MODELS)
    cost: str = _opt("diag", "cost-map parameterization", choices=COSTS)
    q_min: float = _opt(0.1, "lower bound of the cost map's Q diagonal (paper: 0.1)")
    q_max: float = _opt(1e5, "upper bound of the cost map's Q diagonal (paper: 1e5)")
    p_max: float = _opt(100.0, "linear cost term bound, p in [-p_max, p_max]")
    mpc_max_iter: int = _opt(5, "iLQR iterations per MPC solve at most")
    mpc_tol: float = _opt(1e-3, "MPC converged if the absolute projected gradient (cost per N or rad/s) is below "
                                "this, or ...")
    mpc_u_tol: float = _opt(1e-2, "... the last full Newton step moved no input more than this (N, rad/s)")
    mpc_rate_map: str = _opt("predicted", "rotor model's plan -> rate command: predicted = the MPC's omega one step "
                                          "ahead; rate_loop_inverse = the command that makes the world's P rate loop "
                                          "reach it in one step (quadrace.rate_controller.rate_loop_lead)",
                             choices=("predicted", "rate_loop_inverse"))
    hidden: list[int] = _opt([512, 512], "hidden layer sizes of actor and critic, e.g. 512,512")
    init_log_std: float | None = _opt(None, "initial log-std per axis of the pre-squash Gaussian (unset: -1.2 "
                                            "for acmpc, 0.0 for acmlp)")
    squash: str | None = _opt(None, "action distribution (acmpc/distributions.py; unset: tanh_clip for acmpc, a "
                                    "Gaussian squashed to +-1.1 and clipped; tanh for acmlp, a squashed Gaussian)",
                              choices=SQUASHES)
    # --- PPO (paper values)
    gamma: float = _opt(0.98, "discount")
    gae_lambda: float = _opt(0.95, "GAE lambda")
    n_steps: int = _opt(250, "steps per drone per iteration")
    minibatch_size: int = _opt(25_000, "minibatch size (samples)", flag="--minibatch")
    epochs: int = _opt(10, "epochs per iteration")
    clip: float = _opt(0.2, "PPO ratio clip")
    lr: float = _opt(3e-4, "initial learning rate, annealed linearly to --lr-final ...")
    lr_final: float = _opt(1e-5, "final learning rate ...")
    lr_anneal_samples: int | None = _opt(20_000_000, "... over this many samples (unset in YAML as null: over the "
                                                     "configured run)")
    lr_schedule: str = _opt("linear", "'linear' (the paper's: lr to lr_final over lr_anneal_samples) or 'adaptive' "
                                      "(rsl_rl's KL-adaptive LR: before each gradient step after an update's first, "
                                      "LR / 1.5 when the minibatch's KL > 2 desired_kl, x 1.5 when < desired_kl / 2, "
                                      "within [1e-5, 1e-2], carried over iterations from lr)", choices=LR_SCHEDULES)
    desired_kl: float = _opt(0.01, "the KL per step the adaptive LR holds (rsl_rl's default 0.01)")
    ent_coef: float = _opt(0.001, "entropy bonus coefficient")
    vf_coef: float = _opt(0.5, "value-loss coefficient")
    max_grad_norm: float = _opt(0.5, "gradient-norm clip")
    target_kl: float | None = _opt(None, "stop an iteration's epochs once one epoch's mean approximate KL (over all "
                                         "ranks) exceeds this, as CleanRL / SB3's target_kl (unset: all epochs, the "
                                         "paper's PPO; measured without it: late collapses with KL 1-10 on SplitS)")
    kl_stop: str = _opt("epoch", "where target_kl is checked: 'epoch' (after each epoch, its mean KL; CleanRL) or "
                                 "'minibatch' (before each gradient step, that minibatch's KL of the current policy; "
                                 "SB3, without its 1.5x factor) or 'rollback' (as minibatch, and the step that "
                                 "took the policy past target_kl is undone, so the update returns a policy within "
                                 "it; the update's last step is checked too)", choices=KL_STOPS)
    smooth_coef: float = _opt(0.0, "temporal action smoothness in the actor loss (CAPS, Mysore et al. 2021): loss "
                                   "+= w * mean |mu(o_t) - mu(o_t+1)|^2 over consecutive steps of one episode, on the "
                                   "deterministic normalized action (0 = off; acmpc/action_smoothness.py)")
    normalize_obs: bool = _opt(False, "running mean/std observation normalization (off: it stalled racing, "
                                      "docs/training.md)")
    # --- MPVE
    mpve: bool = _opt(False, "model-predictive value expansion in the critic loss")
    mpve_weight: float = _opt(1.0, "weight of the MPVE term")
    # --- run
    drones: int = _opt(100, "parallel drones (with --nproc: the total over the ranks)")
    total_samples: int = _opt(5_000_000, "total environment samples", flag="--samples")
    iterations: int | None = _opt(None, "PPO iterations (overrides --samples)")
    seed: int = _opt(0, "seed of networks, env and sampling")
    checkpoint_every: int = _opt(5, "iterations between checkpoints")
    # torch intra-op threads. 1 by default: small MLP updates barely gain from a second thread, and two
    # multi-threaded processes on a shared 2-core machine ran 25x slower (docs/training.md); 0 = torch default
    threads: int = _opt(1, "torch intra-op threads; 0 = torch default (all cores: faster on an idle machine, "
                           "collapses on a shared one)")
    eval_episodes: int = _opt(64, "episodes of the final eval; 0 = skip")
    select_every: int = _opt(0, "iterations between evals on the training world that keep the best policy so far "
                                "as RUN/best (success, then lap; acmpc/checkpoint_selection.py); 0 = off")
    select_episodes: int = _opt(64, "starts (and randomized plants) of each selection eval")

    @property
    def log_std_init(self) -> float:
        if self.init_log_std is not None:
            return self.init_log_std
        return -1.2 if self.agent == "acmpc" else 0.0

    @property
    def action_squash(self) -> str:
        """The action distribution used (``squash``, or the agent's default when unset). AC-MPC: ``tanh_clip``,
        whose location for an MPC action on its box bound is finite: with ``tanh`` (atanh of that action) a small
        move of an MPC input onto its bound is a move of many sigma of the location, which blows the PPO ratio up
        (docs/training.md, "The action distribution")."""
        if self.squash is not None:
            return self.squash
        return "tanh_clip" if self.agent == "acmpc" else "tanh"

    @property
    def samples_per_iteration(self) -> int:
        return self.n_steps * self.drones

    def learning_rate(self, samples: int, iteration: int) -> float:
        """LR of the update after ``samples`` environment samples (``iteration`` completed iterations): linear
        from ``lr`` to ``lr_final`` over ``lr_anneal_samples`` (then constant), so a run's LR at a given sample
        count does not depend on how long it was configured to run, and a resumed, extended run continues it.
        ``lr_anneal_samples: null`` anneals over the configured iterations instead (the schedule before)."""
        if self.lr_anneal_samples is None:
            frac = iteration / max(1, self.num_iterations)
        else:
            frac = min(1.0, samples / self.lr_anneal_samples)
        return self.lr + frac * (self.lr_final - self.lr)

    @property
    def num_iterations(self) -> int:
        if self.iterations is not None:
            return self.iterations
        return max(1, self.total_samples // self.samples_per_iteration)

    def validate(self) -> TrainConfig:
        def bad(name: str, value: Any, why: str) -> ConfigError:
            return ConfigError(f"config field '{name}': {why}, got {value!r}")

        if self.agent not in AGENTS:
            raise bad("agent", self.agent, f"must be one of {', '.join(AGENTS)}")
        if self.cost not in COSTS:
            raise bad("cost", self.cost, f"must be one of {', '.join(COSTS)}")
        if self.squash is not None and self.squash not in SQUASHES:
            raise bad("squash", self.squash, f"must be one of {', '.join(SQUASHES)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise bad("lr_schedule", self.lr_schedule, f"must be one of {', '.join(LR_SCHEDULES)}")
        if not (math.isfinite(self.desired_kl) and self.desired_kl > 0):
            raise bad("desired_kl", self.desired_kl, "must be a finite number > 0")
        if self.kl_stop not in KL_STOPS:
            raise bad("kl_stop", self.kl_stop, f"must be one of {', '.join(KL_STOPS)}")
        if self.mpc_model not in MPC_MODELS:
            raise bad("mpc_model", self.mpc_model, f"must be one of {', '.join(MPC_MODELS)}")
        if self.rate_loop not in ("quadrace", "px4"):
            raise bad("rate_loop", self.rate_loop, "must be quadrace or px4")
        if self.aero_model not in ("nominal", "realistic"):
            raise bad("aero_model", self.aero_model, "must be nominal or realistic")
        if self.horizon < 2:
            raise bad("horizon", self.horizon, "must be >= 2 (N cost stages, N-1 dynamics steps)")
        for name in ("drones", "n_steps", "minibatch_size", "epochs"):
            if getattr(self, name) < 1:
                raise bad(name, getattr(self, name), "must be >= 1")
        if not 0 < self.q_min < self.q_max:
            raise bad("q_min/q_max", (self.q_min, self.q_max), "need 0 < q_min < q_max")
        if not 0.0 <= self.gae_lambda <= 1.0:
            raise bad("gae_lambda", self.gae_lambda, "must be in [0, 1]")
        if not 0.0 < self.gamma <= 1.0:
            raise bad("gamma", self.gamma, "must be in (0, 1]")
        if not 0.0 <= self.gate_start_prob <= 1.0:
            raise bad("gate_start_prob", self.gate_start_prob, "must be in [0, 1]")
        if self.lr_anneal_samples is not None and self.lr_anneal_samples < 1:
            raise bad("lr_anneal_samples", self.lr_anneal_samples, "must be >= 1 or null")
        if self.iterations is not None and self.iterations < 1:
            raise bad("iterations", self.iterations, "must be >= 1")
        for name in ("total_samples", "checkpoint_every", "mpc_max_iter"):
            if getattr(self, name) < 1:
                raise bad(name, getattr(self, name), "must be >= 1")
        if self.select_episodes < 1:
            raise bad("select_episodes", self.select_episodes, "must be >= 1")
        for name in ("seed", "threads", "eval_episodes", "select_every"):
            if getattr(self, name) < 0:
                raise bad(name, getattr(self, name), "must be >= 0")
        # sizes a 2-core laptop to a large server can hold: beyond them a typo, not a run (memory, BLAS aborts)
        for name, most in (("drones", 65536), ("n_steps", 100_000), ("threads", 1024), ("seed", 2**32 - 1),
                           ("eval_episodes", 1_000_000), ("epochs", 10_000), ("horizon", 1000),
                           ("minibatch_size", 50_000_000), ("mpc_max_iter", 10_000), ("iterations", 10**7),
                           ("total_samples", 10**13), ("lr_anneal_samples", 10**13), ("checkpoint_every", 10**7),
                           ("select_every", 10**7), ("select_episodes", 1_000_000)):
            v = getattr(self, name)
            if v is not None and v > most:
                raise bad(name, v, f"must be <= {most:,}")
        # numbers beyond these are a typo (a 60-digit integer, a unit slip), never a setting
        for name, most in (("start_cube", 1000.0), ("lr", 1.0), ("lr_final", 1.0), ("clip", 100.0),
                           ("q_max", 1e12), ("p_max", 1e12), ("mpc_tol", 1e6), ("mpc_u_tol", 1e6),
                           ("ent_coef", 1e6), ("vf_coef", 1e6), ("max_grad_norm", 1e12), ("mpve_weight", 1e6),
                           ("action_rate_penalty", 1e6), ("smooth_coef", 1e6), ("desired_kl", 1e3),
                           ("target_kl", 1e3), ("clearance_penalty", 1e6), ("clearance_margin", 10.0)):
            v = getattr(self, name)
            if v is not None and v > most:
                raise bad(name, v, f"must be <= {most:g}")
        if self.drones * self.n_steps > 50_000_000:
            raise bad("drones x n_steps", self.drones * self.n_steps, "samples per iteration must be <= 50,000,000")
        for name in ("lr", "clip", "mpc_tol", "mpc_u_tol", "q_max", "p_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise bad(name, v, "must be a finite number > 0")
        for name in ("lr_final", "ent_coef", "vf_coef", "max_grad_norm", "mpve_weight", "start_cube",
                     "action_rate_penalty", "smooth_coef", "clearance_penalty", "clearance_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise bad(name, v, "must be a finite number >= 0")
        if self.mpc_rate_map not in ("predicted", "rate_loop_inverse"):
            raise bad("mpc_rate_map", self.mpc_rate_map, "must be predicted or rate_loop_inverse")
        if self.mpc_rate_map != "predicted" and self.agent == "acmpc" and self.mpc_model != "rotor":
            raise bad("mpc_rate_map", self.mpc_rate_map, "needs mpc_model rotor (ctbr commands its rates directly)")
        if self.target_kl is not None and not (math.isfinite(self.target_kl) and self.target_kl > 0):
            raise bad("target_kl", self.target_kl, "must be a finite number > 0 or null")
        if self.init_log_std is not None and not (math.isfinite(self.init_log_std) and -10 <= self.init_log_std <= 3):
            raise bad("init_log_std", self.init_log_std, "must be in [-10, 3] or null")
        if not self.hidden or len(self.hidden) > 16 or any(h < 1 or h > 4096 for h in self.hidden):
            raise bad("hidden", self.hidden, "must be 1-16 layer sizes in [1, 4096] (what an export can carry)")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> TrainConfig:
        """Fields checked by type (``epochs: true``, ``hidden: "512"``, ``lr: "3e-4"`` are errors), then by range."""
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: expected a mapping of config fields, got {type(data).__name__}")
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        clean = {}
        for key, value in data.items():
            if key not in fields:
                raise ConfigError(f"{source}: unknown config field '{key}'")
            clean[key] = _typed(key, value, str(fields[key]), source)
        try:
            return cls(**clean).validate()
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_checkpoint(cls, data: dict[str, Any], source: str) -> TrainConfig:
        """A checkpoint's stored config; fields added since it was written get the value that run used."""
        # runs before these fields existed used a tanh mean and annealed the LR over the configured iterations;
        # their init_log_std None meant -0.5 for acmlp, and normalize_obs was always stored
        data = {"squash": "tanh_mean", "lr_anneal_samples": None, **data}
        if data.get("init_log_std") is None and data.get("agent") == "acmlp":  # the Trainer stores it resolved
            data["init_log_std"] = -0.5
        return cls.from_dict(data, source=source)

    @classmethod
    def from_yaml(cls, name_or_path: str | Path) -> TrainConfig:
        """A YAML file of fields: a ``.yaml`` path, or the name of a built-in config (``configs/<name>.yaml``,
        shipped in the wheel as ``acmpc/configs``), e.g. ``circle_quick`` or ``ablation/f_new_default``."""
        from quadrace.yaml_files import read_yaml, resolve

        path = resolve(name_or_path, CONFIGS_DIR, "config")
        data = read_yaml(path, "config") or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of config fields")
        return cls.from_dict(data, source=str(path))
