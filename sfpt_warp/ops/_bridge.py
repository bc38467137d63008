"""Shared torch <-> Warp plumbing for the ops in ``sfpt_warp.ops``.

Every op follows the same pattern::

    stream = warp_stream(verts.device)             # torch's current CUDA stream (None on CPU)
    wv = to_warp(verts, "vec3")                    # zero-copy view, no Warp gradient attached
    out = torch.empty(..., device=verts.device, dtype=verts.dtype)
    sfpt_kernels.xxx.launch(..., to_warp(out, "vec3"), stream=stream)

and its ``backward`` is decorated with :func:`once_differentiable` so that a double
backward raises a clear error instead of silently returning wrong second derivatives.

Views are made with ``requires_grad=False``: gradients are passed to the explicit adjoint
kernels as ordinary arrays, so nothing is ever written into a torch leaf's ``.grad`` by Warp.

Per-call cost is kept to the launches themselves: no device/stream scopes, no Warp
allocations (outputs and scratch come from torch's allocator, on torch's stream), no
device-to-host syncs. Value checks that would need a sync on CUDA (counts in range, edge
indices in range) run only where they are free (tensors on the CPU) or when debug checks are
on (:func:`set_debug_checks`, or the environment variable ``SFPT_DEBUG_CHECKS=1``); the
kernels clamp counts and skip out-of-range edges, so unchecked input is never read out of
bounds.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterator

import torch
import warp as wp

from sfpt_kernels._common import VEC12, ArrayView, empty_counts

wp.init()  # idempotent; wp.from_torch needs the runtime

# (torch dtype, kind) -> Warp dtype. "scalar" keeps the tensor's full shape; the other kinds
# consume the trailing (3,), (3, 3) or (4,) dimensions.
_WARP_DTYPES = {
    (torch.float32, "scalar"): wp.float32,
    (torch.float64, "scalar"): wp.float64,
    (torch.float32, "vec3"): wp.vec3f,
    (torch.float64, "vec3"): wp.vec3d,
    (torch.float32, "mat33"): wp.mat33f,
    (torch.float64, "mat33"): wp.mat33d,
    (torch.float64, "mat44"): wp.mat44d,
    (torch.float32, "quat"): wp.quatf,
    (torch.float64, "quat"): wp.quatd,
    (torch.float32, "vec12"): VEC12[wp.float32],
    (torch.float64, "vec12"): VEC12[wp.float64],
    (torch.int32, "scalar"): wp.int32,
    (torch.int64, "scalar"): wp.int64,
}
_TRAILING = {"scalar": (), "vec3": (3,), "mat33": (3, 3), "mat44": (4, 4), "quat": (4,), "vec12": (12,)}

FLOAT_DTYPES = (torch.float32, torch.float64)


def warp_device(device: torch.device | str) -> wp.Device:
    """Warp device of a torch device: CPU -> Warp "cpu", ``cuda:i`` -> Warp ``cuda:i``.

    A bare ``"cuda"`` resolves to torch's current CUDA device.
    """
    device = torch.device(device)
    if device.type == "cpu":
        return wp.get_device("cpu")
    if device.type == "cuda":
        index = torch.cuda.current_device() if device.index is None else device.index
        return wp.get_device(f"cuda:{index}")
    raise ValueError(f"unsupported torch device {device}: sfpt_warp ops run on CPU or CUDA tensors")


def warp_dtype(torch_dtype: torch.dtype, kind: str = "scalar"):
    """Warp dtype for a torch dtype viewed as ``kind`` ("scalar", "vec3", "mat33", "quat")."""
    try:
        return _WARP_DTYPES[(torch_dtype, kind)]
    except KeyError:
        raise ValueError(f"no Warp dtype for torch {torch_dtype} viewed as {kind!r}") from None


def to_warp(t: torch.Tensor, kind: str = "scalar") -> wp.array:
    """Zero-copy Warp view of ``t`` (made contiguous first if needed), without a gradient.

    ``kind`` = "vec3" / "mat33" / "quat" views a (..., 3) / (..., 3, 3) / (..., 4) tensor as an
    array of shape (...) of Warp vectors / matrices / quaternions (xyzw). The returned array
    keeps ``t`` (or its contiguous copy) alive.
    """
    trailing = _TRAILING[kind]
    if trailing and tuple(t.shape[-len(trailing):]) != trailing:
        raise ValueError(f"cannot view a tensor of shape {tuple(t.shape)} as {kind} (needs trailing {trailing})")
    t = t.detach()
    if not t.is_contiguous():
        t = t.contiguous()
    return wp.from_torch(t, dtype=warp_dtype(t.dtype, kind), requires_grad=False)


_VIEW_DEVICES: dict[torch.device, wp.Device] = {}


def to_view(t: torch.Tensor, kind: str = "scalar") -> ArrayView:
    """Zero-copy :class:`sfpt_kernels._common.ArrayView` of ``t`` for the kernel launch functions.

    Same meaning of ``kind`` as :func:`to_warp`, about half its cost (a Warp array descriptor
    instead of a ``wp.array``); the view keeps ``t`` (or its contiguous copy) alive. The ops use
    views internally; :func:`to_warp` is for code that wants a real ``wp.array``.
    """
    trailing = _TRAILING[kind]
    if trailing and tuple(t.shape[-len(trailing):]) != trailing:
        raise ValueError(f"cannot view a tensor of shape {tuple(t.shape)} as {kind} (needs trailing {trailing})")
    t = t.detach()
    if not t.is_contiguous():
        t = t.contiguous()
    dtype = warp_dtype(t.dtype, kind)
    shape = tuple(t.shape[: t.dim() - len(trailing)]) or (1,)
    desc = wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)
    return ArrayView(desc, dtype, shape, _view_device(t.device))


def _view_device(device: torch.device) -> wp.Device:
    """Warp device of a tensor's torch device (cached)."""
    wd = _VIEW_DEVICES.get(device)
    if wd is None:
        wd = _VIEW_DEVICES[device] = warp_device(device)
    return wd


