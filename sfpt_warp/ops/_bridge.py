"""Shared torch <-> Warp plumbing for the ops in ``sfpt_warp.ops``.

Every op follows the same pattern::

    with launch_scope(verts):                      # Warp device + torch's current CUDA stream
        wv = to_warp(verts, "vec3")                # zero-copy view, no Warp gradient attached
        out = torch.empty(..., device=verts.device, dtype=verts.dtype)
        sfpt_kernels.xxx.launch(..., to_warp(out, "vec3"))

and its ``backward`` is decorated with :func:`once_differentiable` so that a double
backward raises a clear error instead of silently returning wrong second derivatives.

Views are made with ``requires_grad=False``: gradients are passed to the explicit adjoint
kernels as ordinary arrays, so nothing is ever written into a torch leaf's ``.grad`` by Warp.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch
import warp as wp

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
    (torch.float32, "quat"): wp.quatf,
    (torch.float64, "quat"): wp.quatd,
    (torch.int32, "scalar"): wp.int32,
}
_TRAILING = {"scalar": (), "vec3": (3,), "mat33": (3, 3), "quat": (4,)}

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


def counts_or_full(n: torch.Tensor | None, batch: int, full: int, device: torch.device, name: str) -> torch.Tensor:
    """Per-mesh counts as a contiguous int32 (B,) tensor on ``device``; ``None`` -> all ``full`` valid.

    Raises ValueError if the shape is not (B,) or a count is outside [0, full].
    """
    if n is None:
        return torch.full((batch,), full, dtype=torch.int32, device=device)
    n = torch.as_tensor(n)
    if n.shape != (batch,):
        raise ValueError(f"{name} must have shape ({batch},), got {tuple(n.shape)}")
    if n.dtype.is_floating_point or n.dtype.is_complex or n.dtype == torch.bool:
        raise ValueError(f"{name} must be an integer tensor, got {n.dtype}")
    if batch and (int(n.min()) < 0 or int(n.max()) > full):
        raise ValueError(f"{name} must lie in [0, {full}], got values in [{int(n.min())}, {int(n.max())}]")
    return n.to(device=device, dtype=torch.int32).contiguous()


@contextlib.contextmanager
def launch_scope(t: torch.Tensor) -> Iterator[wp.Device]:
    """Context for Warp launches on ``t``'s device: yields the Warp device.

    On CUDA, Warp launches go to torch's *current* stream of that device (so they are ordered with
    the surrounding torch work without extra synchronisation); on CPU nothing is needed.
    """
    device = warp_device(t.device)
    if device.is_cuda:
        with wp.ScopedDevice(device), wp.ScopedStream(wp.stream_from_torch(t.device), sync_enter=False):
            yield device
    else:
        yield device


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
