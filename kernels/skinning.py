"""Linear blend skinning about part centres, with explicit adjoint kernels.

    v'_bi = Σ_k w_bik (R_bk (v̄_bi − C_bk) + C_bk + t_bk)
          = (Σ_k w_bik R_bk) v̄_bi + Σ_k w_bik o_bk,        o_bk = C_bk + t_bk − R_bk C_bk

The per-part affine transforms A_bk = [R_bk | o_bk] are computed first (B×K threads), then each
vertex blends them once (one 3×4 weighted sum over K) and applies the result (B×N threads).

Arrays (batch first; ``Bw`` is 1 for weights shared by the batch, else B):

    rest          (B, N)     vec3       rest vertices v̄ (rows i >= n_verts[b] are padding)
    weights       (Bw, N, K) float      skinning weights (need not sum to 1)
    rotations     (B, K)     mat33 | quat (xyzw, unit)
    centres       (B, K)     vec3       part centres C
    translations  (B, K)     vec3       part translations t
    n_verts       (B,)       int32      valid vertices per mesh, clamped to [0, N]; size 0 = all valid
    out           (B, N)     vec3       posed vertices; padded rows are set to zero

All float arrays of one call share one precision (float32 or float64).

Backward: the per-part gradients Σ_i w_ik g_i v̄_iᵀ and Σ_i w_ik g_i are reductions over N. They
are computed without atomics in two passes: per chunk of ``CHUNK`` vertices (B × chunks × K
threads, coalesced over k), then per part over the chunks (B × K threads). Gradients are
*accumulated* into the given adjoint arrays (Warp's convention), so pass zeroed arrays.

Warp-native use: :func:`lbs` inside ``with wp.Tape() as tape:`` records its own backward
(``tape.record_func``), so ``tape.backward()`` fills ``.grad`` of every input with
``requires_grad=True``.
"""

from __future__ import annotations

from typing import Any

import os

import warp as wp

from ._common import PRECISIONS, VEC12, active_tape, grad_or_none, launch, or_empty, scalar_of, valid_count, with_grad
from .rotations import rotation_of, rotation_vjp

wp.set_module_options({"enable_backward": False})

CHUNK = 256  # vertices per partial sum in the backward reductions
TILE = 64  # vertices per thread block of the tiled blend (CUDA forward)


@wp.kernel
def part_affine_kernel(
    rotations: wp.array2d(dtype=Any),
    centres: wp.array2d(dtype=Any),
    translations: wp.array2d(dtype=Any),
    linear: wp.array2d(dtype=Any),
    offset: wp.array2d(dtype=Any),
    affine: wp.array2d(dtype=Any),
):
    """Thread (b, k): linear = R, offset = o = C + t − R C, affine = [R | o] as 12 numbers, row-major."""
    b, k = wp.tid()
    r = rotation_of(rotations[b, k])
    c = centres[b, k]
    o = c + translations[b, k] - r @ c
    linear[b, k] = r
    offset[b, k] = o
    a = affine.dtype()
    for row in range(3):
        a[4 * row] = r[row, 0]
        a[4 * row + 1] = r[row, 1]
        a[4 * row + 2] = r[row, 2]
        a[4 * row + 3] = o[row]
    affine[b, k] = a


@wp.func
def apply_affine(a: Any, v: Any):
    """[R | o] v = R v + o for a packed 3×4 affine ``a`` (12 numbers, row-major) and a vec3 ``v``."""
    return type(v)(
        a[0] * v[0] + a[1] * v[1] + a[2] * v[2] + a[3],
        a[4] * v[0] + a[5] * v[1] + a[6] * v[2] + a[7],
        a[8] * v[0] + a[9] * v[1] + a[10] * v[2] + a[11],
    )


