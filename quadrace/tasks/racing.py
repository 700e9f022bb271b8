"""Gate racing task (pure, batched numpy functions of states and a track).

Reward per control step (Song et al. 2023 / AC-MPC paper):
    r = ||g - p_prev|| - ||g - p|| - 0.01 ||omega||,  +10 per gate passed, +10 on finishing, -10 on a crash,
with g the centre of the current target gate; the target switches to the next gate once passed.

Observation (36, float32): v (3, world), R (9, row-major body->world), corners of the next gate relative to the
drone (12, world), corner differences between the next two gates (12, world). Gate indices wrap around laps.

``RacingTask`` is the ``quadrace.tasks.base.Task`` over these functions: stage = absolute target gate index,
finished after ``track.total_gates`` gates, success = finished from a real start (not a curriculum start).
"""

from __future__ import annotations

import numpy as np

from quadrace.tasks.base import StepResult
from quadrace.track_geometry import Track

OBS_DIM = 36
GATE_REWARD = 10.0
FINISH_REWARD = 10.0
CRASH_REWARD = -10.0
OMEGA_PENALTY = 0.01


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


def step_reward(track: Track, gate_idx: np.ndarray, p_prev: np.ndarray, p: np.ndarray,
                omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Progress reward + gate bonus for one step, batched over leading dims.

    gate_idx (...,) absolute target index; p_prev, p, omega (..., 3). Returns (reward (...), passed (...) bool).
    Finishing and crash terms are added by the caller (they need episode state).
    """
    g = track.gate_pos[np.asarray(gate_idx) % track.num_gates]
    progress = np.linalg.norm(g - p_prev, axis=-1) - np.linalg.norm(g - p, axis=-1)
    passed = track.crossed(gate_idx, p_prev, p)
    r = progress - OMEGA_PENALTY * np.linalg.norm(omega, axis=-1) + GATE_REWARD * passed
    return r, passed


def trajectory_rewards(track: Track, gate_idx: np.ndarray, p_seq: np.ndarray, omega_seq: np.ndarray) -> np.ndarray:
    """Rewards along predicted trajectories (for MPVE), no loop over time.

    gate_idx (B,) target at t = 0; p_seq (T+1, B, 3) positions p_0..p_T; omega_seq (T, B, 3) rates at t = 1..T.
    Returns (T, B): r_t for the step p_t -> p_{t+1}. The target advances once if the trajectory passes it
    (one gate switch is modelled within a short horizon; a third target in one horizon is not).
    Finish/crash terms are not predicted.
    """
    T = omega_seq.shape[0]
    idx0 = np.broadcast_to(gate_idx, (T,) + gate_idx.shape)
    r0, passed0 = step_reward(track, idx0, p_seq[:-1], p_seq[1:], omega_seq)
    r1, _ = step_reward(track, idx0 + 1, p_seq[:-1], p_seq[1:], omega_seq)
    passed_before = (np.cumsum(passed0, axis=0) - passed0) > 0  # target already switched at this step
    return np.where(passed_before, r1, r0)


class RacingTask:
    """Gate racing on a track with gates (``quadrace.tasks.base.Task``)."""

    name = "racing"
    obs_dim = OBS_DIM
    crash_reward = CRASH_REWARD
    shows_lap_time = True
    ends_by_time = False  # an episode/flight ends when the last gate is passed
    default_track = "circle"  # the shipped track this task is tested and demonstrated on

    def __init__(self, track: Track):
        self.track = track
        self.corners = track.gate_corners()  # (G, 4, 3)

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
        reward, passed = step_reward(self.track, stage, p_prev, p, omega)
        stage = stage + (passed & ~crashed)
        finished = stage >= self.track.total_gates
        reward = reward + FINISH_REWARD * finished
        return StepResult(np.where(crashed, CRASH_REWARD, reward), stage, finished)

    def success(self, done, crashed, finished, start_stage, p, v) -> np.ndarray:
        return finished & (start_stage == 0)

    def progress(self, stage, start_stage) -> np.ndarray:
        return stage - start_stage

    def predicted(self, stage, p, R, v, omega) -> tuple[np.ndarray, np.ndarray]:
        H, B = p.shape[0] - 1, p.shape[1]
        rewards = trajectory_rewards(self.track, stage, p, omega[1:])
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
