"""Weighted per-part Procrustes (Kabsch) in Warp, with a closed-form adjoint.

For every mesh ``b`` and part ``k`` (points ``X, Y`` of shape (B, N) vec3, weights ``w`` of shape
(Bw, N, K) with Bw = 1 (shared by the batch) or B, valid rows ``i < n_verts[b]``)::

    m_X      = mean_i X_i                                   (mesh mean, 0 when n_verts[b] = 0)
    s_k      = sum_i w_ik
    cX_k     = (sum_i w_ik X_i + eps m_X) / (s_k + eps)     (eps-regularised centroid; cY_k alike)
    H_k      = sum_i w_ik (Y_i - cY_k)(X_i - cX_k)^T        (3x3 weighted cross-covariance)
    R_k      = argmax_{R in SO(3)} tr(R^T H_k)               (det +1, never a reflection)
    t_k      = cY_k - cX_k
    (R_k = I where H_k = 0, e.g. an empty part; its centre is then the mesh mean)

so that ``Y_i ~ R_k (X_i - cX_k) + cX_k + t_k`` (rotation about the part centre, then translate;
the LBS convention of docs/conventions.md). ``R_k`` is the proper polar factor of ``H_k``:
``wp.svd3`` gives ``H = U diag(s) V^T`` with ``U, V`` rotations and ``s3`` carrying the sign of
``det H``, so ``R = U V^T`` directly.

Adjoint (never Warp's auto-adjoint of ``svd3``, which is wrong for repeated singular values):
with ``A = U^T dL/dR V`` and ``d_ij = s_i + s_j``::

    dL/dH = U Z V^T,   Z_ij = (A_ij - A_ji) d_ij / (d_ij^2 + delta^2),   delta = clamp * |s_1|

which is the exact polar-factor derivative ``(A_ij - A_ji) / (s_i + s_j)`` wherever
``d_ij >> delta``. It has no ``1/(s_i - s_j)`` terms, so isotropic / axisymmetric parts are fine.
It is undefined where ``s_i + s_j = 0``: two zero singular values (a collinear or single-point
part, the empty part) or the reflection tie ``s_2 = -s_3`` (Y a mirror image of X in a plane
with a symmetric spread); there the regularised ``Z_ij`` goes smoothly to 0 (finite, gradient in
the undefined direction dropped). The gradient is then chained through ``H`` and the centroids
to ``X``, ``Y`` and ``w`` by explicit kernels (no atomics: one thread per output element).

Launch layout: batch index first; the per-part kernels run one thread per (b, k) and loop over
the mesh's vertices (deterministic, no atomics); the per-vertex adjoints run one thread per
(b, i). All kernels are generic over float32 / float64 (overloads below).

Warp-native use: :func:`procrustes` allocates the outputs and, given the ``wp.Tape`` being
recorded, records the explicit backward with ``tape.record_func``. The lower-level
:func:`launch_forward` / :func:`launch_backward` take caller-allocated arrays (the torch op uses
them). The forward kernels are built with ``enable_backward=False``: they are launched with
``record_tape=False`` when a tape is given, and replaying them through a tape is an error
rather than a silently wrong gradient.
"""

from dataclasses import dataclass
from typing import Any

import warp as wp

from ._common import launch, valid_count

EPS = 1e-6
"""Centroid regulariser: an empty part's centre is the mesh mean (same as the centroid op)."""

GRAD_CLAMP = 1e-6
"""Relative clamp of the adjoint's ``1/(s_i + s_j)``: ``delta = GRAD_CLAMP * |s_1|``."""

_TINY = 1e-30  # absolute floor of delta^2 (representable in float32): 0/0 -> 0 for H = 0


# --------------------------------------------------------------------------------------------
# helpers


@wp.func
def _weight(w: wp.array3d(dtype=Any), b: int, i: int, k: int):
    """w[b, i, k] with broadcasting of a shared (1, N, K) weight array over the batch."""
    bw = b
    if w.shape[0] == 1:
        bw = 0
    return w[bw, i, k]


@wp.func
def _skew_regularised(a: Any, d: Any, tiny: Any):
    """Entry ``a * d / (d^2 + tiny)``: ``a / d`` for ``|d| >> sqrt(tiny)``, 0 at ``d = 0``."""
    return a * d / (d * d + tiny)


# --------------------------------------------------------------------------------------------
# forward kernels