@wp.kernel
def blend_kernel(
    rest: wp.array2d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    affine: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=Any),
):
    """Thread (b, i): out = (Σ_k w_ik [R_k | o_k]) [v̄_i; 1]; zero for padded rows.

    The blend is one 12-wide multiply-add per part on packed affines (vectorised on CPU); padded
    rows are computed too and zeroed at the end (on CPU an early return costs ~30 %)."""
    b, i = wp.tid()
    wb = wp.min(b, weights.shape[0] - 1)
    n_parts = weights.shape[2]
    # two accumulators (even / odd parts): one chain of dependent multiply-adds is latency-bound
    a = affine.dtype()
    a1 = affine.dtype()
    for k in range(0, n_parts - 1, 2):
        a += weights[wb, i, k] * affine[b, k]
        a1 += weights[wb, i, k + 1] * affine[b, k + 1]
    if n_parts % 2 == 1:
        a += weights[wb, i, n_parts - 1] * affine[b, n_parts - 1]
    a = a + a1
    v = rest[b, i]
    if i >= valid_count(n_verts, b, rest.shape[1]):  # a select: garbage in padded rows never leaks
        a = affine.dtype()
        v = type(v)()
    out[b, i] = apply_affine(a, v)


@wp.kernel
def blend_grad_rest_kernel(
    adj_out: wp.array2d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    linear: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    adj_rest: wp.array2d(dtype=Any),
):
    """Thread (b, i): adj_rest += (Σ_k w_ik R_k)ᵀ g_i."""
    b, i = wp.tid()
    if i >= valid_count(n_verts, b, adj_rest.shape[1]):
        return
    wb = wp.min(b, weights.shape[0] - 1)
    m = linear.dtype()
    for k in range(weights.shape[2]):
        m += weights[wb, i, k] * linear[b, k]
    adj_rest[b, i] = adj_rest[b, i] + wp.transpose(m) @ adj_out[b, i]


@wp.kernel
def blend_grad_weights_kernel(
    adj_out: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    linear: wp.array2d(dtype=Any),
    offset: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    adj_weights: wp.array3d(dtype=Any),
):
    """Thread (bw, i, k): adj_w[bw,i,k] += Σ_b g_bi · (R_bk v̄_bi + o_bk), over the batch
    members b that use weight row bw (all b when the weights are shared)."""
    bw, i, k = wp.tid()
    b_begin = bw
    b_end = bw + 1
    if adj_weights.shape[0] == 1:
        b_begin = 0
        b_end = adj_out.shape[0]
    acc = adj_weights[bw, i, k]
    for b in range(b_begin, b_end):
        if i < valid_count(n_verts, b, rest.shape[1]):
            acc += wp.dot(adj_out[b, i], linear[b, k] @ rest[b, i] + offset[b, k])
    adj_weights[bw, i, k] = acc


@wp.kernel
def affine_grad_partials_kernel(
    adj_out: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    weights: wp.array3d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    chunk: int,
    part_linear: wp.array3d(dtype=Any),
    part_offset: wp.array3d(dtype=Any),
):
    """Thread (b, c, k): partial sums over the vertices of chunk c of
    Σ_i w_ik g_i v̄_iᵀ (dL/dR_k through the linear part) and Σ_i w_ik g_i (dL/do_k)."""
    b, c, k = wp.tid()
    wb = wp.min(b, weights.shape[0] - 1)
    gl = part_linear.dtype()
    go = part_offset.dtype()
    i_end = wp.min((c + 1) * chunk, valid_count(n_verts, b, rest.shape[1]))
    for i in range(c * chunk, i_end):
        wg = weights[wb, i, k] * adj_out[b, i]
        gl += wp.outer(wg, rest[b, i])
        go += wg
    part_linear[b, c, k] = gl
    part_offset[b, c, k] = go


