"""Gymnasium environments over ``quadrace.sim`` + a task: a batched ``VectorEnv`` and a single-drone ``Env``.

- ``QuadRaceVectorEnv``: B drones in one MuJoCo world (no drone-drone contacts), stepped together.
  ``autoreset_mode=SAME_STEP`` (default, what the trainer uses): a finished drone is reset inside ``step``; its
  last observation is in ``info["final_obs"]`` (B, obs_dim) with mask ``info["_final_obs"]`` (B,).
  ``autoreset_mode=NEXT_STEP`` (what gymnasium's ``NormalizeObservation`` and most libraries expect): ``step``
  returns the final observation, and the next ``step`` resets that drone (its action ignored, reward 0, not
  terminated) and returns its first observation.
- ``QuadRaceEnv``: one drone, passes ``gymnasium.utils.env_checker.check_env``.

Action (B, 4), by ``action_space``: ``"physical"`` (these classes' default: what the trainer, evaluation and
flight code step) = [c (m/s^2), wx, wy, wz (rad/s)] within the drone's bounds (docs/conventions.md);
``"normalized"`` (the default of the gymnasium ids, ``quadrace.registration``, and of the SB3 / dm_env adapters)
= [-1, 1]^4 float32 with 0 = hover and +-1 = the physical bounds, mapped per axis as ``quadrace.action_map``
documents. Non-finite actions are replaced by the hover command and out-of-range ones are clipped before they
reach MuJoCo; both are counted in ``info["action_nonfinite"]`` / ``info["action_clipped"]`` (B,) and
``env.stats``. ``hover_action``, ``action_low`` / ``action_high`` and ``prev_action`` stay physical in both.

Info per step (arrays (B,)): ``gate_index`` (absolute, laps included), ``crash_reason`` (0 none, 1 ground,
2 gate, 3 out of world box), ``lap_time`` (s, 0 unless finished this step), ``success``, ``episode_return``,
``episode_length``, ``gates_passed`` (valid where ``episode_end`` is True; gymnasium reserves ``episode`` /
``_episode`` for its ``RecordEpisodeStatistics`` wrapper). ``info["reward_terms"]``: {term: float}, each named
reward term's mean over the B drones this step (the task's ``reward_terms`` then ``action_rate``; they sum to the
reward's mean). ``render_mode="rgb_array"``: ``render()`` is drone 0's chase-camera frame (``quadrace.render``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from quadrace import ConfigError
from quadrace.action_map import ActionMap, check_action_space
from quadrace.drone import DroneParams, load_drone
from quadrace.rotations import (
    quat_from_axis_angle,
    quat_from_yaw,
    quat_multiply,
    quat_to_matrix,
    random_small_rotations,
)
from quadrace.sim import PLANT_PARAMETERS, Randomization, RegionForce, Simulator
from quadrace.tasks import make_task
from quadrace.track import Track, load_track

CRASH_OUT_OF_BOX = 3
CRASH_NAMES = {0: "none", 1: "ground", 2: "gate", 3: "out_of_box"}


@dataclass
class EnvConfig:
    """Task and reset settings (defaults: the paper's training settings)."""

    start_cube: float = 1.0  # m, side of the start-position cube (studies use up to 3 m)
    start_tilt_max: float = 0.1  # rad, random start attitude (racing)
    hover_tilt_max: float = 0.5  # rad, random start attitude (hover: "random attitude")
    start_speed_max: float = 0.2  # m/s per axis, uniform
    time_limit: float | None = None  # s; None = the track's
    mass_scale_range: tuple[float, float] | None = None  # per-drone plant randomization at reset
    thrust_coeff_scale_range: tuple[float, float] | None = None
    motor_tau_range: tuple[float, float] | None = None
    latency_range: tuple[float, float] | None = None
    drag_scale_range: tuple[float, float] | None = None  # realistic model: drag x this
    inflow_scale_range: tuple[float, float] | None = None  # realistic model: rotor inflow effects x this
    inertia_scale_range: tuple[float, float] | None = None  # plant inertia x this (all axes)
    rate_gain_scale_range: tuple[float, float] | None = None  # the body-rate loop's P gain x this
    # Observation noise (what mocap / an EKF gives): per drone a standard deviation drawn from the range at reset,
    # then white Gaussian noise on what the policy sees (observation and MPC state) every step; the task's reward
    # and termination use the true state. Units: m, m/s, rad (a rotation vector), rad/s.
    pos_noise_range: tuple[float, float] | None = None
    vel_noise_range: tuple[float, float] | None = None
    att_noise_range: tuple[float, float] | None = None
    rate_noise_range: tuple[float, float] | None = None
    # Estimator error (what an EKF such as PX4's EKF2 adds, which white noise does not model: it does not average
    # out over a gate passage): per drone a stationary std (m, per axis) drawn from the range at reset, then a
    # first-order Gauss-Markov position error with correlation time ``pos_drift_tau`` s on what the policy sees.
    pos_drift_range: tuple[float, float] | None = None
    pos_drift_tau: float = 0.3
    rate_limits: tuple[float, float, float] | None = None  # rad/s; None = the drone's (rate-limit studies)
    inertia_scale: tuple[float, float, float] | None = None  # plant inertia x this per body axis (parameter studies)
    # Training curriculum (racing): this fraction of resets starts 1-3 m before a random gate, flying at 0-5 m/s
    # through it, with that gate as the target (as Song et al. 2023 start drones along the track). Those
    # episodes never count as successes or lap times.
    gate_start_prob: float = 0.0
    disturbances: list[RegionForce] = field(default_factory=list)
    # Smoothness: reward -= w * sum_k ((a_t,k - a_t-1,k) / half_range_k)^2 (normalized action change per step;
    # the first step after a reset compares with hover). 0 = off, the reward of the paper.
    action_rate_penalty: float = 0.0
    # The task's reward weights by name, e.g. {"gate": 5.0} (quadrace.tasks.racing.RacingReward /
    # quadrace.tasks.hover.HoverReward: names, meaning, defaults); None = the task's defaults
    reward_weights: dict[str, float] | None = None
    # The body-rate loop: None = ours (quadrace.rate_controller.RateController, what policies are trained with);
    # a quadrace.rate_controller.PX4RateLoop = PX4's (gyro low-pass, PID in PX4's units, its loop rate)
    rate_loop: Any = None


def _render_frame(env: QuadRaceVectorEnv, renderer, drone: int = 0) -> np.ndarray:
    """(480, 640, 3) uint8 chase-camera frame of one drone's current state."""
    from quadrace.render import Replay

    s, i = env.sim, slice(drone, drone + 1)
    rep = Replay(np.array([env.steps[drone] * s.control_dt]), s.qpos[i, :3].copy(), s.qpos[i, 3:7].copy(),
                 s.qvel[i, :3].copy(), env.prev_action[i].copy(), env.gate_idx[i].copy())
    return renderer.frame(rep, 0, "chase")


class QuadRaceVectorEnv(gym.vector.VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        track: str | Track = "circle",
        num_envs: int = 16,
        model: str = "nominal",
        drone: str | DroneParams = "4s",
        config: EnvConfig | None = None,
        seed: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        action_space: str = "physical",
    ):
        try:
            mode = AutoresetMode(autoreset_mode) if isinstance(autoreset_mode, str) else autoreset_mode
        except ValueError:
            mode = None
        if mode not in (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP):
            raise ConfigError(f"autoreset_mode must be 'SameStep' or 'NextStep', got {autoreset_mode!r}")
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.render_mode = render_mode
        self._renderer = None
        self.track = track if isinstance(track, Track) else load_track(track)
        self.drone = drone if isinstance(drone, DroneParams) else load_drone(drone)
        self.cfg = config or EnvConfig()
        if self.cfg.start_cube < 0:
            raise ConfigError(f"start_cube must be >= 0, got {self.cfg.start_cube}")
        if not (np.isfinite(self.cfg.action_rate_penalty) and self.cfg.action_rate_penalty >= 0):
            raise ConfigError(f"action_rate_penalty must be >= 0, got {self.cfg.action_rate_penalty}")
        self.num_envs = int(num_envs)
        self.sim = Simulator(self.drone, self.track, self.num_envs, model)
        self.sim.disturbances = list(self.cfg.disturbances)
        if self.cfg.rate_loop is not None:
            self.sim.use_rate_loop(self.cfg.rate_loop)
        self.task = make_task(self.track, self.cfg.reward_weights)
        self.obs_dim = self.task.obs_dim
        d = self.drone
        rates = np.asarray(self.cfg.rate_limits if self.cfg.rate_limits is not None else d.rate_limits, dtype=float)
        if rates.shape != (3,) or np.any(rates <= 0):
            raise ConfigError(f"rate_limits must be 3 positive numbers (rad/s), got {self.cfg.rate_limits!r}")
        if self.cfg.inertia_scale is not None:
            ins = np.asarray(self.cfg.inertia_scale, dtype=float)
            if ins.shape != (3,) or not np.all(np.isfinite(ins)) or np.any(ins <= 0):
                raise ConfigError(f"inertia_scale must be 3 positive numbers, got {self.cfg.inertia_scale!r}")
        self.action_low = np.array([0.0, *(-rates)], dtype=np.float64)
        self.action_high = np.array([d.accel_max, *rates], dtype=np.float64)
        self.hover_action = np.array([d.gravity, 0.0, 0.0, 0.0])
        self.action_map = ActionMap.for_env(self)
        self.action_mode = check_action_space(action_space)  # "physical" | "normalized": what step() takes
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        if self.action_mode == "normalized":
            self.single_action_space = ActionMap.space()
        else:
            self.single_action_space = gym.spaces.Box(
                self.action_low.astype(np.float32), self.action_high.astype(np.float32), dtype=np.float32
            )
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.time_limit = self.cfg.time_limit or self.track.time_limit
        self.max_steps = int(round(self.time_limit / self.sim.control_dt))
        if max_episode_steps is not None and max_episode_steps != -1:  # gymnasium's cap (make_vec passes the spec's)
            if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
                raise ConfigError(f"max_episode_steps must be a positive integer or -1, got {max_episode_steps!r}")
            self.max_steps = min(self.max_steps, int(max_episode_steps))
        B = self.num_envs
        self.gate_idx = np.zeros(B, dtype=np.int64)
        self.start_gate = np.zeros(B, dtype=np.int64)  # > 0: a curriculum start, not a real lap
        self.steps = np.zeros(B, dtype=np.int64)
        self.ep_return = np.zeros(B)
        self.stats = {"action_nonfinite": 0, "action_clipped": 0}
        self.prev_action = np.tile(self.hover_action, (B, 1))  # (B, 4) last command (smoothness term)
        self._half_range = 0.5 * (self.action_high - self.action_low)
        self.rng = np.random.default_rng(seed)
        self._seeded = seed is not None
        self._pending_reset = np.zeros(B, dtype=bool)  # NEXT_STEP: drones to reset at the next step
        # (B, 5) observation noise std: position m, velocity m/s, attitude rad, rate rad/s, position drift m
        self.noise_std = np.zeros((B, 5))
        self.pos_drift = np.zeros((B, 3))  # (B, 3) m, the estimator's current position error (pos_drift_range)
        self._measured: np.ndarray | None = None  # (B, 13) the noisy state of the last observation (noise on)

    # ------------------------------------------------------------------ resets
    def _reset_drones(self, idx: np.ndarray) -> None:
        k = idx.shape[0]
        if k == 0:
            return
        rng, cfg, task = self.rng, self.cfg, self.task
        p = task.start_centre() + rng.uniform(-0.5, 0.5, size=(k, 3)) * cfg.start_cube
        q = quat_multiply(np.broadcast_to(quat_from_yaw(self.track.start_yaw), (k, 4)),
                          random_small_rotations(rng, k, task.start_tilt(cfg)))
        v = rng.uniform(-1.0, 1.0, size=(k, 3)) * cfg.start_speed_max
        gate = task.curriculum_starts(rng, p, v, cfg.gate_start_prob)  # may move p, v (curriculum starts)
        self.sim.set_state(idx, p, q, v, np.zeros((k, 3)))
        self._randomize(idx)
        self.gate_idx[idx] = gate
        self.start_gate[idx] = gate
        self.steps[idx] = 0
        self.ep_return[idx] = 0.0
        self.prev_action[idx] = self.hover_action

    def _randomize(self, idx: np.ndarray) -> None:
        """Draw per-drone plant parameters for the drones being reset (one batched call)."""
        cfg, k = self.cfg, idx.shape[0]

        def draw(rng_range: tuple[float, float] | None) -> np.ndarray | None:
            return None if rng_range is None else self.rng.uniform(rng_range[0], rng_range[1], size=k)

        drawn = {name: draw(getattr(cfg, f"{name}_range")) for name in PLANT_PARAMETERS}  # in field order
        if cfg.inertia_scale is not None:  # a fixed per-axis scale, times the drawn one
            fixed = np.tile(np.asarray(cfg.inertia_scale, dtype=float), (k, 1))
            s = drawn["inertia_scale"]
            drawn["inertia_scale"] = fixed if s is None else s[:, None] * fixed
        elif drawn["inertia_scale"] is not None:
            drawn["inertia_scale"] = drawn["inertia_scale"][:, None]
        self.sim.randomize(idx, Randomization(**drawn))
        for j, rng_range in enumerate((cfg.pos_noise_range, cfg.vel_noise_range, cfg.att_noise_range,
                                       cfg.rate_noise_range, cfg.pos_drift_range)):
            if rng_range is not None:
                self.noise_std[idx, j] = draw(rng_range)
        if cfg.pos_drift_range is not None:  # stationary start (no draw otherwise: the RNG stream stays as it was)
            self.pos_drift[idx] = self.rng.normal(size=(k, 3)) * self.noise_std[idx, 4:5]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._reset_drones(np.arange(self.num_envs))
        self._pending_reset[:] = False
        return self._observe(), {"gate_index": self.gate_idx.copy()}

    def render(self):
        if self.render_mode is None:
            return None
        from quadrace.render import TrackRenderer

        if self._renderer is None:
            self._renderer = TrackRenderer(self.drone, self.track)
        return _render_frame(self, self._renderer)

    # ------------------------------------------------------------------ save / restore (exact resume)
    def get_state(self) -> dict:
        """Everything that evolves: the simulator's snapshot (MuJoCo state, rotors, delay line, plant
        randomization), task counters, RNG."""
        return {
            **self.sim.snapshot(),
            "gate_idx": self.gate_idx.copy(), "steps": self.steps.copy(), "ep_return": self.ep_return.copy(),
            "start_gate": self.start_gate.copy(),
            "rng": self.rng.bit_generator.state, "stats": dict(self.stats), "prev_action": self.prev_action.copy(),
            "pending_reset": self._pending_reset.copy(), "noise_std": self.noise_std.copy(),
            "pos_drift": self.pos_drift.copy(),
            "measured": None if self._measured is None else self._measured.copy(),
        }

    def set_state(self, st: dict) -> None:
        self.sim.restore(st)
        self.gate_idx[:], self.steps[:], self.ep_return[:] = st["gate_idx"], st["steps"], st["ep_return"]
        self.start_gate[:] = st["start_gate"]
        self.rng.bit_generator.state = st["rng"]
        self.stats = dict(st["stats"])
        if "prev_action" in st:  # runs saved before the smoothness term had none (and did not use it)
            self.prev_action[:] = st["prev_action"]
        self._pending_reset[:] = st.get("pending_reset", False)  # NEXT_STEP only; older states: none pending
        if "noise_std" in st:  # states saved before observation noise existed had none
            std = np.asarray(st["noise_std"])
            self.noise_std[:] = 0.0
            self.noise_std[:, :std.shape[1]] = std  # states saved before the estimator drift had 4 columns
            self.pos_drift[:] = st.get("pos_drift", 0.0)
            self._measured = None if st["measured"] is None else np.array(st["measured"])

    def place(self, states: np.ndarray) -> np.ndarray:
        """Put every drone at ``states`` (B, 13) [p, q, v, omega] right after a reset (the same starts for another
        batch size or another controller); the task counters stay those of the reset. Returns the observation."""
        x = np.asarray(states, dtype=float)
        if x.shape != (self.num_envs, 13) or not np.all(np.isfinite(x)):
            raise ConfigError(f"states must be finite ({self.num_envs}, 13) [p, q, v, omega], got {x.shape}")
        self.sim.set_state(np.arange(self.num_envs), x[:, :3], x[:, 3:7], x[:, 7:10], x[:, 10:13])
        return self._observe()

    def mpc_state(self) -> np.ndarray:
        """(B, 13) world state [p, q (wxyz), v, omega] for the MPC (float64): what the policy measures (the last
        observation's noisy state when observation noise is on, else the truth)."""
        if self._measured is not None:
            return self._measured.copy()
        return np.concatenate([self.sim.qpos, self.sim.qvel], axis=1)

    # ------------------------------------------------------------------ observation
    def _measure(self, idx: np.ndarray | None) -> np.ndarray:
        """(B, 13) measured state: the truth plus fresh white noise and the estimator drift for drones ``idx``
        (None = all, one control step: the drift advances); other rows keep their last measurement (drones reset
        within a step are measured again, their drift freshly drawn)."""
        s = self.sim
        truth = np.concatenate([s.qpos, s.qvel], axis=1)
        if self._measured is None:
            self._measured = truth.copy()
        rows = np.arange(self.num_envs) if idx is None else np.asarray(idx)
        std, k, rng = self.noise_std[rows], rows.shape[0], self.rng
        m = truth[rows].copy()
        if idx is None and np.any(std[:, 4]):
            a = np.exp(-s.control_dt / self.cfg.pos_drift_tau)
            self.pos_drift = a * self.pos_drift + np.sqrt(1.0 - a * a) * std[:, 4:5] * rng.normal(size=(k, 3))
        m[:, :3] += rng.normal(size=(k, 3)) * std[:, :1] + self.pos_drift[rows]
        m[:, 7:10] += rng.normal(size=(k, 3)) * std[:, 1:2]
        m[:, 10:13] += rng.normal(size=(k, 3)) * std[:, 3:4]
        rotvec = rng.normal(size=(k, 3)) * std[:, 2:3]  # body-frame rotation-vector error
        angle = np.linalg.norm(rotvec, axis=1)
        axis = np.where(angle[:, None] > 0, rotvec / np.maximum(angle, 1e-300)[:, None], [1.0, 0.0, 0.0])
        m[:, 3:7] = quat_multiply(m[:, 3:7], quat_from_axis_angle(axis, angle))
        self._measured[rows] = m
        return self._measured

    def _observe(self, idx: np.ndarray | None = None, R: np.ndarray | None = None) -> np.ndarray:
        """Observations (B, obs_dim) of what the policy measures; ``idx``: only those drones were re-measured;
        ``R`` (B, 3, 3): the true attitude's rotation matrices when already computed (used without noise)."""
        if not np.any(self.noise_std):
            self._measured = None
            s = self.sim
            p, q, v, w = s.qpos[:, :3], s.qpos[:, 3:7], s.qvel[:, :3], s.qvel[:, 3:6]
        else:
            m = self._measure(idx)
            p, q, v, w = m[:, :3], m[:, 3:7], m[:, 7:10], m[:, 10:13]
            R = None
        return self.task.observation(self.gate_idx, p, quat_to_matrix(q) if R is None else R, v, w)

    def sanitize_action(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(B, 4) any, in this env's action space -> (clean physical action (B, 4) float64, non-finite mask (B,),
        clipped mask (B,)).

        The shape must be exactly (B, 4): a reshape would fly (2, 8) or (16,) for 4 drones as some other
        drones' commands, silently."""
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 4):
            raise ConfigError(f"actions must have shape ({self.num_envs}, 4), one [c, wx, wy, wz] row per drone, "
                              f"got shape {a.shape}")
        if self.action_mode == "normalized":
            # unclipped map (out-of-range extrapolates, non-finite stays so): the checks below then flag and clip
            # exactly the actions outside [-1, 1] (the map is monotone per axis, exact at +-1)
            a = self.action_map.to_physical(a)
        bad = ~np.all(np.isfinite(a), axis=1)
        a = np.where(bad[:, None], self.hover_action, a)
        clipped = np.any((a < self.action_low) | (a > self.action_high), axis=1)
        a = np.clip(a, self.action_low, self.action_high)
        self.stats["action_nonfinite"] += int(bad.sum())
        self.stats["action_clipped"] += int(clipped.sum())
        return a, bad, clipped

    # ------------------------------------------------------------------ step
    def step(self, actions: np.ndarray):
        a, bad, clipped = self.sanitize_action(actions)
        s = self.sim
        p_prev = s.qpos[:, :3].copy()
        crash = s.step(a)
        p, q, v, w = s.qpos[:, :3], s.qpos[:, 3:7], s.qvel[:, :3], s.qvel[:, 3:6]
        out = np.any((p < self.track.box_min) | (p > self.track.box_max), axis=1)
        crash = np.where((crash == 0) & out, CRASH_OUT_OF_BOX, crash)
        self.steps += 1
        pending = self._pending_reset.copy()  # NEXT_STEP: these drones ended last step; reset below, not scored
        crash = np.where(pending, 0, crash)
        crashed = crash > 0
        R = quat_to_matrix(q)
        res = self.task.step(self.gate_idx, self.start_gate, p_prev, p, R, v, w, crashed)
        reward, finished, terms = res.reward, res.finished & ~pending, dict(res.terms)
        if self.cfg.action_rate_penalty:
            jump = (a - self.prev_action) / self._half_range
            terms["action_rate"] = -self.cfg.action_rate_penalty * np.sum(jump**2, axis=1)
            reward = reward + terms["action_rate"]
        reward = np.where(pending, 0.0, reward)
        if np.any(pending):  # not scored: neither are its terms
            terms = {k: np.where(pending, 0.0, t) for k, t in terms.items()}
        self.prev_action[:] = a
        self.gate_idx[:] = res.stage
        gates_passed = self.task.progress(self.gate_idx, self.start_gate)
        self.ep_return += reward
        terminated = crashed | finished
        truncated = (self.steps >= self.max_steps) & ~terminated & ~pending
        done = terminated | truncated
        t_now = self.steps * s.control_dt
        success = self.task.success(done, crashed, finished, self.start_gate, p, v)
        # batch means only (cheap; what a training log plots). action_rate is there when off too: the same keys
        term_means = {k: float(t.mean()) for k, t in terms.items()}
        term_means.setdefault("action_rate", 0.0)
        info = {
            "gate_index": self.gate_idx.copy(),
            "crash_reason": crash,
            "lap_time": np.where(success, t_now, 0.0),
            "action_nonfinite": bad,
            "action_clipped": clipped,
            "reward_terms": term_means,
        }
        obs = self._observe(R=R)
        if np.any(done):
            info.update({
                "episode_end": done.copy(), "episode_return": self.ep_return.copy(),
                "episode_length": self.steps.copy(), "gates_passed": gates_passed, "success": success,
                "final_pos": p.copy(), "final_vel": v.copy(), "start_gate": self.start_gate.copy(),
            })
        same_step = self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
        if same_step and np.any(done):
            info.update({"final_obs": obs.copy(), "_final_obs": done.copy()})
        reset = done if same_step else pending
        if np.any(reset):
            idx = np.flatnonzero(reset)
            self._reset_drones(idx)
            obs[idx] = self._observe(idx)[idx]
        if not same_step:
            self._pending_reset[:] = done
        return obs, reward.astype(np.float64), terminated, truncated, info


