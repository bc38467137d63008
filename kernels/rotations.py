"""Warp functions for rotations: unit quaternions (x, y, z, w) <-> 3x3 matrices, and their VJPs.

Conventions: quaternions are **xyzw** (Warp's order, ``q[3]`` is the real part); matrices act on
column vectors (``v' = R v``). ``quat_to_mat33`` uses the unit-quaternion formula and does not
normalise ``q`` (callers pass unit quaternions; the gradient is that of this formula). All
functions are generic over float32 / float64.
"""

from __future__ import annotations

from typing import Any

import warp as wp


@wp.func
def quat_to_mat33(q: Any):
    """Rotation matrix of a unit quaternion q = (x, y, z, w): the standard formula

        [[1-2(y²+z²), 2(xy-zw),   2(xz+yw)],
         [2(xy+zw),   1-2(x²+z²), 2(yz-xw)],
         [2(xz-yw),   2(yz+xw),   1-2(x²+y²)]]
    """
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    one = type(x)(1.0)
    two = type(x)(2.0)
    return wp.matrix(
        one - two * (y * y + z * z), two * (x * y - z * w), two * (x * z + y * w),
        two * (x * y + z * w), one - two * (x * x + z * z), two * (y * z - x * w),
        two * (x * z - y * w), two * (y * z + x * w), one - two * (x * x + y * y),
        shape=(3, 3),
    )  # fmt: skip


@wp.func
def quat_to_mat33_vjp(q: Any, g: Any):
    """Vector-Jacobian product of ``quat_to_mat33``: returns dL/dq (a quaternion, xyzw) given
    g = dL/dR (3x3), i.e. ``dq_c = Σ_ij g_ij ∂R_ij/∂q_c``."""
    x = q[0]
    y = q[1]
    z = q[2]
    w = q[3]
    two = type(x)(2.0)
    four = type(x)(4.0)
    dx = two * (y * (g[0, 1] + g[1, 0]) + z * (g[0, 2] + g[2, 0]) + w * (g[2, 1] - g[1, 2])) - four * x * (g[1, 1] + g[2, 2])
    dy = two * (x * (g[0, 1] + g[1, 0]) + z * (g[1, 2] + g[2, 1]) + w * (g[0, 2] - g[2, 0])) - four * y * (g[0, 0] + g[2, 2])
    dz = two * (x * (g[0, 2] + g[2, 0]) + y * (g[1, 2] + g[2, 1]) + w * (g[1, 0] - g[0, 1])) - four * z * (g[0, 0] + g[1, 1])
    dw = two * (x * (g[2, 1] - g[1, 2]) + y * (g[0, 2] - g[2, 0]) + z * (g[1, 0] - g[0, 1]))
    return wp.quaternion(dx, dy, dz, dw)


@wp.func
def rotation_of(r: wp.mat33f):
    """A rotation given as a float32 matrix is returned as is (overload set with ``quat``)."""
    return r


@wp.func
def rotation_of(r: wp.mat33d):
    """A rotation given as a float64 matrix is returned as is."""
    return r


@wp.func
def rotation_of(r: wp.quatf):
    """A float32 unit quaternion (xyzw) as its rotation matrix."""
    return quat_to_mat33(r)


@wp.func
def rotation_of(r: wp.quatd):
    """A float64 unit quaternion (xyzw) as its rotation matrix."""
    return quat_to_mat33(r)


@wp.func
def rotation_vjp(r: wp.mat33f, g: wp.mat33f):
    """dL/dr for a matrix rotation: the matrix gradient itself."""
    return g


@wp.func
def rotation_vjp(r: wp.mat33d, g: wp.mat33d):
    """dL/dr for a matrix rotation: the matrix gradient itself."""
    return g


@wp.func
def rotation_vjp(r: wp.quatf, g: wp.mat33f):
    """dL/dq for a quaternion rotation, from g = dL/dR."""
    return quat_to_mat33_vjp(r, g)


@wp.func
def rotation_vjp(r: wp.quatd, g: wp.mat33d):
    """dL/dq for a quaternion rotation, from g = dL/dR."""
    return quat_to_mat33_vjp(r, g)
