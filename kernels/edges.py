"""Edge-length residuals between a predicted and a reference mesh, with an explicit adjoint.

Per valid edge e = (i, j) of mesh b:

    plain:    r_be = | ‖x̂_i − x̂_j‖ − ‖x_i − x_j‖ |
    squared:  r_be = | ‖x̂_i − x̂_j‖² − ‖x_i − x_j‖² |

Padded edges (e >= n_edges[b]) give 0. Gradients use sign(0) = 0 and, for the plain variant,
the unit direction 0 for a zero-length edge (a subgradient), so they are finite everywhere.

Arrays (batch first; ``Be`` is 1 for edges shared by the batch, else B):

    pred     (B, N)     vec3    predicted vertices x̂
    rest     (B, N)     vec3    reference vertices x
    edges    (Be, E, 2) int32   local vertex indices (only valid edges are read)
    n_edges  (B,)       int32   valid edges per mesh
    out      (B, E)     float   residual per edge

The backward scatters each edge's gradient onto its two vertices with atomic adds (a vertex has
a handful of edges, so contention is low; float results may vary in the last bits on GPU).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from ._common import active_tape, grad_or_none, or_empty, overload_all, with_grad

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


@wp.kernel
def edge_residual_kernel(
    pred: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    edges: wp.array3d(dtype=wp.int32),
    n_edges: wp.array(dtype=wp.int32),
    squared: int,
    out: wp.array2d(dtype=Any),
):
    """Thread (b, e): out = |len(x̂_i − x̂_j) − len(x_i − x_j)|, 0 for padded edges."""
    b, e = wp.tid()
    if e >= n_edges[b]:
        out[b, e] = out.dtype(0.0)
        return
    be = wp.min(b, edges.shape[0] - 1)
    i = edges[be, e, 0]
    j = edges[be, e, 1]
    r = _length_term(pred[b, i] - pred[b, j], squared) - _length_term(rest[b, i] - rest[b, j], squared)
    out[b, e] = wp.abs(r)


@wp.kernel
def edge_residual_grad_kernel(
    adj_out: wp.array2d(dtype=Any),
    pred: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    edges: wp.array3d(dtype=wp.int32),
    n_edges: wp.array(dtype=wp.int32),
    squared: int,
    adj_pred: wp.array2d(dtype=Any),
    adj_rest: wp.array2d(dtype=Any),
):
    """Thread (b, e): scatter g_e · sign(r) · (±∂len) onto both vertices of the edge, for the
    non-empty adjoint arrays."""
    b, e = wp.tid()
    if e >= n_edges[b]:
        return
    be = wp.min(b, edges.shape[0] - 1)
    i = edges[be, e, 0]
    j = edges[be, e, 1]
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


def _args_residual(s, v3, m33, q):
    return [wp.array2d(dtype=v3), wp.array2d(dtype=v3), wp.array3d(dtype=wp.int32), wp.array(dtype=wp.int32), int,
            wp.array2d(dtype=s)]  # fmt: skip


def _args_grad(s, v3, m33, q):
    return [wp.array2d(dtype=s), wp.array2d(dtype=v3), wp.array2d(dtype=v3), wp.array3d(dtype=wp.int32),
            wp.array(dtype=wp.int32), int, wp.array2d(dtype=v3), wp.array2d(dtype=v3)]  # fmt: skip


overload_all(edge_residual_kernel, _args_residual)
overload_all(edge_residual_grad_kernel, _args_grad)


def edge_residual_forward(pred: wp.array, rest: wp.array, edges: wp.array, n_edges: wp.array,
                          squared: bool, out: wp.array) -> None:  # fmt: skip
    """Write the per-edge residuals out (B,E). No tape recording."""
    B, E = out.shape
    wp.launch(edge_residual_kernel, dim=(B, E), inputs=[pred, rest, edges, n_edges, int(squared)],
              outputs=[out], device=pred.device, record_tape=False)  # fmt: skip


def edge_residual_backward(adj_out: wp.array, pred: wp.array, rest: wp.array, edges: wp.array,
                           n_edges: wp.array, squared: bool, adj_pred: wp.array | None = None,
                           adj_rest: wp.array | None = None) -> None:  # fmt: skip
    """Accumulate dL/dpred and dL/drest (B,N) vec3 into the non-None adjoints, given adj_out (B,E)."""
    if adj_pred is None and adj_rest is None:
        return
    B, E = adj_out.shape
    wp.launch(edge_residual_grad_kernel, dim=(B, E), inputs=[adj_out, pred, rest, edges, n_edges, int(squared)],
              outputs=[or_empty(adj_pred, pred.dtype, 2, pred.device), or_empty(adj_rest, rest.dtype, 2, pred.device)],
              device=pred.device, record_tape=False)  # fmt: skip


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