@wp.kernel
def affine_grad_finish_kernel(
    part_linear: wp.array3d(dtype=Any),
    part_offset: wp.array3d(dtype=Any),
    rotations: wp.array2d(dtype=Any),
    centres: wp.array2d(dtype=Any),
    linear: wp.array2d(dtype=Any),
    adj_rotations: wp.array2d(dtype=Any),
    adj_centres: wp.array2d(dtype=Any),
    adj_translations: wp.array2d(dtype=Any),
):
    """Thread (b, k): sum the chunk partials, then chain through o = C + t − R C and R(q).
    Empty adjoint arrays (size 0) are skipped."""
    b, k = wp.tid()
    gl = part_linear[b, 0, k]
    go = part_offset[b, 0, k]
    for c in range(1, part_linear.shape[1]):
        gl += part_linear[b, c, k]
        go += part_offset[b, c, k]
    c_k = centres[b, k]
    if adj_translations.shape[0] > 0:
        adj_translations[b, k] = adj_translations[b, k] + go
    if adj_centres.shape[0] > 0:
        adj_centres[b, k] = adj_centres[b, k] + go - wp.transpose(linear[b, k]) @ go
    if adj_rotations.shape[0] > 0:
        adj_rotations[b, k] = adj_rotations[b, k] + rotation_vjp(rotations[b, k], gl - wp.outer(go, c_k))


def _make_blend_tiled_kernel(n_parts: int):
    """Tiled blend for K = ``n_parts`` parts (a compile-time constant of the tile shape).

    Thread block (b, t) of ``TILE`` threads: the block first copies the weight rows of its TILE
    vertices, a contiguous (TILE, K) slab, into shared memory with one cooperative ``tile_load``
    (consecutive threads read consecutive words: coalesced), then each thread blends one vertex
    from shared memory exactly as :func:`blend_kernel` does. In :func:`blend_kernel` each thread
    reads its own row of K weights, so a warp's load touches 32 rows K·4 bytes apart: 32
    separate cache lines per instruction for 4 useful bytes each. Launch dim (B, ceil(N/TILE))
    with block_dim = TILE (on CPU block_dim is 1 and the thread loops over the tile's rows).
    """

    @wp.kernel(enable_backward=False, module="unique")
    def blend_tiled_kernel(
        rest: wp.array2d(dtype=Any),
        weights: wp.array3d(dtype=Any),
        affine: wp.array2d(dtype=Any),
        n_verts: wp.array(dtype=wp.int32),
        out: wp.array2d(dtype=Any),
    ):
        b, t, lane = wp.tid()
        wb = wp.min(b, weights.shape[0] - 1)
        i0 = t * TILE
        w = wp.tile_load(weights[wb], shape=(TILE, n_parts), offset=(i0, 0), storage="shared")
        n_rows = rest.shape[1]
        n = valid_count(n_verts, b, n_rows)
        for r in range(lane, TILE, wp.block_dim()):
            i = i0 + r
            if i < n_rows:
                if i >= n:
                    out[b, i] = out.dtype()
                else:
                    a = affine.dtype()
                    for k in range(n_parts):
                        a += w[r, k] * affine[b, k]
                    out[b, i] = apply_affine(a, rest[b, i])

    for s, v3, _, _ in PRECISIONS:
        v2 = wp.array2d(dtype=v3)
        wp.overload(blend_tiled_kernel, [v2, wp.array3d(dtype=s), wp.array2d(dtype=VEC12[s]), wp.array(dtype=wp.int32), v2])
    return blend_tiled_kernel


_BLEND_TILED: dict = {}


def blend_tiled_kernel(n_parts: int):
    """The tiled blend kernel for K = ``n_parts`` (float32 and float64 overloads; built once, cached)."""
    if n_parts not in _BLEND_TILED:
        _BLEND_TILED[n_parts] = _make_blend_tiled_kernel(n_parts)
    return _BLEND_TILED[n_parts]


def _declare_overloads():
    for s, v3, m33, q in PRECISIONS:
        a1 = wp.array(dtype=wp.int32)
        for rot in (m33, q):
            r2 = wp.array2d(dtype=rot)
            wp.overload(part_affine_kernel, [r2, wp.array2d(dtype=v3), wp.array2d(dtype=v3),
                                             wp.array2d(dtype=m33), wp.array2d(dtype=v3),
                                             wp.array2d(dtype=VEC12[s])])  # fmt: skip
            wp.overload(affine_grad_finish_kernel, [wp.array3d(dtype=m33), wp.array3d(dtype=v3), r2,
                                                    wp.array2d(dtype=v3), wp.array2d(dtype=m33), r2,
                                                    wp.array2d(dtype=v3), wp.array2d(dtype=v3)])  # fmt: skip
        v2, m2, w3 = wp.array2d(dtype=v3), wp.array2d(dtype=m33), wp.array3d(dtype=s)
        wp.overload(blend_kernel, [v2, w3, wp.array2d(dtype=VEC12[s]), a1, v2])
        wp.overload(blend_grad_rest_kernel, [v2, w3, m2, a1, v2])
        wp.overload(blend_grad_weights_kernel, [v2, v2, m2, v2, a1, w3])
        wp.overload(affine_grad_partials_kernel, [v2, v2, w3, a1, int, wp.array3d(dtype=m33), wp.array3d(dtype=v3)])