class QuadRaceEnv(gym.Env):
    """A single drone (a ``QuadRaceVectorEnv`` of one), standard Gymnasium API without autoreset; ``action_space``:
    ``"physical"`` (default) or ``"normalized"`` (the module docstring).

    ``render_mode="rgb_array"``: ``render()`` returns a (480, 640, 3) uint8 chase-camera frame of the current state
    (``quadrace.render``; needs MUJOCO_GL=egl or osmesa on a headless machine)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, track: str | Track = "circle", model: str = "nominal", drone: str | DroneParams = "4s",
                 config: EnvConfig | None = None, render_mode: str | None = None, action_space: str = "physical"):
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.venv = QuadRaceVectorEnv(track, 1, model, drone, config, action_space=action_space)
        self.observation_space = self.venv.single_observation_space
        self.action_space = self.venv.single_action_space
        self.render_mode = render_mode
        self._renderer = None
        self._needs_reset = True

    def render(self):
        if self.render_mode is None:
            return None
        from quadrace.render import TrackRenderer

        if self._renderer is None:
            self._renderer = TrackRenderer(self.venv.drone, self.venv.track)
        return _render_frame(self.venv, self._renderer)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.venv.rng = np.random.default_rng(seed)
        elif not self.venv._seeded:
            self.venv.rng = self.np_random
            self.venv._seeded = True
        obs, info = self.venv.reset()
        self._needs_reset = False
        return obs[0], {k: v[0] for k, v in info.items()}

    def step(self, action):
        if self._needs_reset:  # the episode ended (or never began): stepping on would fly a reset drone silently
            raise gym.error.ResetNeeded("QuadRaceEnv.step() after the episode ended (or before reset()): "
                                        "call reset() first")
        v = self.venv
        # Reuse the batched step (it sanitizes the action and flags it in info) but keep the final state (no
        # autoreset): step, then undo the reset if done.
        action = np.asarray(action)
        if action.shape != (4,):
            raise ConfigError(f"action must have shape (4,), [c, wx, wy, wz], got shape {action.shape}")
        obs, r, term, trunc, info = v.step(action[None])
        if term[0] or trunc[0]:
            obs = info["final_obs"]
            self._needs_reset = True
        out = {k: (val[0] if isinstance(val, np.ndarray) and val.shape[:1] == (1,) else val) for k, val in info.items()}
        return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), out