@wp.kernel(enable_backward=False)
def mesh_means_kernel(
    x: wp.array2d(dtype=Any),
    y: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    mean_x: wp.array(dtype=Any),
    mean_y: wp.array(dtype=Any),
):
    """mean_x[b], mean_y[b] = means of x[b, :n], y[b, :n] (zero when n = 0). Launch dim: (B,)."""
    b = wp.tid()
    n = valid_count(n_verts, b, x.shape[1])
    ax = type(mean_x[b])()
    ay = type(mean_y[b])()
    for i in range(n):
        ax += x[b, i]
        ay += y[b, i]
    if n > 0:
        inv = type(ax[0])(1.0) / type(ax[0])(float(n))
        ax = ax * inv
        ay = ay * inv
    mean_x[b] = ax
    mean_y[b] = ay


@wp.kernel(enable_backward=False)
def one_hot_argmax_kernel(weights: wp.array3d(dtype=Any), one_hot: wp.array3d(dtype=Any)):
    """one_hot[b, i, k] = 1 where k is the first argmax of weights[b, i, :], else 0. Dim: (Bw, N)."""
    b, i = wp.tid()
    n_parts = weights.shape[2]
    best = int(0)
    best_w = weights[b, i, 0]
    for k in range(1, n_parts):
        if weights[b, i, k] > best_w:
            best_w = weights[b, i, k]
            best = k
    for k in range(n_parts):
        v = type(best_w)(0.0)
        if k == best:
            v = type(best_w)(1.0)
        one_hot[b, i, k] = v


@wp.kernel(enable_backward=False)
def procrustes_forward_kernel(
    x: wp.array2d(dtype=Any),
    y: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    mean_x: wp.array(dtype=Any),
    mean_y: wp.array(dtype=Any),
    eps: Any,
    rotations: wp.array2d(dtype=Any),
    translations: wp.array2d(dtype=Any),
    centres_x: wp.array2d(dtype=Any),
    centres_y: wp.array2d(dtype=Any),
    weight_sums: wp.array2d(dtype=Any),
    svd_u: wp.array2d(dtype=Any),
    svd_s: wp.array2d(dtype=Any),
    svd_v: wp.array2d(dtype=Any),
):
    """Per-part centroids, covariance, proper rotation and translation. Launch dim: (B, K).

    Inputs: x, y (B, N) vec3; w (Bw, N, K); n_verts (B,); mean_x, mean_y (B,) vec3 (from
    :data:`mesh_means_kernel`); eps (scalar). Outputs (B, K): rotations mat33, translations vec3,
    centres_x / centres_y vec3, weight_sums scalar, and the SVD factors U (mat33), s (vec3,
    signed), V (mat33) of H that the adjoint reuses.
    """
    b, k = wp.tid()
    n = valid_count(n_verts, b, x.shape[1])
    s = type(eps)(0.0)
    sx = type(mean_x[b])()
    sy = type(mean_y[b])()
    for i in range(n):
        wi = _weight(w, b, i, k)
        s += wi
        sx += wi * x[b, i]
        sy += wi * y[b, i]
    cx = (sx + eps * mean_x[b]) / (s + eps)
    cy = (sy + eps * mean_y[b]) / (s + eps)
    h = wp.outer(cy, cx) * type(eps)(0.0)
    for i in range(n):
        wi = _weight(w, b, i, k)
        h += wp.outer(wi * (y[b, i] - cy), x[b, i] - cx)
    # svd3 uses absolute tolerances: factor H / |H|_F (scale-free), then rescale s
    h_norm = wp.sqrt(wp.ddot(h, h))
    u = wp.identity(n=3, dtype=type(eps))
    v = u
    sig = cx * type(eps)(0.0)
    if h_norm > type(eps)(0.0):
        u, sig, v = wp.svd3(h / h_norm)
        sig = sig * h_norm
    # else: empty part (or H underflowed): R = I by convention (svd3(0) gives arbitrary factors)
    rotations[b, k] = u * wp.transpose(v)
    translations[b, k] = cy - cx
    centres_x[b, k] = cx
    centres_y[b, k] = cy
    weight_sums[b, k] = s
    svd_u[b, k] = u
    svd_s[b, k] = sig
    svd_v[b, k] = v


# --------------------------------------------------------------------------------------------
# adjoint kernels