_declare_overloads()


# --------------------------------------------------------------------------------------------
# sparse (top-k) weights: per vertex k (part index, weight) pairs instead of K dense weights
#
#     part_idx  (Bw, N, k) int32   part of each influence (clamped to [0, K): the torch op rejects
#                                  out-of-range indices where that check is free of a device sync)
#     weights   (Bw, N, k) float   its weight
#
# v'_i = Σ_j w_ij (R_p (v̄_i − C_p) + C_p + t_p), p = part_idx[i, j]: the dense formula with the
# other K − k weights taken as 0 (k = K with part_idx = 0..K−1 is exactly the dense LBS).


@wp.kernel
def blend_sparse_kernel(
    rest: wp.array2d(dtype=Any),
    part_idx: wp.array3d(dtype=wp.int32),
    weights: wp.array3d(dtype=Any),
    affine: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=Any),
):
    """Thread (b, i): out = (Σ_j w_ij [R_p | o_p]) [v̄_i; 1]; zero for padded rows."""
    b, i = wp.tid()
    wb = wp.min(b, weights.shape[0] - 1)
    last = affine.shape[1] - 1
    a = affine.dtype()
    for j in range(weights.shape[2]):
        a += weights[wb, i, j] * affine[b, wp.clamp(part_idx[wb, i, j], 0, last)]
    v = rest[b, i]
    if i >= valid_count(n_verts, b, rest.shape[1]):
        a = affine.dtype()
        v = type(v)()
    out[b, i] = apply_affine(a, v)


@wp.kernel
def blend_sparse_grad_rest_kernel(
    adj_out: wp.array2d(dtype=Any),
    part_idx: wp.array3d(dtype=wp.int32),
    weights: wp.array3d(dtype=Any),
    linear: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    adj_rest: wp.array2d(dtype=Any),
):
    """Thread (b, i): adj_rest += (Σ_j w_ij R_p)ᵀ g_i."""
    b, i = wp.tid()
    if i >= valid_count(n_verts, b, adj_rest.shape[1]):
        return
    wb = wp.min(b, weights.shape[0] - 1)
    m = linear.dtype()
    last = linear.shape[1] - 1
    for j in range(weights.shape[2]):
        m += weights[wb, i, j] * linear[b, wp.clamp(part_idx[wb, i, j], 0, last)]
    adj_rest[b, i] = adj_rest[b, i] + wp.transpose(m) @ adj_out[b, i]


@wp.kernel
def blend_sparse_grad_weights_kernel(
    adj_out: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    part_idx: wp.array3d(dtype=wp.int32),
    linear: wp.array2d(dtype=Any),
    offset: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    adj_weights: wp.array3d(dtype=Any),
):
    """Thread (bw, i, j): adj_w[bw,i,j] += Σ_b g_bi · (R_bp v̄_bi + o_bp) over the batch members
    using weight row bw (all of them when the weights are shared)."""
    bw, i, j = wp.tid()
    p = wp.clamp(part_idx[bw, i, j], 0, linear.shape[1] - 1)
    b_begin = bw
    b_end = bw + 1
    if adj_weights.shape[0] == 1:
        b_begin = 0
        b_end = adj_out.shape[0]
    acc = adj_weights[bw, i, j]
    for b in range(b_begin, b_end):
        if i < valid_count(n_verts, b, rest.shape[1]):
            acc += wp.dot(adj_out[b, i], linear[b, p] @ rest[b, i] + offset[b, p])
    adj_weights[bw, i, j] = acc


