"""Max aggregation of messages per receiving row, channel by channel, with its argmax and adjoint.

EdgeConv's aggregation ``out[r, c] = max_{m : dst[m] = r} msg[m, c]``: the messages grouped by
their receiving row in CSR form (``order`` lists message indices sorted by receiving row,
``offsets[r] .. offsets[r + 1]`` is row r's range of ``order``). The forward also keeps which
message won (``arg``), so the backward writes each message's gradient once, ``grad_msg[m, c] =
grad_out[r, c]`` where m won row r's channel c and 0 elsewhere, without comparing every message
with the row's maximum again. Ties go to the first message in ``order`` (a valid subgradient;
torch's ``scatter_reduce(amax)`` splits the gradient evenly between tied messages instead, which
gives the same sum). A row with no message gets 0 and ``arg = -1``.

Arrays (``M`` messages, ``R`` rows, ``C`` channels):

    msg       (M, C)  float   messages
    order     (M,)    int32   message indices sorted by receiving row (every message once)
    offsets   (R + 1,) int32  row r's messages are order[offsets[r]:offsets[r + 1]]
    out       (R, C)  float   the maximum per row and channel (0 for a row with no message)
    arg       (R, C)  int32   the winning message (-1 for a row with no message)
    grad_out  (R, C)  float   adjoint of ``out``
    grad_msg  (M, C)  float   adjoint of ``msg``: every entry written (no zeroing needed)

One thread per (row, channel), channels fastest, so a warp reads a message row's channels
contiguously; rows have a handful of messages (a triangle mesh's vertex degree + 1).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from ._common import PRECISIONS, launch

wp.set_module_options({"enable_backward": False})


@wp.kernel
def segment_max_kernel(
    msg: wp.array2d(dtype=Any),
    order: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=Any),
    arg: wp.array2d(dtype=wp.int32),
):
    r, c = wp.tid()
    start, end = offsets[r], offsets[r + 1]
    best = type(out[0, 0])(0.0)
    win = int(-1)
    for i in range(start, end):
        m = order[i]
        v = msg[m, c]
        if win < 0 or v > best:
            best = v
            win = m
    out[r, c] = best
    arg[r, c] = win


@wp.kernel
def segment_max_backward_kernel(
    grad_out: wp.array2d(dtype=Any),
    order: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    arg: wp.array2d(dtype=wp.int32),
    grad_msg: wp.array2d(dtype=Any),
):
    r, c = wp.tid()
    g = grad_out[r, c]
    win = arg[r, c]
    zero = type(g)(0.0)
    for i in range(offsets[r], offsets[r + 1]):
        m = order[i]
        if m == win:
            grad_msg[m, c] = g
        else:
            grad_msg[m, c] = zero


for _s, *_ in PRECISIONS:
    wp.overload(segment_max_kernel, {"msg": wp.array2d(dtype=_s), "out": wp.array2d(dtype=_s)})
    wp.overload(segment_max_backward_kernel, {"grad_out": wp.array2d(dtype=_s), "grad_msg": wp.array2d(dtype=_s)})


def segment_max(msg, order, offsets, out, arg, stream=None) -> None:
    """out, arg (R, C) <- the per-row maximum of ``msg`` (M, C) over the CSR groups (module doc)."""
    launch(segment_max_kernel, (out.shape[0], out.shape[1]), [msg, order, offsets], [out, arg],
           device=out.device, stream=stream)


def segment_max_backward(grad_out, order, offsets, arg, grad_msg, stream=None) -> None:
    """grad_msg (M, C) <- grad_out (R, C) routed to each row's winning messages, 0 elsewhere."""
    launch(segment_max_backward_kernel, (grad_out.shape[0], grad_out.shape[1]), [grad_out, order, offsets, arg],
           [grad_msg], device=grad_out.device, stream=stream)
