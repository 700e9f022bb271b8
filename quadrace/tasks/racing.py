"""Gate racing task (pure, batched numpy functions of states and a track).

Reward per control step (Song et al. 2023 / AC-MPC paper), a sum of named terms r = sum_k w_k f_k with the
weights of ``RacingReward`` (defaults: the paper's):
    progress  1.0  x (||g - p_prev|| - ||g - p||), m gained toward g, the centre of the current target gate
    rate     -0.01 x ||omega|| (rad/s)
    gate     10.0  x 1 when the step passes the target gate (the target then switches to the next gate)
    clearance 0.0  x max(0, clearance_margin - c) on that step, c (m) the true crossing point's distance to the
                   opening's edge (a penalty for passing near the frame: weight < 0; 0 = the paper's reward)
    finish   10.0  x 1 on the step that passes the last gate
    crash   -10.0  on a crash, the whole step's reward (the other terms are 0 on that step)

Observation (36, float32): v (3, world), R (9, row-major body->world), corners of the next gate relative to the
drone (12, world), corner differences between the next two gates (12, world). Gate indices wrap around laps.

``RacingTask`` is the ``quadrace.tasks.base.Task`` over these functions: stage = absolute target gate index,
finished after ``track.total_gates`` gates, success = finished from a real start (not a curriculum start).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadrace import ConfigError
from quadrace.tasks.base import RewardWeights, StepResult
from quadrace.track_geometry import Track

OBS_DIM = 36
TERMS = ("progress", "rate", "gate", "clearance", "finish", "crash")  # the reward's terms, in summation order


@dataclass(frozen=True)
class RacingReward(RewardWeights):
    """Weights of the racing reward's terms (module docstring); each multiplies its feature as written there."""

    progress: float = 1.0  # per m gained toward the target gate's centre
    rate: float = -0.01  # per rad/s of body rate norm
    gate: float = 10.0  # per gate passed
    # per m of clearance_margin not kept at a gate pass: a policy flown on an estimator's error needs clearance
    # beyond that error in the world where it trains
    clearance: float = 0.0
    clearance_margin: float = 0.5  # m from the opening's edge
    finish: float = 10.0  # once, on the step that completes the race
    crash: float = -10.0  # a crash step's reward

    def __post_init__(self):
        super().__post_init__()
        if self.clearance_margin < 0.0:
            raise ConfigError(f"reward weight 'clearance_margin' (m) must be >= 0, got {self.clearance_margin}")


DEFAULT_REWARD = RacingReward()


def observation(track: Track, corners: np.ndarray, gate_idx: np.ndarray, p: np.ndarray, R: np.ndarray,
                v: np.ndarray) -> np.ndarray:
    """corners (G,4,3) = track.gate_corners(); gate_idx (B,) absolute index (laps included); p, v (B,3);
    R (B,3,3) -> (B, 36) float32."""
    G = track.num_gates
    g0 = gate_idx % G
    g1 = (gate_idx + 1) % G
    c0 = corners[g0]  # (..., 4, 3)
    rel = c0 - p[..., None, :]
    diff = corners[g1] - c0
    lead = p.shape[:-1]  # (B,) or (H+1, B) for predicted trajectories
    return np.concatenate([v, R.reshape(*lead, 9), rel.reshape(*lead, 12), diff.reshape(*lead, 12)],
                          axis=-1).astype(np.float32)