@wp.kernel(enable_backward=False)
def procrustes_adjoint_parts_kernel(
    svd_u: wp.array2d(dtype=Any),
    svd_s: wp.array2d(dtype=Any),
    svd_v: wp.array2d(dtype=Any),
    centres_x: wp.array2d(dtype=Any),
    centres_y: wp.array2d(dtype=Any),
    mean_x: wp.array(dtype=Any),
    mean_y: wp.array(dtype=Any),
    eps: Any,
    clamp: Any,
    adj_rotations: wp.array2d(dtype=Any),
    adj_translations: wp.array2d(dtype=Any),
    adj_centres: wp.array2d(dtype=Any),
    adj_h: wp.array2d(dtype=Any),
    adj_cx: wp.array2d(dtype=Any),
    adj_cy: wp.array2d(dtype=Any),
):
    """Per-part adjoint: dL/dH (polar-factor formula) and total dL/dcX, dL/dcY. Dim: (B, K).

    Uses ``sum_i w_i (X_i - cX) = eps (cX - m_X)`` (from the centroid's definition) for the
    centroid terms of dH. Outputs (B, K): adj_h mat33, adj_cx / adj_cy vec3.
    """
    b, k = wp.tid()
    u = svd_u[b, k]
    sig = svd_s[b, k]
    v = svd_v[b, k]
    a = wp.transpose(u) * adj_rotations[b, k] * v
    delta = clamp * wp.abs(sig[0])
    tiny = delta * delta + type(eps)(_TINY)
    z = a * type(eps)(0.0)
    for i in range(3):
        for j in range(3):
            if i != j:
                z[i, j] = _skew_regularised(a[i, j] - a[j, i], sig[i] + sig[j], tiny)
    g = u * z * wp.transpose(v)
    cx = centres_x[b, k]
    cy = centres_y[b, k]
    # sum_i w_i (X_i - cX) and sum_i w_i (Y_i - cY)
    dev_x = eps * (cx - mean_x[b])
    dev_y = eps * (cy - mean_y[b])
    adj_t = adj_translations[b, k]
    adj_h[b, k] = g
    adj_cx[b, k] = adj_centres[b, k] - adj_t - wp.transpose(g) * dev_y
    adj_cy[b, k] = adj_t - g * dev_x


@wp.kernel(enable_backward=False)
def procrustes_adjoint_points_kernel(
    x: wp.array2d(dtype=Any),
    y: wp.array2d(dtype=Any),
    w: wp.array3d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    centres_x: wp.array2d(dtype=Any),
    centres_y: wp.array2d(dtype=Any),
    weight_sums: wp.array2d(dtype=Any),
    eps: Any,
    adj_h: wp.array2d(dtype=Any),
    adj_cx: wp.array2d(dtype=Any),
    adj_cy: wp.array2d(dtype=Any),
    adj_x: wp.array2d(dtype=Any),
    adj_y: wp.array2d(dtype=Any),
):
    """Accumulate dL/dX_i and dL/dY_i (+=) over all parts. Launch dim: (B, N); padded rows untouched.

    dL/dX_i = sum_k w_ik G_k^T (Y_i - cY_k) + adj_cX_k (w_ik + eps / n) / (s_k + eps), and the
    mirror for Y (the eps / n term is the mesh mean's share of the centroid).
    """
    b, i = wp.tid()
    n = valid_count(n_verts, b, x.shape[1])
    if i >= n:
        return
    n_parts = adj_h.shape[1]
    eps_n = eps / type(eps)(float(n))
    gx = type(x[b, i])()
    gy = type(y[b, i])()
    for k in range(n_parts):
        wi = _weight(w, b, i, k)
        g = adj_h[b, k]
        c = (wi + eps_n) / (weight_sums[b, k] + eps)
        gx += wi * (wp.transpose(g) * (y[b, i] - centres_y[b, k])) + c * adj_cx[b, k]
        gy += wi * (g * (x[b, i] - centres_x[b, k])) + c * adj_cy[b, k]
    adj_x[b, i] = adj_x[b, i] + gx
    adj_y[b, i] = adj_y[b, i] + gy


