"""Gate racing task (pure, batched numpy functions of states and a track).

Reward per control step (Song et al. 2023 / AC-MPC paper):
    r = ||g - p_prev|| - ||g - p|| - 0.01 ||omega||,  +10 per gate passed, +10 on finishing, -10 on a crash,
with g the centre of the current target gate; the target switches to the next gate once passed.

Observation (36, float32): v (3, world), R (9, row-major body->world), corners of the next gate relative to the
drone (12, world), corner differences between the next two gates (12, world). Gate indices wrap around laps.
"""

from __future__ import annotations

import numpy as np

from quadrace.track import Track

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
    c0 = corners[g0]  # (B, 4, 3)
    rel = c0 - p[:, None, :]
    diff = corners[g1] - c0
    B = p.shape[0]
    return np.concatenate([v, R.reshape(B, 9), rel.reshape(B, 12), diff.reshape(B, 12)], axis=1).astype(np.float32)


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