@wp.kernel
def affine_grad_sparse_partials_kernel(
    adj_out: wp.array2d(dtype=Any),
    rest: wp.array2d(dtype=Any),
    part_idx: wp.array3d(dtype=wp.int32),
    weights: wp.array3d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    chunk: int,
    part_linear: wp.array3d(dtype=Any),
    part_offset: wp.array3d(dtype=Any),
):
    """Thread (b, c): scatter the vertices of chunk c into their parts' partial sums of
    Σ_i w_ip g_i v̄_iᵀ and Σ_i w_ip g_i (part_linear / part_offset (B, chunks, K), zeroed by the
    caller). One thread owns a chunk's partials: no atomics, deterministic."""
    b, c = wp.tid()
    wb = wp.min(b, weights.shape[0] - 1)
    n_parts = part_linear.shape[2]
    i_end = wp.min((c + 1) * chunk, valid_count(n_verts, b, rest.shape[1]))
    for i in range(c * chunk, i_end):
        g = adj_out[b, i]
        v = rest[b, i]
        for j in range(weights.shape[2]):
            p = wp.clamp(part_idx[wb, i, j], 0, n_parts - 1)
            wg = weights[wb, i, j] * g
            part_linear[b, c, p] = part_linear[b, c, p] + wp.outer(wg, v)
            part_offset[b, c, p] = part_offset[b, c, p] + wg


def _declare_sparse_overloads():
    a1, i3 = wp.array(dtype=wp.int32), wp.array3d(dtype=wp.int32)
    for s, v3, m33, _ in PRECISIONS:
        v2, m2, w3 = wp.array2d(dtype=v3), wp.array2d(dtype=m33), wp.array3d(dtype=s)
        wp.overload(blend_sparse_kernel, [v2, i3, w3, wp.array2d(dtype=VEC12[s]), a1, v2])
        wp.overload(blend_sparse_grad_rest_kernel, [v2, i3, w3, m2, a1, v2])
        wp.overload(blend_sparse_grad_weights_kernel, [v2, v2, i3, m2, v2, a1, w3])
        wp.overload(affine_grad_sparse_partials_kernel,
                    [v2, v2, i3, w3, a1, int, wp.array3d(dtype=m33), wp.array3d(dtype=v3)])  # fmt: skip


_declare_sparse_overloads()


def _mat_type(array: wp.array):
    """mat33 type of the precision of a vec3 array."""
    return wp.mat33d if array.dtype == wp.vec3d else wp.mat33f