def step_terms(track: Track, gate_idx: np.ndarray, p_prev: np.ndarray, p: np.ndarray, omega: np.ndarray,
               weights: RacingReward = DEFAULT_REWARD) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The progress, rate, gate and clearance terms of one step, batched over leading dims.

    gate_idx (...,) absolute target index; p_prev, p (..., 3) m; omega (..., 3) rad/s. Returns ({"progress",
    "rate", "gate", "clearance"} -> (...) float64, passed (...) bool). Finishing and crash terms need episode state
    (``RacingTask.step``).
    """
    g = track.gate_pos[np.asarray(gate_idx) % track.num_gates]
    progress = np.linalg.norm(g - p_prev, axis=-1) - np.linalg.norm(g - p, axis=-1)
    if weights.clearance != 0.0:
        # one plane hit for both: inside the opening = clearance >= 0 (NaN where it does not cross forward)
        clear = track.crossing_clearance(gate_idx, p_prev, p)
        passed = clear >= 0.0
        shortfall = np.maximum(0.0, weights.clearance_margin - np.where(passed, clear, weights.clearance_margin))
    else:
        passed = track.crossed(gate_idx, p_prev, p)
        shortfall = np.zeros(passed.shape)
    terms = {"progress": weights.progress * progress, "rate": weights.rate * np.linalg.norm(omega, axis=-1),
             "gate": weights.gate * passed, "clearance": weights.clearance * shortfall}
    return terms, passed


def step_reward(track: Track, gate_idx: np.ndarray, p_prev: np.ndarray, p: np.ndarray, omega: np.ndarray,
                weights: RacingReward = DEFAULT_REWARD) -> tuple[np.ndarray, np.ndarray]:
    """Progress + rate + gate + clearance terms of one step summed (shapes as ``step_terms``): (reward (...),
    passed (...))."""
    t, passed = step_terms(track, gate_idx, p_prev, p, omega, weights)
    return t["progress"] + t["rate"] + t["gate"] + t["clearance"], passed


def trajectory_rewards(track: Track, gate_idx: np.ndarray, p_seq: np.ndarray, omega_seq: np.ndarray,
                       weights: RacingReward = DEFAULT_REWARD) -> np.ndarray:
    """Rewards along predicted trajectories (for MPVE), no loop over time.

    gate_idx (B,) target at t = 0; p_seq (T+1, B, 3) positions p_0..p_T; omega_seq (T, B, 3) rates at t = 1..T.
    Returns (T, B): r_t for the step p_t -> p_{t+1}. The target advances once if the trajectory passes it
    (one gate switch is modelled within a short horizon; a third target in one horizon is not).
    Finish/crash terms are not predicted.
    """
    T = omega_seq.shape[0]
    idx0 = np.broadcast_to(gate_idx, (T,) + gate_idx.shape)
    r0, passed0 = step_reward(track, idx0, p_seq[:-1], p_seq[1:], omega_seq, weights)
    r1, _ = step_reward(track, idx0 + 1, p_seq[:-1], p_seq[1:], omega_seq, weights)
    passed_before = (np.cumsum(passed0, axis=0) - passed0) > 0  # target already switched at this step
    return np.where(passed_before, r1, r0)


class RacingTask:
    """Gate racing on a track with gates (``quadrace.tasks.base.Task``)."""

    name = "racing"
    obs_dim = OBS_DIM
    reward_terms = TERMS
    shows_lap_time = True
    ends_by_time = False  # an episode/flight ends when the last gate is passed
    default_track = "circle"  # the shipped track this task is tested and demonstrated on

    def __init__(self, track: Track, weights: RacingReward | dict[str, float] | None = None):
        """``weights``: None (the paper's), a ``RacingReward`` or {term: weight} changing some of them."""
        self.track = track
        self.corners = track.gate_corners()  # (G, 4, 3)
        self.weights = RacingReward.build(weights, self.name)

    @property
    def crash_reward(self) -> float:
        return self.weights.crash

    def start_centre(self) -> np.ndarray:
        return self.track.start_pos

    def start_tilt(self, cfg) -> float:
        return cfg.start_tilt_max

    def curriculum_starts(self, rng: np.random.Generator, p: np.ndarray, v: np.ndarray, prob: float) -> np.ndarray:
        """With probability ``prob`` a drone starts 1-3 m before a random gate (not the first), flying at 0-5 m/s
        through it, with that gate as its target (as Song et al. 2023 start drones along the track)."""
        tr, k = self.track, p.shape[0]
        gate = np.zeros(k, dtype=np.int64)
        if prob <= 0 or tr.num_gates <= 1:
            return gate
        on = rng.uniform(size=k) < prob
        gate = np.where(on, rng.integers(1, tr.num_gates, size=k), 0)
        g = gate[on]
        if g.size:
            R = tr.gate_rot[g]  # columns: pass direction, gate y, gate z
            local = np.stack([-rng.uniform(1.0, 3.0, g.size), rng.uniform(-0.3, 0.3, g.size),
                              rng.uniform(-0.3, 0.3, g.size)], axis=1)
            p[on] = np.clip(tr.gate_pos[g] + np.einsum("kij,kj->ki", R, local), tr.box_min + 0.3, tr.box_max - 0.3)
            v[on] = R[:, :, 0] * rng.uniform(0.0, 5.0, size=(g.size, 1))
        return gate

    def observation(self, stage, p, R, v, omega) -> np.ndarray:
        return observation(self.track, self.corners, stage, p, R, v)

    def advance(self, stage, p_prev, p) -> np.ndarray:
        return self.track.crossed(stage, p_prev, p)

    def step(self, stage, start_stage, p_prev, p, R, v, omega, crashed) -> StepResult:
        w = self.weights
        terms, passed = step_terms(self.track, stage, p_prev, p, omega, w)
        stage = stage + (passed & ~crashed)
        finished = stage >= self.track.total_gates
        terms["finish"] = w.finish * finished
        # summed in TERMS order, as step_reward / trajectory_rewards do: MPVE's predicted rewards are these
        reward = terms["progress"] + terms["rate"] + terms["gate"] + terms["clearance"] + terms["finish"]
        terms = {k: np.where(crashed, 0.0, t) for k, t in terms.items()}  # a crash replaces the step's reward
        terms["crash"] = np.where(crashed, w.crash, 0.0)
        return StepResult(np.where(crashed, w.crash, reward), stage, finished, terms)

    def success(self, done, crashed, finished, start_stage, p, v) -> np.ndarray:
        return finished & (start_stage == 0)

    def progress(self, stage, start_stage) -> np.ndarray:
        return stage - start_stage

    def predicted(self, stage, p, R, v, omega) -> tuple[np.ndarray, np.ndarray]:
        H, B = p.shape[0] - 1, p.shape[1]
        rewards = trajectory_rewards(self.track, stage, p, omega[1:], self.weights)
        passed = self.track.crossed(np.broadcast_to(stage, (H, B)), p[:-1], p[1:])
        idx = stage[None] + np.concatenate([np.zeros((1, B), dtype=np.int64), np.cumsum(passed, axis=0)], axis=0)
        return observation(self.track, self.corners, idx, p, R, v), rewards

    def eval_metrics(self, final_p, final_v, crash) -> dict[str, float]:
        return {}

    @staticmethod
    def format_metrics(summary) -> list[str]:
        return []

    def flight_metrics(self, positions) -> dict:
        return {}
