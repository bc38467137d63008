"""Edge-length residuals between a predicted and a reference mesh, with an explicit adjoint.

Per valid edge e = (i, j) of mesh b:

    plain:    r_be = | ‖x̂_i − x̂_j‖ − ‖x_i − x_j‖ |
    squared:  r_be = | ‖x̂_i − x̂_j‖² − ‖x_i − x_j‖² |

Padded edges (e >= n_edges[b]) give 0. Gradients use sign(0) = 0 and, for the plain variant,
the unit direction 0 for a zero-length edge (a subgradient), so they are finite everywhere.

Arrays (batch first; ``Be`` is 1 for edges shared by the batch, else B):

    pred     (B, N)     vec3    predicted vertices x̂
    rest     (B, N)     vec3    reference vertices x
    edges    (Be, E, 2) int32 | int64   local vertex indices (only valid edges are read)
    n_edges  (B,)       int32   valid edges per mesh, clamped to [0, E]; size 0 = all E valid
    out      (B, E)     float   residual per edge
    bad      (1,) | (0,) int32  set to 1 where a valid edge has an index outside [0, N)

A valid edge with an index outside [0, N) is never dereferenced: its residual is 0, it gets no
gradient, and ``bad[0]`` (when ``bad`` has size 1) is set to 1, so the caller can report the
error without checking the indices on the host (the torch op reads the flag only where that is
free of a device sync: on CPU, or on CUDA in debug mode).

The backward scatters each edge's gradient onto its two vertices with atomic adds (a vertex has
a handful of edges, so contention is low; float results may vary in the last bits on GPU).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from ._common import PRECISIONS, active_tape, grad_or_none, launch, or_empty, valid_count, with_grad

wp.set_module_options({"enable_backward": False})


@wp.func
def _length_term(d: Any, squared: int):
    """‖d‖ (plain) or ‖d‖² (squared)."""
    sq = wp.dot(d, d)
    if squared != 0:
        return sq
    return wp.sqrt(sq)


@wp.func
def _length_grad(d: Any, squared: int):
    """d(‖d‖)/dd = d/‖d‖ (0 at d = 0), or d(‖d‖²)/dd = 2 d."""
    if squared != 0:
        return type(d[0])(2.0) * d
    n = wp.length(d)
    if n > type(n)(0.0):
        return d / n
    return type(d)()


@wp.func
def _sign(x: Any):
    """sign(x) with sign(0) = 0."""
    zero = type(x)(0.0)
    if x > zero:
        return type(x)(1.0)
    if x < zero:
        return type(x)(-1.0)
    return zero


@wp.func
def _in_range(i: int, j: int, n: int):
    """Both vertex indices in [0, n)."""
    return i >= 0 and j >= 0 and i < n and j < n


@wp.kernel
def edge_residual_kernel(
    pred: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    edges: wp.array3d(dtype=Any),
    n_edges: wp.array(dtype=wp.int32),
    squared: int,
    out: wp.array2d(dtype=Any),
    bad: wp.array(dtype=wp.int32),
):
    """Thread (b, e): out = |len(x̂_i − x̂_j) − len(x_i − x_j)|, 0 for padded (and bad) edges."""
    b, e = wp.tid()
    if e >= valid_count(n_edges, b, out.shape[1]):
        out[b, e] = out.dtype(0.0)
        return
    be = wp.min(b, edges.shape[0] - 1)
    i = int(edges[be, e, 0])
    j = int(edges[be, e, 1])
    if not _in_range(i, j, pred.shape[1]):
        out[b, e] = out.dtype(0.0)
        if bad.shape[0] > 0:
            bad[0] = 1
        return
    r = _length_term(pred[b, i] - pred[b, j], squared) - _length_term(rest[b, i] - rest[b, j], squared)
    out[b, e] = wp.abs(r)


@wp.kernel
def edge_residual_grad_kernel(
    adj_out: wp.array2d(dtype=Any),
    pred: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    edges: wp.array3d(dtype=Any),
    n_edges: wp.array(dtype=wp.int32),
    squared: int,
    adj_pred: wp.array2d(dtype=Any),
    adj_rest: wp.array2d(dtype=Any),
):
    """Thread (b, e): scatter g_e · sign(r) · (±∂len) onto both vertices of the edge, for the
    non-empty adjoint arrays (bad edges are skipped)."""
    b, e = wp.tid()
    if e >= valid_count(n_edges, b, adj_out.shape[1]):
        return
    be = wp.min(b, edges.shape[0] - 1)
    i = int(edges[be, e, 0])
    j = int(edges[be, e, 1])
    if not _in_range(i, j, pred.shape[1]):
        return
    dp = pred[b, i] - pred[b, j]
    dr = rest[b, i] - rest[b, j]
    r = _length_term(dp, squared) - _length_term(dr, squared)
    g = adj_out[b, e] * _sign(r)
    if adj_pred.shape[0] > 0:
        gp = g * _length_grad(dp, squared)
        wp.atomic_add(adj_pred, b, i, gp)
        wp.atomic_sub(adj_pred, b, j, gp)
    if adj_rest.shape[0] > 0:
        gr = g * _length_grad(dr, squared)
        wp.atomic_sub(adj_rest, b, i, gr)
        wp.atomic_add(adj_rest, b, j, gr)


def _declare_overloads():
    a1 = wp.array(dtype=wp.int32)
    for s, v3, _, _ in PRECISIONS:
        v2 = wp.array2d(dtype=v3)
        for index in (wp.int32, wp.int64):
            e3 = wp.array3d(dtype=index)
            wp.overload(edge_residual_kernel, [v2, v2, e3, a1, int, wp.array2d(dtype=s), a1])
            wp.overload(edge_residual_grad_kernel, [wp.array2d(dtype=s), v2, v2, e3, a1, int, v2, v2])


_declare_overloads()


def edge_residual_forward(pred: wp.array, rest: wp.array, edges: wp.array, n_edges: wp.array,
                          squared: bool, out: wp.array, bad: wp.array | None = None,
                          stream=None) -> None:  # fmt: skip
    """Write the per-edge residuals out (B,E); ``bad`` (1,) int32, if given, is set to 1 when a
    valid edge holds an out-of-range index (never cleared here). No tape recording. 1 launch."""
    B, E = out.shape
    launch(edge_residual_kernel, (B, E), [pred, rest, edges, n_edges, int(squared)],
           [out, or_empty(bad, wp.int32, 1, pred.device)], pred.device, stream)  # fmt: skip


def edge_residual_backward(adj_out: wp.array, pred: wp.array, rest: wp.array, edges: wp.array,
                           n_edges: wp.array, squared: bool, adj_pred: wp.array | None = None,
                           adj_rest: wp.array | None = None, stream=None) -> None:  # fmt: skip
    """Accumulate dL/dpred and dL/drest (B,N) vec3 into the non-None adjoints, given adj_out (B,E).
    1 launch."""
    if adj_pred is None and adj_rest is None:
        return
    B, E = adj_out.shape
    launch(edge_residual_grad_kernel, (B, E), [adj_out, pred, rest, edges, n_edges, int(squared)],
           [or_empty(adj_pred, pred.dtype, 2, pred.device), or_empty(adj_rest, rest.dtype, 2, pred.device)],
           pred.device, stream)  # fmt: skip


def edge_residuals(pred: wp.array, rest: wp.array, edges: wp.array, n_edges: wp.array,
                   out: wp.array, squared: bool = False) -> None:  # fmt: skip
    """Per-edge residuals out (B,E) (see the module docstring).

    Inside a ``wp.Tape``, records a backward that accumulates into ``pred.grad`` / ``rest.grad``
    (those created with ``requires_grad=True``), reading ``out.grad``.
    """
    edge_residual_forward(pred, rest, edges, n_edges, squared, out)
    tape = active_tape()
    inputs = with_grad(pred, rest)
    if tape is None or not inputs or not out.requires_grad:
        return

    def backward():
        edge_residual_backward(out.grad, pred, rest, edges, n_edges, squared, grad_or_none(pred), grad_or_none(rest))

    tape.record_func(backward, [*inputs, out])
