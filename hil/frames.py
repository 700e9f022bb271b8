"""The one place where our frames (world ENU, body FLU) meet PX4's (world NED, body FRD).

All functions are batched over leading dimensions and are their own inverse where the math allows:
    p_ned = M p_enu,  M = [[0,1,0],[1,0,0],[0,0,-1]]   (swap x/y, flip z; M = M^T = M^-1, det +1)
    v_frd = D v_flu,  D = diag(1,-1,-1)                 (flip y and z; D = D^-1, det +1)
    R_ned_frd = M R_enu_flu D   <=>   q_ned_frd = q_M (x) q_enu_flu (x) q_D
Quaternions are w-x-y-z and rotate body vectors into the world (docs/conventions.md).
"""

from __future__ import annotations

import numpy as np

from quadrace.rotations import quat_multiply

# M as a quaternion: 180 deg about (1, 1, 0)/sqrt(2). D: 180 deg about x.
_Q_ENU_TO_NED = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
_Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """World vectors (..., 3) ENU -> NED (positions, velocities, accelerations, magnetic field)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the map is an involution


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vectors (..., 3) FLU -> FRD (specific force, body rates, torques, body-frame velocities)."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd  # also an involution


def rotor_geometry_frd(rotor_positions: np.ndarray, rotor_spin: np.ndarray, yaw_torque_coeff: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Our rotor table (FLU positions (n, 3) m, reaction-torque signs (n,)) in PX4's control-allocation terms:
    FRD positions (n, 3) and KM (n,), PX4's yaw moment coefficient. PX4's rotor yaw moment is -CT KM axis_z with
    axis (0, 0, -1) FRD, i.e. +KM along FRD z = -KM along FLU z; ours is spin * kappa along FLU z, so
    KM = -spin * kappa."""
    pos = flu_to_frd(np.asarray(rotor_positions, dtype=float))
    return pos, -np.asarray(rotor_spin, dtype=float) * float(yaw_torque_coeff)


def _canonical(q: np.ndarray) -> np.ndarray:
    """Unit norm and w >= 0 (q and -q are the same rotation; a fixed sign makes outputs comparable)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_enu_flu_to_ned_frd(q: np.ndarray) -> np.ndarray:
    """Attitude (..., 4) wxyz body FLU -> world ENU  into  body FRD -> world NED (PX4's q)."""
    q = np.asarray(q, dtype=float)
    return _canonical(quat_multiply(quat_multiply(np.broadcast_to(_Q_ENU_TO_NED, q.shape), q),
                                    np.broadcast_to(_Q_FLU_TO_FRD, q.shape)))


def quat_ned_frd_to_enu_flu(q: np.ndarray) -> np.ndarray:
    """Inverse of ``quat_enu_flu_to_ned_frd`` (both fixed rotations are 180 deg turns, i.e. self-inverse)."""
    return quat_enu_flu_to_ned_frd(q)


def euler_from_quat_ned_frd(q: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz NED/FRD -> (..., 3) roll, pitch, yaw (rad), aerospace ZYX (what MAVLink's ATTITUDE uses)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def tilt_angle(q_enu_flu: np.ndarray) -> np.ndarray:
    """Angle (rad) between body z and world z, (..., 4) -> (...). Frame-independent; used by the envelope."""
    q = np.asarray(q_enu_flu, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    cos_tilt = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)  # R[2, 2]
    return np.arccos(np.clip(cos_tilt, -1.0, 1.0))
