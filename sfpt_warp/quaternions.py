"""Quaternion helpers in numpy float64, one set for the whole package.

Quaternions are **xyzw** (Warp's and glTF's order); ``quat_mul(a, b)`` is the Hamilton product
(rotate by b, then by a); matrices act on column vectors, ``v' = R v``. Everything broadcasts over
leading axes except :func:`matrix_to_quat` and :func:`slerp` (one rotation each). The torch
versions used inside the network are ``sfpt_warp.model.quat_mul`` / ``quaternion_to_matrix``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["align_quaternion_signs", "matrix_to_quat", "quat_conj", "quat_exp", "quat_log", "quat_mul",
           "quat_to_matrix", "slerp"]


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (rotate by b, then a) of (..., 4) xyzw quaternions."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], -1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse for unit quaternions) of (..., 4) xyzw."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) (axis × angle, radians, angle ≤ π) of unit quaternions (..., 4)."""
    q = np.where(q[..., 3:4] < 0, -q, q)  # shortest arc
    v, w = q[..., :3], np.clip(q[..., 3], -1.0, 1.0)
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # angle / s -> 2 / w as s -> 0 (series of 2 atan2(s, w) / s)
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0 / np.maximum(w, 1e-12))
    return v * scale[..., None]


def quat_exp(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) xyzw of rotation vectors (..., 3)."""
    a = np.linalg.norm(r, axis=-1)
    half = 0.5 * a
    # sin(a/2) / a -> 1/2 as a -> 0
    k = np.where(a > 1e-12, np.sin(half) / np.maximum(a, 1e-300), 0.5 - a * a / 48.0)
    return np.concatenate([r * k[..., None], np.cos(half)[..., None]], -1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) float64 rotation matrices of (..., 4) xyzw quaternions (normalised here; zero
    quaternions give the identity)."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(n > 1e-12, q / np.where(n > 1e-12, n, 1.0), np.array([0.0, 0.0, 0.0, 1.0]))
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """xyzw unit quaternion of a (3, 3) rotation matrix (Shepperd's method), w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Shortest-path spherical interpolation of two xyzw quaternions, ``a`` in [0, 1]; unit result."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly parallel: normalised lerp is exact to float precision
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(d, 1.0))
    s = np.sin(theta)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / s


def align_quaternion_signs(q: np.ndarray) -> np.ndarray:
    """(T, ..., 4): flip frames so that consecutive quaternions have a non-negative dot product.

    The rotations are unchanged (q ≡ -q); the sequence becomes continuous in R⁴ (the short way
    for LINEAR / slerp interpolation between keyframes).
    """
    q = np.array(q, dtype=np.float64, copy=True)
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1.0
    return q