@wp.kernel(enable_backward=False)
def procrustes_adjoint_weights_kernel(
    x: wp.array2d(dtype=Any),
    y: wp.array2d(dtype=Any),
    n_verts: wp.array(dtype=wp.int32),
    centres_x: wp.array2d(dtype=Any),
    centres_y: wp.array2d(dtype=Any),
    weight_sums: wp.array2d(dtype=Any),
    eps: Any,
    adj_h: wp.array2d(dtype=Any),
    adj_cx: wp.array2d(dtype=Any),
    adj_cy: wp.array2d(dtype=Any),
    adj_w: wp.array3d(dtype=Any),
):
    """Accumulate dL/dw_ik (+=). Launch dim: (Bw, N, K); a shared (1, N, K) weight sums over b.

    dL/dw_ik = (Y_i - cY_k)^T G_k (X_i - cX_k) + (adj_cX_k . (X_i - cX_k)
    + adj_cY_k . (Y_i - cY_k)) / (s_k + eps), over the meshes where row i is valid.
    """
    bw, i, k = wp.tid()
    b0 = bw
    b1 = bw + 1
    if adj_w.shape[0] == 1:
        b0 = 0
        b1 = x.shape[0]
    acc = type(eps)(0.0)
    for b in range(b0, b1):
        if i < valid_count(n_verts, b, x.shape[1]):
            dx = x[b, i] - centres_x[b, k]
            dy = y[b, i] - centres_y[b, k]
            inv = type(eps)(1.0) / (weight_sums[b, k] + eps)
            acc += wp.dot(dy, adj_h[b, k] * dx) + (wp.dot(adj_cx[b, k], dx) + wp.dot(adj_cy[b, k], dy)) * inv
    adj_w[bw, i, k] = adj_w[bw, i, k] + acc


# --------------------------------------------------------------------------------------------
# overloads: float32 and float64 (one module compile for both)


def _register_overloads():
    for scalar, vec3, mat33 in ((wp.float32, wp.vec3f, wp.mat33f), (wp.float64, wp.vec3d, wp.mat33d)):
        a1v, a2v, a2m, a2s = wp.array(dtype=vec3), wp.array2d(dtype=vec3), wp.array2d(dtype=mat33), wp.array2d(dtype=scalar)
        a3s = wp.array3d(dtype=scalar)
        counts = wp.array(dtype=wp.int32)
        wp.overload(mesh_means_kernel, {"x": a2v, "y": a2v, "n_verts": counts, "mean_x": a1v, "mean_y": a1v})
        wp.overload(one_hot_argmax_kernel, {"weights": a3s, "one_hot": a3s})
        wp.overload(
            procrustes_forward_kernel,
            {
                "x": a2v, "y": a2v, "w": a3s, "n_verts": counts, "mean_x": a1v, "mean_y": a1v, "eps": scalar,
                "rotations": a2m, "translations": a2v, "centres_x": a2v, "centres_y": a2v,
                "weight_sums": a2s, "svd_u": a2m, "svd_s": a2v, "svd_v": a2m,
            },
        )  # fmt: skip
        wp.overload(
            procrustes_adjoint_parts_kernel,
            {
                "svd_u": a2m, "svd_s": a2v, "svd_v": a2m, "centres_x": a2v, "centres_y": a2v,
                "mean_x": a1v, "mean_y": a1v, "eps": scalar, "clamp": scalar,
                "adj_rotations": a2m, "adj_translations": a2v, "adj_centres": a2v,
                "adj_h": a2m, "adj_cx": a2v, "adj_cy": a2v,
            },
        )  # fmt: skip
        wp.overload(
            procrustes_adjoint_points_kernel,
            {
                "x": a2v, "y": a2v, "w": a3s, "n_verts": counts, "centres_x": a2v, "centres_y": a2v,
                "weight_sums": a2s, "eps": scalar, "adj_h": a2m, "adj_cx": a2v, "adj_cy": a2v,
                "adj_x": a2v, "adj_y": a2v,
            },
        )  # fmt: skip
        wp.overload(
            procrustes_adjoint_weights_kernel,
            {
                "x": a2v, "y": a2v, "n_verts": counts, "centres_x": a2v, "centres_y": a2v,
                "weight_sums": a2s, "eps": scalar, "adj_h": a2m, "adj_cx": a2v, "adj_cy": a2v,
                "adj_w": a3s,
            },
        )  # fmt: skip


_register_overloads()


# --------------------------------------------------------------------------------------------
# launch functions


_TYPES = {wp.float32: (wp.vec3f, wp.mat33f), wp.float64: (wp.vec3d, wp.mat33d)}