def rows_view(t: torch.Tensor) -> ArrayView:
    """(B, N) view of a contiguous (B, N, K) float tensor as K-vectors (one per row), see
    ``sfpt_kernels.centroids.row_type``."""
    from sfpt_kernels.centroids import row_type

    t = t.detach().contiguous()
    dtype = row_type(t.shape[-1], warp_dtype(t.dtype))
    desc = wp.from_torch(t, dtype=dtype, requires_grad=False, return_ctype=True)
    return ArrayView(desc, dtype, tuple(t.shape[:-1]), _view_device(t.device))


_DEBUG_CHECKS = os.environ.get("SFPT_DEBUG_CHECKS", "").strip() not in ("", "0")


def set_debug_checks(enabled: bool) -> bool:
    """Turn on/off the value checks that cost a device sync on CUDA; returns the previous setting.

    Off by default (or ``SFPT_DEBUG_CHECKS=1`` in the environment). On CPU the checks always run.
    """
    global _DEBUG_CHECKS
    previous, _DEBUG_CHECKS = _DEBUG_CHECKS, bool(enabled)
    return previous


def debug_checks() -> bool:
    """Whether the sync-costing value checks are on (see :func:`set_debug_checks`)."""
    return _DEBUG_CHECKS


def checks_are_free(*tensors: torch.Tensor | None) -> bool:
    """True where value checks of ``tensors`` need no device sync (all on the CPU) or debug is on."""
    return _DEBUG_CHECKS or all(t is None or t.device.type == "cpu" for t in tensors)


def counts_or_none(n, batch: int, full: int, device: torch.device, name: str) -> torch.Tensor | None:
    """Per-mesh counts as a contiguous int32 (B,) tensor on ``device``, or None (all ``full`` valid).

    Raises ValueError if the shape is not (B,), the dtype is not an integer, or (where that is
    free of a sync, see :func:`checks_are_free`) a count is outside [0, full]. Unchecked counts
    are clamped to [0, full] by the kernels.
    """
    if n is None:
        return None
    n = torch.as_tensor(n)
    if n.shape != (batch,):
        raise ValueError(f"{name} must have shape ({batch},), got {tuple(n.shape)}")
    if n.dtype.is_floating_point or n.dtype.is_complex or n.dtype == torch.bool:
        raise ValueError(f"{name} must be an integer tensor, got {n.dtype}")
    if batch and checks_are_free(n):
        lo, hi = (int(v) for v in torch.aminmax(n))
        if lo < 0 or hi > full:
            raise ValueError(f"{name} must lie in [0, {full}], got values in [{lo}, {hi}]")
    return n.to(device=device, dtype=torch.int32).contiguous()


