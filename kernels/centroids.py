"""Part centroids (weighted vertex means) with an explicit adjoint.

    C_bk = (Σ_i w_bik v_bi + ε m_b) / (Σ_i w_bik + ε),   m_b = mean of the valid vertices of mesh b

over the valid vertices i < n_verts[b]. With ε = 1e-6 an empty part (Σ_i w_ik = 0) gets the mesh
mean: a finite centre with finite gradients. A mesh with no valid vertex gets C = 0.

Arrays (batch first; ``Bw`` is 1 for weights shared by the batch, else B):

    verts     (B, N)     vec3    vertex positions (rows i >= n_verts[b] are padding)
    weights   (Bw, N, K) float   part weights
    n_verts   (B,)       int32   valid vertices per mesh, clamped to [0, N]; size 0 = all N valid
    centres   (B, K)     vec3    output C
    denom     (B, K)     float   output Σ_i w_ik + ε (kept for the backward)

Forward reductions over N run in two passes without atomics: partial sums per chunk of
``CHUNK`` vertices (B × chunks × K threads), then per part over the chunks (B × K threads).
Backward, with G = dL/dC:

    dL/dv_i  = Σ_k (w_ik + ε/n) / D_k · G_k          (B × N threads)
    dL/dw_ik = G_k · (v_i − C_k) / D_k               (Bw × N × K threads; summed over the batch
                                                      when the weights are shared)
"""

from __future__ import annotations

from typing import Any

import warp as wp

from ._common import PRECISIONS, active_tape, grad_or_none, launch, overload_all, scalar_of, valid_count, with_grad

wp.set_module_options({"enable_backward": False})

EPS = 1e-6
CHUNK = 256


