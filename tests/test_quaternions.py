"""The numpy quaternion helpers (sfpt_warp.quaternions) against rotation matrices and scipy."""

import numpy as np
from scipy.spatial.transform import Rotation

from sfpt_warp.quaternions import (align_quaternion_signs, matrix_to_quat, quat_conj, quat_exp, quat_log,
                                   quat_mul, quat_to_matrix, slerp)

Q = Rotation.random(64, random_state=4).as_quat()  # xyzw, like ours


def test_product_composes_rotations_and_conjugate_inverts():
    a, b = Q[:32], Q[32:]
    np.testing.assert_allclose(quat_to_matrix(quat_mul(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12)
    np.testing.assert_allclose(np.abs(quat_mul(a, quat_conj(a))), np.tile([0, 0, 0, 1.0], (32, 1)), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(Q), Rotation.from_quat(Q).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(quat_to_matrix(np.zeros(4)), np.eye(3))  # zero quaternion: identity


def test_log_exp_and_matrix_round_trips_including_180_degrees():
    r = quat_log(Q)
    np.testing.assert_allclose(r, Rotation.from_quat(Q).as_rotvec(), atol=1e-10)
    np.testing.assert_allclose(quat_to_matrix(quat_exp(r)), quat_to_matrix(Q), atol=1e-12)
    for R in [*quat_to_matrix(Q[:8]), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]:
        q = matrix_to_quat(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)


def test_slerp_halfway_and_sign_alignment():
    z90 = Rotation.from_euler("z", 90, degrees=True).as_quat()
    half = slerp(np.array([0, 0, 0, 1.0]), -z90, 0.5)  # the short way, whatever the sign
    np.testing.assert_allclose(quat_to_matrix(half), Rotation.from_euler("z", 45, degrees=True).as_matrix(), atol=1e-12)
    seq = np.stack([Q[:5] * s for s in (1, -1, 1, -1)])  # (4 frames, 5, 4), signs flipping
    al = align_quaternion_signs(seq)
    assert (np.sum(al[1:] * al[:-1], axis=-1) >= 0).all()
    np.testing.assert_allclose(quat_to_matrix(al), quat_to_matrix(seq), atol=1e-12)