def counts_or_full(n: torch.Tensor | None, batch: int, full: int, device: torch.device, name: str) -> torch.Tensor:
    """Per-mesh counts as a contiguous int32 (B,) tensor on ``device``; ``None`` -> all ``full`` valid.

    Same checks as :func:`counts_or_none`.
    """
    n = counts_or_none(n, batch, full, device, name)
    return torch.full((batch,), full, dtype=torch.int32, device=device) if n is None else n


def counts_view(n: torch.Tensor | None, device: torch.device) -> wp.array | ArrayView:
    """View of counts from :func:`counts_or_none`; None -> a size-0 array ("all valid" to the kernels)."""
    if n is None:
        return empty_counts(warp_device(device))
    return to_view(n)


_STREAMS: dict[tuple[int, int], wp.Stream] = {}


def warp_stream(device: torch.device) -> wp.Stream | None:
    """Warp wrapper of torch's current CUDA stream on ``device`` (cached per stream); None on CPU.

    Pass it as ``stream=`` to the launches: they then run in order with the surrounding torch work
    without a ``wp.ScopedStream`` / ``wp.ScopedDevice`` per call (and without registering a new
    Warp stream object, an event create + destroy, each call).
    """
    if device.type != "cuda":
        return None
    ts = torch.cuda.current_stream(device)
    key = (ts.device_index, ts.cuda_stream)
    stream = _STREAMS.get(key)
    if stream is None:
        stream = _STREAMS[key] = wp.stream_from_torch(ts)  # keeps a reference to the torch stream
    return stream


@contextlib.contextmanager
def launch_scope(t: torch.Tensor) -> Iterator[wp.Device]:
    """Context for Warp launches on ``t``'s device that do not take ``stream=``: yields the Warp device.

    On CUDA, launches inside go to torch's *current* stream of that device; on CPU nothing is
    needed. The ops pass :func:`warp_stream` to the launches instead (cheaper).
    """
    device = warp_device(t.device)
    if device.is_cuda:
        with wp.ScopedDevice(device), wp.ScopedStream(warp_stream(t.device), sync_enter=False):
            yield device
    else:
        yield device


def needs_grad(*tensors: torch.Tensor | None) -> bool:
    """Whether autograd will need a backward: grad mode on and some tensor requires grad."""
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def check_same(tensors: dict[str, torch.Tensor], op: str) -> tuple[torch.device, torch.dtype]:
    """Check that named tensors share one floating dtype (float32/float64) and one device.

    Returns (device, dtype). Raises ValueError naming the op and the offending argument.
    """
    items = list(tensors.items())
    name0, t0 = items[0]
    if t0.dtype not in FLOAT_DTYPES:
        raise ValueError(f"{op}: {name0} must be float32 or float64, got {t0.dtype}")
    for name, t in items[1:]:
        if t.dtype != t0.dtype:
            raise ValueError(f"{op}: {name} has dtype {t.dtype} but {name0} has {t0.dtype}; use one float dtype")
        if t.device != t0.device:
            raise ValueError(f"{op}: {name} is on {t.device} but {name0} is on {t0.device}; use one device")
    return t0.device, t0.dtype


def once_differentiable(op: str):
    """Decorator for ``torch.autograd.Function.backward``: first derivatives only.

    Like ``torch.autograd.function.once_differentiable``, but differentiating the returned
    gradients again (``create_graph=True`` then backward) raises a RuntimeError that names ``op``.
    """
    message = (
        f"{op}: double backward is not supported (its Warp adjoint kernels give first derivatives "
        "only); use the plain-torch version in sfpt_warp.reference for higher-order gradients"
    ).encode()

    def decorate(backward):
        @functools.wraps(backward)
        def wrapper(ctx, *grads):
            with torch.no_grad():
                outputs = backward(ctx, *grads)
            if not torch.is_grad_enabled() or not any(isinstance(g, torch.Tensor) and g.requires_grad for g in grads):
                return outputs
            outputs_ = outputs if isinstance(outputs, tuple) else (outputs,)
            err_fn = torch._C._functions.DelayedError(message, len(outputs_))

            def fake_requires_grad(v):
                if v is None:
                    return None
                v = v.detach()
                v.requires_grad = True
                return v

            wrapped = err_fn(*[fake_requires_grad(v) for v in outputs_])
            if not isinstance(wrapped, tuple):
                wrapped = (wrapped,)
            return wrapped if isinstance(outputs, tuple) else wrapped[0]

        return wrapper

    return decorate