@wp.kernel
def centroid_partials_kernel(
    verts: wp.array2d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    chunk: int,
    part_wv: wp.array3d(dtype=Any),
    part_w: wp.array3d(dtype=Any),
    part_v: wp.array2d(dtype=Any),
):
    """Thread (b, c, k): Σ w_ik v_i and Σ w_ik over chunk c; thread k = 0 also Σ v_i."""
    b, c, k = wp.tid()
    wb = wp.min(b, weights.shape[0] - 1)
    swv = part_wv.dtype()
    sw = part_w.dtype(0.0)
    sv = part_v.dtype()
    i_begin = c * chunk
    i_end = wp.min((c + 1) * chunk, valid_count(n_verts, b, verts.shape[1]))
    # two independent accumulator sets (even / odd rows): the sums are latency-bound otherwise
    swv1 = part_wv.dtype()
    sw1 = part_w.dtype(0.0)
    i_pairs = i_begin + ((wp.max(i_end - i_begin, 0) // 2) * 2)
    for i in range(i_begin, i_pairs, 2):
        w0 = weights[wb, i, k]
        w1 = weights[wb, i + 1, k]
        swv += w0 * verts[b, i]
        swv1 += w1 * verts[b, i + 1]
        sw += w0
        sw1 += w1
    for i in range(i_pairs, i_end):
        w = weights[wb, i, k]
        swv += w * verts[b, i]
        sw += w
    part_wv[b, c, k] = swv + swv1
    part_w[b, c, k] = sw + sw1
    if k == 0:  # the plain vertex sum once per chunk, not once per part
        for i in range(c * chunk, i_end):
            sv += verts[b, i]
        part_v[b, c] = sv


@wp.kernel
def centroid_finish_kernel(
    part_wv: wp.array3d(dtype=Any),
    part_w: wp.array3d(dtype=Any),
    part_v: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    n_rows: int,
    eps: Any,
    centres: wp.array2d(dtype=Any),
    denom: wp.array2d(dtype=Any),
):
    """Thread (b, k): C = (Σ w v + ε m) / (Σ w + ε) from the chunk partials (n_rows = N)."""
    b, k = wp.tid()
    swv = part_wv[b, 0, k]
    sw = part_w[b, 0, k]
    sv = part_v[b, 0]
    for c in range(1, part_w.shape[1]):
        swv += part_wv[b, c, k]
        sw += part_w[b, c, k]
        sv += part_v[b, c]
    n = wp.max(valid_count(n_verts, b, n_rows), 1)
    mean = sv / type(eps)(n)
    d = sw + eps
    centres[b, k] = (swv + eps * mean) / d
    denom[b, k] = d


@wp.kernel
def centroid_grad_verts_kernel(
    adj_centres: wp.array2d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    denom: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    eps: Any,
    adj_verts: wp.array2d(dtype=Any),
):
    """Thread (b, i): adj_v_i += Σ_k (w_ik + ε/n) / D_k · G_k."""
    b, i = wp.tid()
    n = valid_count(n_verts, b, adj_verts.shape[1])
    if i >= n:
        return
    wb = wp.min(b, weights.shape[0] - 1)
    e_n = eps / type(eps)(n)
    acc = adj_verts[b, i]
    for k in range(weights.shape[2]):
        acc += ((weights[wb, i, k] + e_n) / denom[b, k]) * adj_centres[b, k]
    adj_verts[b, i] = acc


@wp.kernel
def centroid_grad_weights_kernel(
    adj_centres: wp.array2d(dtype=Any),
    verts: wp.array2d(dtype=Any),
    centres: wp.array2d(dtype=Any),
    denom: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    adj_weights: wp.array3d(dtype=Any),
):
    """Thread (bw, i, k): adj_w += Σ_b G_bk · (v_bi − C_bk) / D_bk over the batch members b
    using weight row bw (all of them when the weights are shared)."""
    bw, i, k = wp.tid()
    b_begin = bw
    b_end = bw + 1
    if adj_weights.shape[0] == 1:
        b_begin = 0
        b_end = verts.shape[0]
    acc = adj_weights[bw, i, k]
    for b in range(b_begin, b_end):
        if i < valid_count(n_verts, b, verts.shape[1]):
            acc += wp.dot(adj_centres[b, k], verts[b, i] - centres[b, k]) / denom[b, k]
    adj_weights[bw, i, k] = acc


ROWS_MAX_PARTS = 64  # the CPU rows kernel keeps 4·K running sums in registers: only for K up to this

_ROW_TYPES: dict = {}
_ROWS_KERNELS: dict = {}


def row_type(n_parts: int, scalar):
    """Warp vector type of one weight row (K = ``n_parts`` numbers of ``scalar``), for row views."""
    key = (n_parts, scalar)
    if key not in _ROW_TYPES:
        _ROW_TYPES[key] = wp.types.vector(length=n_parts, dtype=scalar)
    return _ROW_TYPES[key]


def _make_rows_kernel(n_parts: int):
    """CPU partial sums for K = ``n_parts``: thread (b, c) walks chunk c's rows in memory order,
    each weight row loaded as one K-vector, the running sums Σ w v_x, Σ w v_y, Σ w v_z, Σ w kept
    as K-vectors in registers (vectorised multiply-adds). Same outputs as
    :func:`centroid_partials_kernel`, whose (b, c, k) layout suits the GPU but on a sequential
    CPU thread reads the weights with a stride of K and waits on one running sum (~8x slower)."""

    @wp.kernel(enable_backward=False, module="unique")
    def centroid_partials_rows_kernel(
        verts: wp.array2d(dtype=Any),
        weight_rows: wp.array2d(dtype=Any),
        n_verts: wp.array(dtype=wp.int32),
        chunk: int,
        part_wv: wp.array3d(dtype=Any),
        part_w: wp.array3d(dtype=Any),
        part_v: wp.array2d(dtype=Any),
    ):
        b, c = wp.tid()
        wb = wp.min(b, weight_rows.shape[0] - 1)
        sx = weight_rows.dtype()
        sy = weight_rows.dtype()
        sz = weight_rows.dtype()
        sw = weight_rows.dtype()
        sv = part_v.dtype()
        i_end = wp.min((c + 1) * chunk, valid_count(n_verts, b, verts.shape[1]))
        for i in range(c * chunk, i_end):
            v = verts[b, i]
            w = weight_rows[wb, i]
            sx += v[0] * w
            sy += v[1] * w
            sz += v[2] * w
            sw += w
            sv += v
        for k in range(n_parts):
            part_wv[b, c, k] = part_wv.dtype(sx[k], sy[k], sz[k])
            part_w[b, c, k] = sw[k]
        part_v[b, c] = sv

    for s, v3, _, _ in PRECISIONS:
        wp.overload(centroid_partials_rows_kernel, [wp.array2d(dtype=v3), wp.array2d(dtype=row_type(n_parts, s)),
                                                    wp.array(dtype=wp.int32), int, wp.array3d(dtype=v3),
                                                    wp.array3d(dtype=s), wp.array2d(dtype=v3)])  # fmt: skip
    return centroid_partials_rows_kernel


def rows_kernel(n_parts: int):
    """The CPU rows kernel for K = ``n_parts`` (float32/float64 overloads; built once, cached)."""
    if n_parts not in _ROWS_KERNELS:
        _ROWS_KERNELS[n_parts] = _make_rows_kernel(n_parts)
    return _ROWS_KERNELS[n_parts]


def _args_partials(s, v3, m33, q):
    return [wp.array2d(dtype=v3), wp.array3d(dtype=s), wp.array(dtype=wp.int32), int,
            wp.array3d(dtype=v3), wp.array3d(dtype=s), wp.array2d(dtype=v3)]  # fmt: skip


def _args_finish(s, v3, m33, q):
    return [wp.array3d(dtype=v3), wp.array3d(dtype=s), wp.array2d(dtype=v3), wp.array(dtype=wp.int32), int, s,
            wp.array2d(dtype=v3), wp.array2d(dtype=s)]  # fmt: skip


def _args_grad_verts(s, v3, m33, q):
    return [wp.array2d(dtype=v3), wp.array3d(dtype=s), wp.array2d(dtype=s), wp.array(dtype=wp.int32), s,
            wp.array2d(dtype=v3)]  # fmt: skip


def _args_grad_weights(s, v3, m33, q):
    return [wp.array2d(dtype=v3), wp.array2d(dtype=v3), wp.array2d(dtype=v3), wp.array2d(dtype=s),
            wp.array(dtype=wp.int32), wp.array3d(dtype=s)]  # fmt: skip


overload_all(centroid_partials_kernel, _args_partials)
overload_all(centroid_finish_kernel, _args_finish)
overload_all(centroid_grad_verts_kernel, _args_grad_verts)
overload_all(centroid_grad_weights_kernel, _args_grad_weights)


def n_chunks(n_rows: int, chunk: int = CHUNK) -> int:
    """Number of chunks of ``chunk`` vertices covering ``n_rows`` (at least 1)."""
    return max(1, (n_rows + chunk - 1) // chunk)


def centroids_forward(verts: wp.array, weights: wp.array, n_verts: wp.array, centres: wp.array,
                      denom: wp.array, eps: float = EPS, chunk: int = CHUNK, scratch=None,
                      stream=None, weight_rows=None) -> None:  # fmt: skip
    """Write centres (B,K) vec3 and denom (B,K) float = Σ_i w_ik + ε. No tape recording.

    ``n_verts`` may be empty (size 0: all N valid); counts are clamped to [0, N].
    ``scratch``: optional caller-owned (part_wv (B,C,K) vec3, part_w (B,C,K) float,
    part_v (B,C) vec3) with C = :func:`n_chunks` (N, chunk); allocated here when None.
    ``stream``: CUDA stream to launch on (None: the device's current stream).
    ``weight_rows``: optional (Bw, N) array of :func:`row_type` (K, scalar) vectors viewing the
    same (row-contiguous) weights; on CPU, with K <= ROWS_MAX_PARTS, the partial sums then use
    the rows kernel (made here from a contiguous ``wp.array`` when not given). 2 launches.
    """
    B, N = verts.shape
    K = weights.shape[2]
    s = scalar_of(verts)
    device = verts.device
    if scratch is None:
        c = n_chunks(N, chunk)
        scratch = (wp.empty((B, c, K), dtype=verts.dtype, device=device), wp.empty((B, c, K), dtype=s, device=device),
                   wp.empty((B, c), dtype=verts.dtype, device=device))  # fmt: skip
    part_wv, part_w, part_v = scratch
    if device.is_cpu and K <= ROWS_MAX_PARTS and weight_rows is None:
        weight_rows = _rows_of(weights, s)
    if device.is_cpu and K <= ROWS_MAX_PARTS and weight_rows is not None:
        launch(rows_kernel(K), (B, part_w.shape[1]), [verts, weight_rows, n_verts, chunk], [part_wv, part_w, part_v],
               device, stream)  # fmt: skip
    else:
        launch(centroid_partials_kernel, (B, part_w.shape[1], K), [verts, weights, n_verts, chunk],
               [part_wv, part_w, part_v], device, stream)  # fmt: skip
    launch(centroid_finish_kernel, (B, K), [part_wv, part_w, part_v, n_verts, N, s(eps)], [centres, denom],
           device, stream)  # fmt: skip


def _rows_of(weights, scalar) -> wp.array | None:
    """A (Bw, N) row-vector view of a ``wp.array`` of weights with contiguous rows, else None."""
    if not isinstance(weights, wp.array) or weights.strides[2] != wp.types.type_size_in_bytes(weights.dtype):
        return None
    Bw, N, K = weights.shape
    return wp.array(ptr=weights.ptr, dtype=row_type(K, scalar), shape=(Bw, N), strides=weights.strides[:2],
                    device=weights.device, copy=False)  # fmt: skip


def centroids_backward(adj_centres: wp.array, verts: wp.array, weights: wp.array, n_verts: wp.array,
                       centres: wp.array, denom: wp.array, adj_verts: wp.array | None = None,
                       adj_weights: wp.array | None = None, eps: float = EPS, stream=None) -> None:  # fmt: skip
    """Accumulate dL/dverts (B,N) vec3 and dL/dweights (Bw,N,K) into the non-None adjoints.

    One launch per requested adjoint.
    """
    B, N = verts.shape
    K = weights.shape[2]
    s = scalar_of(verts)
    if adj_verts is not None:
        launch(centroid_grad_verts_kernel, (B, N), [adj_centres, weights, denom, n_verts, s(eps)], [adj_verts],
               verts.device, stream)  # fmt: skip
    if adj_weights is not None:
        launch(centroid_grad_weights_kernel, (weights.shape[0], N, K), [adj_centres, verts, centres, denom, n_verts],
               [adj_weights], verts.device, stream)  # fmt: skip


def part_centroids(verts: wp.array, weights: wp.array, n_verts: wp.array, centres: wp.array,
                   eps: float = EPS) -> None:  # fmt: skip
    """Part centroids: centres (B,K) vec3 = (Σ_i w_ik v_i + ε m) / (Σ_i w_ik + ε).

    Inside a ``wp.Tape``, records a backward that accumulates into ``verts.grad`` /
    ``weights.grad`` (those created with ``requires_grad=True``), reading ``centres.grad``.
    """
    denom = wp.empty(centres.shape, dtype=scalar_of(verts), device=verts.device)
    centroids_forward(verts, weights, n_verts, centres, denom, eps)
    tape = active_tape()
    inputs = with_grad(verts, weights)
    if tape is None or not inputs or not centres.requires_grad:
        return

    def backward():
        centroids_backward(centres.grad, verts, weights, n_verts, centres, denom,
                           grad_or_none(verts), grad_or_none(weights), eps)  # fmt: skip

    tape.record_func(backward, [*inputs, centres])
