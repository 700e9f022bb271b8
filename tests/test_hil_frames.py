"""ENU/FLU <-> NED/FRD conversions (hil.frames) against independent constructions."""

import numpy as np
import pytest

from hil import frames
from quadrace.rotations import quat_from_axis_angle, quat_from_yaw, quat_to_matrix

RNG = np.random.default_rng(0)


def _random_quats(n):
    axis = RNG.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return quat_from_axis_angle(axis, RNG.uniform(0, np.pi, n))


def test_vector_maps_match_matrices_and_are_involutions():
    v = RNG.normal(size=(50, 3))
    np.testing.assert_allclose(frames.enu_to_ned(v), v @ frames.ENU_TO_NED.T)
    np.testing.assert_allclose(frames.flu_to_frd(v), v @ frames.FLU_TO_FRD.T)
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    # named directions: east -> NED y, up -> NED -z, left -> FRD -y
    np.testing.assert_allclose(frames.enu_to_ned([1.0, 0, 0]), [0, 1, 0])
    np.testing.assert_allclose(frames.enu_to_ned([0, 0, 1.0]), [0, 0, -1])
    np.testing.assert_allclose(frames.flu_to_frd([0, 1.0, 0]), [0, -1, 0])


def test_quaternion_conversion_equals_matrix_sandwich():
    q = _random_quats(100)
    q_ned = frames.quat_enu_flu_to_ned_frd(q)
    R_expected = frames.ENU_TO_NED @ quat_to_matrix(q) @ frames.FLU_TO_FRD
    np.testing.assert_allclose(quat_to_matrix(q_ned), R_expected, atol=1e-12)
    assert np.all(q_ned[:, 0] >= 0)
    # round trip (up to sign)
    back = frames.quat_ned_frd_to_enu_flu(q_ned)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)


def test_rotated_vectors_commute_with_conversion():
    q = _random_quats(20)
    v_body = RNG.normal(size=(20, 3))
    v_world_enu = np.einsum("bij,bj->bi", quat_to_matrix(q), v_body)
    R_ned = quat_to_matrix(frames.quat_enu_flu_to_ned_frd(q))
    np.testing.assert_allclose(np.einsum("bij,bj->bi", R_ned, frames.flu_to_frd(v_body)),
                               frames.enu_to_ned(v_world_enu), atol=1e-12)


@pytest.mark.parametrize("yaw_enu_deg, yaw_ned_deg", [(0, 90), (90, 0), (180, -90), (-90, 180)])
def test_level_yaw_maps_to_px4_heading(yaw_enu_deg, yaw_ned_deg):
    """Facing east in ENU (yaw 0) is heading 90 deg in NED; facing north (yaw 90) is heading 0."""
    q = quat_from_yaw(np.radians(yaw_enu_deg))
    rpy = frames.euler_from_quat_ned_frd(frames.quat_enu_flu_to_ned_frd(q))
    np.testing.assert_allclose(rpy[:2], 0.0, atol=1e-12)
    diff = (rpy[2] - np.radians(yaw_ned_deg) + np.pi) % (2 * np.pi) - np.pi
    assert abs(diff) < 1e-9


def test_tilt_angle():
    assert frames.tilt_angle(np.array([1.0, 0, 0, 0])) == pytest.approx(0.0)
    q = quat_from_axis_angle(np.array([1.0, 0, 0]), np.radians(30))
    assert frames.tilt_angle(q) == pytest.approx(np.radians(30))
    q = quat_from_axis_angle(np.array([0.0, 1, 0]), np.radians(170))
    assert frames.tilt_angle(q) == pytest.approx(np.radians(170))