@dataclass
class ProcrustesState:
    """Forward outputs and the intermediates the adjoint needs (all on one device, one dtype).

    Shapes: rotations (B, K) mat33; translations, centres, centres_y, svd_s (B, K) vec3;
    weight_sums (B, K) scalar; svd_u, svd_v (B, K) mat33; mean_x, mean_y (B,) vec3;
    weights_used (Bw, N, K): the weights the parts were computed with (one-hot if ``hard``).
    """

    rotations: wp.array
    translations: wp.array
    centres: wp.array
    centres_y: wp.array
    weight_sums: wp.array
    svd_u: wp.array
    svd_s: wp.array
    svd_v: wp.array
    mean_x: wp.array
    mean_y: wp.array
    weights_used: wp.array

    @staticmethod
    def allocate(batch: int, n_parts: int, scalar, device, requires_grad: bool = False) -> "ProcrustesState":
        """Empty state for B = ``batch`` meshes and K = ``n_parts`` parts; ``weights_used`` unset."""
        vec3, mat33 = _TYPES[scalar]
        bk = (batch, n_parts)

        def out(dtype, shape=bk):
            return wp.empty(shape, dtype=dtype, device=device, requires_grad=requires_grad)

        def tmp(dtype, shape=bk):
            return wp.empty(shape, dtype=dtype, device=device)

        return ProcrustesState(
            rotations=out(mat33), translations=out(vec3), centres=out(vec3),
            centres_y=tmp(vec3), weight_sums=tmp(scalar), svd_u=tmp(mat33), svd_s=tmp(vec3),
            svd_v=tmp(mat33), mean_x=tmp(vec3, (batch,)), mean_y=tmp(vec3, (batch,)), weights_used=None,
        )  # fmt: skip


def _scalar_of(points: wp.array):
    return wp.float64 if points.dtype == wp.vec3d else wp.float32


def launch_one_hot(weights: wp.array, one_hot: wp.array, device=None, stream=None) -> None:
    """Hard parts: ``one_hot`` (Bw, N, K) = one-hot of the first argmax of ``weights`` (Bw, N, K)."""
    launch(one_hot_argmax_kernel, weights.shape[:2], [weights], [one_hot], device or weights.device, stream)


def launch_forward(
    x: wp.array,
    y: wp.array,
    weights: wp.array,
    n_verts: wp.array,
    state: ProcrustesState,
    eps: float = EPS,
    device=None,
    record_tape: bool = True,
    stream=None,
) -> None:
    """Fill ``state`` with the per-part Procrustes fit of ``y`` to ``x`` (2 launches).

    Args:
        x, y: (B, N) vec3 arrays (float32 or float64): source and target points.
        weights: (Bw, N, K) scalar array, Bw = 1 (shared) or B; soft weights (or a one-hot).
        n_verts: (B,) int32: valid rows per mesh (rows ``i >= n_verts[b]`` are ignored), clamped
            to [0, N]; size 0 = all N valid.
        state: from :meth:`ProcrustesState.allocate` (B, K); ``state.weights_used`` is set to
            ``weights``.
        eps: centroid regulariser.
        stream: CUDA stream to launch on (None: the device's current stream).
    """
    scalar = _scalar_of(x)
    batch, n_parts = state.rotations.shape
    state.weights_used = weights
    device = device or x.device
    launch(mesh_means_kernel, batch, [x, y, n_verts], [state.mean_x, state.mean_y], device, stream, record_tape)
    launch(procrustes_forward_kernel, (batch, n_parts), [x, y, weights, n_verts, state.mean_x, state.mean_y, scalar(eps)],
           [state.rotations, state.translations, state.centres, state.centres_y, state.weight_sums,
            state.svd_u, state.svd_s, state.svd_v], device, stream, record_tape)  # fmt: skip


