"""Small helpers shared by the kernel files: float32/float64 overloads, cached-overload launches,
per-mesh counts, and the active wp.Tape."""

from __future__ import annotations

import warp as wp

# (scalar, vec3, mat33, quat) for each float precision the kernels are compiled for.
PRECISIONS = (
    (wp.float32, wp.vec3f, wp.mat33f, wp.quatf),
    (wp.float64, wp.vec3d, wp.mat33d, wp.quatd),
)


# packed 3×4 affine transforms [R | o] (12 numbers, row-major), per float precision
VEC12 = {wp.float32: wp.types.vector(length=12, dtype=wp.float32), wp.float64: wp.types.vector(length=12, dtype=wp.float64)}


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
    key = (dtype, ndim, str(device))
    empty = _EMPTIES.get(key)
    if empty is None:  # size 0: nothing is ever written, so one cached array per type serves all calls
        empty = _EMPTIES[key] = wp.empty((0,) * ndim, dtype=dtype, device=device)
    return empty


_EMPTIES: dict = {}


class ArrayView:
    """A typed zero-copy view of existing memory, accepted by :func:`launch` wherever a kernel takes
    an array (and by the launch functions of this package in place of a ``wp.array``).

    It holds what the launch functions read of an array (``dtype``, ``ndim``, ``shape``,
    ``device``) and Warp's array descriptor (``wp.from_torch(..., return_ctype=True)`` makes one,
    keeping the tensor alive). Building one costs ~3 µs against ~6 µs for a ``wp.array``; the torch
    ops wrap ~80 tensors per fused training step.
    """

    __slots__ = ("descriptor", "device", "dtype", "ndim", "shape")

    def __init__(self, descriptor, dtype, shape: tuple, device):
        self.descriptor, self.dtype, self.shape, self.ndim = descriptor, dtype, shape, len(shape)
        self.device = device

    @property
    def requires_grad(self) -> bool:
        return False


# (kernel, argument type key...) -> the kernel's concrete overload for those argument types
_OVERLOADS: dict = {}


def _type_key(value):
    """Cheap hashable key of a launch argument's Warp type: (dtype, ndim) of an array, else its type."""
    if isinstance(value, (wp.array, ArrayView)):
        return value.dtype, value.ndim
    return type(value)


def _arg_type(value):
    """Warp type of a launch argument, as written in the overload declarations."""
    if isinstance(value, (wp.array, ArrayView)):
        return wp.array(dtype=value.dtype, ndim=value.ndim)
    return type(value)


def unwrap(value):
    """What ``wp.launch`` takes for a launch argument: an :class:`ArrayView`'s descriptor, else the value."""
    return value.descriptor if isinstance(value, ArrayView) else value


def launch(kernel, dim, inputs, outputs, device=None, stream=None, record_tape: bool = False,
           block_dim: int | None = None) -> None:  # fmt: skip
    """``wp.launch(kernel, ...)`` (not recorded on a tape unless ``record_tape``), on ``stream`` if given;
    ``wp.launch_tiled`` with thread blocks of ``block_dim`` when that is given.

    Arrays may be ``wp.array`` or :class:`ArrayView`. For a generic kernel the concrete overload
    matching the argument types is resolved once and cached: Warp otherwise re-infers it from
    the arguments on every launch (~25 µs of Python per launch, most of a small op's cost). The
    overloads themselves are declared at import time.
    """
    if kernel.is_generic:
        key = (kernel, *map(_type_key, inputs), *map(_type_key, outputs))
        ovl = _OVERLOADS.get(key)
        if ovl is None:
            types = [_arg_type(a) for a in (*inputs, *outputs)]
            ovl = _OVERLOADS[key] = kernel.get_overload(types) or kernel.add_overload(types)
        kernel = ovl
    kw = {"dim": dim, "inputs": [unwrap(a) for a in inputs], "outputs": [unwrap(a) for a in outputs],
          "device": device, "stream": stream, "record_tape": record_tape}  # fmt: skip
    if block_dim is None:
        wp.launch(kernel, **kw)
    else:
        wp.launch_tiled(kernel, block_dim=block_dim, **kw)


def empty_counts(device) -> wp.array:
    """Counts array of size 0: "every row is valid" (what the kernels' ``valid_count`` reads)."""
    return or_empty(None, wp.int32, 1, device)


@wp.func
def valid_count(counts: wp.array(dtype=wp.int32), b: int, full: int):
    """Valid rows of mesh ``b``: ``counts[b]`` clamped to [0, full]; ``full`` if ``counts`` is empty.

    The clamp keeps a kernel in bounds whatever the counts hold, so the torch ops need not
    check counts on the host (a device-to-host sync) on every call.
    """
    if counts.shape[0] == 0:
        return full
    return wp.clamp(counts[b], 0, full)
