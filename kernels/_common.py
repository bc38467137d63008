"""Small helpers shared by the kernel files: float32/float64 overloads and the active wp.Tape."""

from __future__ import annotations

import warp as wp

# (scalar, vec3, mat33, quat) for each float precision the kernels are compiled for.
PRECISIONS = (
    (wp.float32, wp.vec3f, wp.mat33f, wp.quatf),
    (wp.float64, wp.vec3d, wp.mat33d, wp.quatd),
)


def overload_all(kernel, make_args) -> None:
    """Declare ``kernel``'s float32 and float64 overloads up front.

    ``make_args(s, v3, m33, q)`` returns the kernel's argument types (list, or dict for the generic
    ones). Declaring both at import time puts them in one module build, so launching the second
    precision later does not trigger a re-compile.
    """
    for types in PRECISIONS:
        wp.overload(kernel, make_args(*types))


def scalar_of(array: wp.array):
    """Scalar Warp type (wp.float32 / wp.float64) of a float, vec3, mat33 or quat array."""
    dt = array.dtype
    return getattr(dt, "_wp_scalar_type_", dt)


def active_tape() -> wp.Tape | None:
    """The ``wp.Tape`` currently recording (inside ``with wp.Tape():``), else None.

    Warp has no public accessor; this reads the same runtime field as ``warp.utils`` does.
    """
    runtime = wp._src.context.runtime
    return None if runtime is None else runtime.tape


def with_grad(*arrays) -> list[wp.array]:
    """The arrays among ``arrays`` that are not None and carry a gradient (``requires_grad``)."""
    return [a for a in arrays if a is not None and a.requires_grad and a.grad is not None]


def grad_or_none(array: wp.array | None) -> wp.array | None:
    """``array.grad`` when the array requires a gradient, else None."""
    if array is None or not array.requires_grad:
        return None
    return array.grad


def or_empty(array: wp.array | None, dtype, ndim: int, device) -> wp.array:
    """``array``, or an empty array of the given dtype and ndim where it is None.

    Kernels skip an output of size 0; a typed empty array (unlike None) lets Warp pick the
    kernel overload.
    """
    if array is not None:
        return array
    return wp.empty((0,) * ndim, dtype=dtype, device=device)