def launch_backward(
    x: wp.array,
    y: wp.array,
    n_verts: wp.array,
    state: ProcrustesState,
    adj_rotations: wp.array,
    adj_translations: wp.array,
    adj_centres: wp.array,
    adj_x: wp.array | None,
    adj_y: wp.array | None,
    adj_weights: wp.array | None,
    eps: float = EPS,
    clamp: float = GRAD_CLAMP,
    device=None,
    scratch=None,
    stream=None,
) -> None:
    """Accumulate (+=) dL/dx, dL/dy, dL/dweights from dL/d(rotations, translations, centres).

    Args:
        x, y, n_verts, state: as given to / filled by :func:`launch_forward`.
        adj_rotations (B, K) mat33, adj_translations (B, K) vec3, adj_centres (B, K) vec3:
            incoming gradients (zeros where an output is unused).
        adj_x, adj_y: (B, N) vec3 gradient arrays to accumulate into (x and y are accumulated
            together; pass both or neither). adj_weights: (Bw, N, K) like the weights, or None
            (no weight gradient, e.g. hard parts).
        eps: the forward's regulariser. clamp: relative clamp of 1/(s_i + s_j).
        scratch: optional caller-owned (adj_h (B, K) mat33, adj_cx, adj_cy (B, K) vec3);
            allocated here when None.
        stream: CUDA stream to launch on (None: the device's current stream).

    Up to 3 launches.
    """
    scalar = _scalar_of(x)
    vec3, mat33 = _TYPES[scalar]
    batch, n_parts = adj_rotations.shape
    device = device or x.device
    if adj_x is not None or adj_y is not None:
        if adj_x is None or adj_y is None:
            raise ValueError("launch_backward: pass both adj_x and adj_y, or neither")
    if scratch is None:
        scratch = (wp.empty((batch, n_parts), dtype=mat33, device=device),
                   wp.empty((batch, n_parts), dtype=vec3, device=device),
                   wp.empty((batch, n_parts), dtype=vec3, device=device))  # fmt: skip
    adj_h, adj_cx, adj_cy = scratch
    launch(procrustes_adjoint_parts_kernel, (batch, n_parts),
           [state.svd_u, state.svd_s, state.svd_v, state.centres, state.centres_y, state.mean_x, state.mean_y,
            scalar(eps), scalar(clamp), adj_rotations, adj_translations, adj_centres],
           [adj_h, adj_cx, adj_cy], device, stream)  # fmt: skip
    common = [state.centres, state.centres_y, state.weight_sums, scalar(eps), adj_h, adj_cx, adj_cy]
    if adj_x is not None:
        launch(procrustes_adjoint_points_kernel, x.shape, [x, y, state.weights_used, n_verts, *common],
               [adj_x, adj_y], device, stream)  # fmt: skip
    if adj_weights is not None:
        launch(procrustes_adjoint_weights_kernel, adj_weights.shape, [x, y, n_verts, *common], [adj_weights],
               device, stream)  # fmt: skip


def procrustes(
    x: wp.array,
    y: wp.array,
    weights: wp.array,
    n_verts: wp.array,
    hard: bool = False,
    eps: float = EPS,
    tape: wp.Tape | None = None,
) -> ProcrustesState:
    """Warp-native weighted per-part Procrustes, differentiable inside a user's ``wp.Tape``.

    Args:
        x, y: (B, N) vec3 arrays (float32/float64), source and target points.
        weights: (Bw, N, K) scalar array (Bw = 1 shared, or B).
        n_verts: (B,) int32 valid rows per mesh.
        hard: use the one-hot argmax of ``weights`` (then no gradient flows to ``weights``).
        tape: the tape being recorded, if any. Its backward then runs the explicit adjoint,
            reading ``state.rotations.grad``, ``.translations.grad``, ``.centres.grad`` and
            accumulating into ``x.grad``, ``y.grad``, ``weights.grad`` (where present).

    Returns:
        ProcrustesState with ``rotations`` (B, K) mat33, ``translations`` (B, K) vec3 and
        ``centres`` (B, K) vec3 (cX); these three have ``.grad`` arrays when ``tape`` is given.
    """
    device = x.device
    scalar = _scalar_of(x)
    state = ProcrustesState.allocate(n_verts.shape[0], weights.shape[2], scalar, device, requires_grad=tape is not None)
    used = weights
    if hard:
        used = wp.empty(weights.shape, dtype=scalar, device=device)
        launch_one_hot(weights, used, device=device)
    launch_forward(x, y, used, n_verts, state, eps=eps, device=device, record_tape=tape is None)
    if tape is None:
        return state

    def grad_or_scratch(a):
        return a.grad if a.requires_grad else wp.zeros(a.shape, dtype=a.dtype, device=device)

    def backward():
        points = x.requires_grad or y.requires_grad
        launch_backward(
            x, y, n_verts, state, state.rotations.grad, state.translations.grad, state.centres.grad,
            grad_or_scratch(x) if points else None,
            grad_or_scratch(y) if points else None,
            weights.grad if (weights.requires_grad and not hard) else None,
            eps=eps, device=device,
        )  # fmt: skip

    tracked = [state.rotations, state.translations, state.centres] + [a for a in (x, y, weights) if a.requires_grad]
    tape.record_func(backward, tracked)
    return state