def n_chunks(n_rows: int, chunk: int = CHUNK) -> int:
    """Number of chunks of ``chunk`` vertices covering ``n_rows`` (at least 1)."""
    return max(1, (n_rows + chunk - 1) // chunk)


def part_affine(rotations: wp.array, centres: wp.array, translations: wp.array,
                linear: wp.array, offset: wp.array, affine: wp.array, stream=None) -> None:  # fmt: skip
    """Per-part affine transforms: linear (B,K) mat33 = R, offset (B,K) vec3 = o = C + t − R C, and
    affine (B,K) vec12 = [R | o] row-major (what the blends read; ``VEC12[scalar]``).

    ``rotations`` (B,K) is mat33 or quat (xyzw). No tape recording (see :func:`lbs`).
    """
    B, K = centres.shape
    launch(part_affine_kernel, (B, K), [rotations, centres, translations], [linear, offset, affine], centres.device,
           stream)  # fmt: skip


def blend(rest: wp.array, weights: wp.array, affine: wp.array, n_verts: wp.array, out: wp.array,
          stream=None, tiled: bool | None = None) -> None:  # fmt: skip
    """Blend and apply the part transforms: out (B,N) vec3 = (Σ_k w_k [R_k | o_k]) [v̄; 1]. 1 launch.

    ``affine`` (B,K) vec12 from :func:`part_affine`.

    ``tiled``: use :func:`blend_tiled_kernel` (coalesced weight reads through shared memory).
    Default: on CUDA while a (TILE, K) weight tile fits in 48 KiB of shared memory, unless the
    environment sets ``SFPT_LBS_TILED=0``; the plain per-vertex kernel elsewhere. Tested on CPU and
    CUDA (H100); timed on an H200 at B = 256, N = 20000, K = 40: 0.97 ms vs 1.27 ms for the plain
    kernel (docs/benchmarks.md).
    """
    B, N = rest.shape
    device = rest.device
    if tiled is None:
        itemsize = 8 if rest.dtype == wp.vec3d else 4
        tiled = (os.environ.get("SFPT_LBS_TILED", "1") != "0" and device.is_cuda
                 and TILE * weights.shape[2] * itemsize <= 48 * 1024)
    if not tiled:
        launch(blend_kernel, (B, N), [rest, weights, affine, n_verts], [out], device, stream)
        return
    launch(blend_tiled_kernel(weights.shape[2]), (B, (N + TILE - 1) // TILE), [rest, weights, affine, n_verts],
           [out], device, stream, block_dim=TILE)  # fmt: skip


def lbs_backward(
    adj_out: wp.array,
    rest: wp.array,
    weights: wp.array,
    rotations: wp.array,
    centres: wp.array,
    linear: wp.array,
    offset: wp.array,
    n_verts: wp.array,
    adj_rest: wp.array | None = None,
    adj_weights: wp.array | None = None,
    adj_rotations: wp.array | None = None,
    adj_centres: wp.array | None = None,
    adj_translations: wp.array | None = None,
    chunk: int = CHUNK,
    scratch=None,
    stream=None,
) -> None:
    """Accumulate the LBS gradients into the non-None adjoint arrays (same shapes as the inputs).

    ``adj_out`` (B,N) vec3 is dL/d(out); ``linear``/``offset`` are :func:`part_affine`'s outputs.
    ``scratch``: optional caller-owned (part_linear (B,C,K) mat33, part_offset (B,C,K) vec3),
    C = :func:`n_chunks` (N, chunk), for the per-part gradients; allocated here when None.
    Cost: B·N·K for each of rest / weights / per-part gradients; no atomics; up to 4 launches.
    """
    B, N = rest.shape
    K = weights.shape[2]
    device = rest.device
    if adj_rest is not None:
        launch(blend_grad_rest_kernel, (B, N), [adj_out, weights, linear, n_verts], [adj_rest], device, stream)
    if adj_weights is not None:
        launch(blend_grad_weights_kernel, (weights.shape[0], N, K), [adj_out, rest, linear, offset, n_verts],
               [adj_weights], device, stream)  # fmt: skip
    if adj_rotations is None and adj_centres is None and adj_translations is None:
        return
    if scratch is None:
        c = n_chunks(N, chunk)
        scratch = (wp.empty((B, c, K), dtype=_mat_type(rest), device=device),
                   wp.empty((B, c, K), dtype=rest.dtype, device=device))  # fmt: skip
    part_linear, part_offset = scratch
    launch(affine_grad_partials_kernel, (B, part_linear.shape[1], K), [adj_out, rest, weights, n_verts, chunk],
           [part_linear, part_offset], device, stream)  # fmt: skip
    launch(affine_grad_finish_kernel, (B, K), [part_linear, part_offset, rotations, centres, linear],
           [or_empty(adj_rotations, rotations.dtype, 2, device), or_empty(adj_centres, rest.dtype, 2, device),
            or_empty(adj_translations, rest.dtype, 2, device)], device, stream)  # fmt: skip


def blend_sparse(rest: wp.array, part_idx: wp.array, weights: wp.array, affine: wp.array,
                 n_verts: wp.array, out: wp.array, stream=None) -> None:  # fmt: skip
    """Sparse blend: out (B,N) vec3 = (Σ_j w_ij [R_p | o_p]) [v̄; 1], p = part_idx (Bw,N,k). 1 launch."""
    B, N = rest.shape
    launch(blend_sparse_kernel, (B, N), [rest, part_idx, weights, affine, n_verts], [out], rest.device, stream)


def lbs_sparse_backward(
    adj_out: wp.array,
    rest: wp.array,
    part_idx: wp.array,
    weights: wp.array,
    rotations: wp.array,
    centres: wp.array,
    linear: wp.array,
    offset: wp.array,
    n_verts: wp.array,
    adj_rest: wp.array | None = None,
    adj_weights: wp.array | None = None,
    adj_rotations: wp.array | None = None,
    adj_centres: wp.array | None = None,
    adj_translations: wp.array | None = None,
    scratch=None,
    chunk: int = CHUNK,
    stream=None,
) -> None:
    """Accumulate the sparse-LBS gradients into the non-None adjoints (weights: (Bw,N,k) like
    ``weights``; the per-part adjoints (B,K) like the dense op's). ``scratch``: caller-owned
    *zeroed* (part_linear (B,C,K) mat33, part_offset (B,C,K) vec3), C = :func:`n_chunks` (N,
    chunk); allocated (zeroed) here when None. Up to 4 launches; no atomics.
    """
    B, N = rest.shape
    K = centres.shape[1]
    device = rest.device
    if adj_rest is not None:
        launch(blend_sparse_grad_rest_kernel, (B, N), [adj_out, part_idx, weights, linear, n_verts], [adj_rest],
               device, stream)  # fmt: skip
    if adj_weights is not None:
        launch(blend_sparse_grad_weights_kernel, weights.shape, [adj_out, rest, part_idx, linear, offset, n_verts],
               [adj_weights], device, stream)  # fmt: skip
    if adj_rotations is None and adj_centres is None and adj_translations is None:
        return
    if scratch is None:
        c = n_chunks(N, chunk)
        scratch = (wp.zeros((B, c, K), dtype=_mat_type(rest), device=device),
                   wp.zeros((B, c, K), dtype=rest.dtype, device=device))  # fmt: skip
    part_linear, part_offset = scratch
    launch(affine_grad_sparse_partials_kernel, (B, part_linear.shape[1]),
           [adj_out, rest, part_idx, weights, n_verts, chunk], [part_linear, part_offset], device, stream)  # fmt: skip
    launch(affine_grad_finish_kernel, (B, K), [part_linear, part_offset, rotations, centres, linear],
           [or_empty(adj_rotations, rotations.dtype, 2, device), or_empty(adj_centres, rest.dtype, 2, device),
            or_empty(adj_translations, rest.dtype, 2, device)], device, stream)  # fmt: skip


def lbs(
    rest: wp.array,
    weights: wp.array,
    centres: wp.array,
    rotations: wp.array,
    translations: wp.array,
    n_verts: wp.array,
    out: wp.array,
) -> None:
    """LBS about part centres: out (B,N) vec3 = Σ_k w_ik (R_k (v̄_i − C_k) + C_k + t_k).

    Same argument order as ``sfpt_warp.ops.lbs``; shapes in the module docstring (weights
    (1,N,K) or (B,N,K); rotations mat33 or quat xyzw).
    Inside a ``wp.Tape``, records a backward that accumulates into the ``.grad`` of every input
    created with ``requires_grad=True``, reading ``out.grad``.
    """
    B, K = centres.shape
    linear = wp.empty((B, K), dtype=_mat_type(rest), device=rest.device)
    offset = wp.empty((B, K), dtype=rest.dtype, device=rest.device)
    affine = wp.empty((B, K), dtype=VEC12[scalar_of(rest)], device=rest.device)
    part_affine(rotations, centres, translations, linear, offset, affine)
    blend(rest, weights, affine, n_verts, out)

    tape = active_tape()
    inputs = with_grad(rest, weights, rotations, centres, translations)
    if tape is None or not inputs or not out.requires_grad:
        return

    def backward():
        lbs_backward(out.grad, rest, weights, rotations, centres, linear, offset, n_verts,
                     grad_or_none(rest), grad_or_none(weights), grad_or_none(rotations),
                     grad_or_none(centres), grad_or_none(translations))  # fmt: skip

    tape.record_func(backward, [*inputs, out])
