"""Weighted per-part Procrustes: Warp kernels + torch op vs the plain-torch reference, degenerate
parts (empty, single vertex, collinear, planar, isotropic, axisymmetric, identity, 180 degrees),
finite-difference gradients exactly where singular values coincide, padding, Warp-native tape."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

from sfpt_kernels import procrustes as kp
from sfpt_warp.errors import InputError
from sfpt_warp.ops.procrustes import weighted_procrustes
from sfpt_warp.reference.procrustes import weighted_procrustes as reference

F64 = torch.float64


# ------------------------------------------------------------------------------------------
# helpers


def axis_angle(axis, angle: float) -> torch.Tensor:
    """(3, 3) float64 rotation by ``angle`` (rad) about ``axis`` (Rodrigues)."""
    a = torch.as_tensor(axis, dtype=F64)
    a = a / a.norm()
    k = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=F64)
    return torch.eye(3, dtype=F64) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def random_rotation(gen: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=F64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def cube():
    return torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=F64)


def tetrahedron():
    return torch.tensor([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=F64)


def octahedron():
    e = torch.eye(3, dtype=F64)
    return torch.cat([e, -e])


def axisymmetric():
    """Regular hexagon (radius 1, z = 0) plus two poles at z = +-2: covariance diag(3, 3, 8)."""
    a = torch.arange(6, dtype=F64) * (math.pi / 3)
    ring = torch.stack([a.cos(), a.sin(), torch.zeros(6, dtype=F64)], 1)
    return torch.cat([ring, torch.tensor([[0, 0, 2.0], [0, 0, -2.0]], dtype=F64)])


def planar(gen):
    p = torch.randn(6, 3, generator=gen, dtype=F64)
    p[:, 2] = 0.0
    return p @ random_rotation(gen).T


def collinear(gen):
    d = torch.randn(3, generator=gen, dtype=F64)
    return torch.linspace(-1, 1, 5, dtype=F64)[:, None] * d


def single():
    return torch.tensor([[0.3, -0.2, 0.5]], dtype=F64)


def two_part_case(part0: torch.Tensor, rot0: torch.Tensor, gen: torch.Generator, n_parts: int = 2):
    """One mesh: part 0 = ``part0`` (moved by rot0 about its own origin, then shifted), part 1 =
    8 generic random points (random rotation); parts >= 2 empty. Returns X, Y (1, N, 3),
    one-hot weights (N, K) and the true rotations (K0=2, 3, 3)."""
    p1 = torch.randn(8, 3, generator=gen, dtype=F64) * torch.tensor([1.0, 0.6, 0.3], dtype=F64)
    rot1 = random_rotation(gen)
    off0, off1 = torch.tensor([0.5, 1.0, -0.3], dtype=F64), torch.tensor([-1.0, 0.2, 0.4], dtype=F64)
    x = torch.cat([part0 + off0, p1 + off1])
    y = torch.cat([part0 @ rot0.T + off0 + torch.tensor([0.1, -0.2, 0.3], dtype=F64), p1 @ rot1.T + off1])
    w = torch.zeros(len(x), n_parts, dtype=F64)
    w[: len(part0), 0] = 1.0
    w[len(part0) :, 1] = 1.0
    return x[None], y[None], w, torch.stack([rot0, rot1])


def loss_terms(gen, batch, n_parts, dtype, device):
    """Random cotangents for (rotations, translations, centres)."""
    g = [torch.randn(batch, n_parts, *s, generator=gen, dtype=F64) for s in ((3, 3), (3,), (3,))]
    return [t.to(device=device, dtype=dtype) for t in g]


def leaf(a: torch.Tensor, device, dtype=None) -> torch.Tensor:
    """A fresh leaf copy of ``a`` on ``device`` (never the caller's tensor) that requires grad."""
    return a.detach().clone().to(device=device, dtype=dtype or a.dtype).requires_grad_()


def scalar_loss(outputs, cotangents):
    return sum((o * g).sum() for o, g in zip(outputs, cotangents))


def assert_proper(r: torch.Tensor, atol: float):
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand_as(r)
    torch.testing.assert_close(r @ r.transpose(-1, -2), eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(r.shape[:-2], dtype=r.dtype, device=r.device),
                               atol=atol, rtol=0)  # fmt: skip


TOL = {torch.float32: 2e-5, torch.float64: 1e-10}


# ------------------------------------------------------------------------------------------
# forward


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shared", [True, False])
def test_forward_matches_reference(device, dtype, shared):
    gen = torch.Generator().manual_seed(1)
    B, N, K = 2, 40, 4
    x = torch.randn(B, N, 3, generator=gen, dtype=F64)
    rots = torch.stack([random_rotation(gen) for _ in range(B)])
    y = x @ rots.transpose(1, 2) + 0.05 * torch.randn(B, N, 3, generator=gen, dtype=F64)
    w = torch.rand(N, K, generator=gen, dtype=F64) if shared else torch.rand(B, N, K, generator=gen, dtype=F64)
    w = w / w.sum(-1, keepdim=True)
    n = torch.tensor([N, 29])
    want = reference(x, y, w, n, return_centres=True)
    args = [t.to(device=device, dtype=dtype) for t in (x, y, w)]
    got = weighted_procrustes(*args, n_verts=n.to(device), return_centres=True)
    for g, r in zip(got, want):
        assert g.dtype == dtype and g.device.type == torch.device(device).type
        torch.testing.assert_close(g.double().cpu(), r, atol=TOL[dtype] * 10, rtol=0)
    assert_proper(got[0].double(), atol=TOL[dtype])


def test_centres_equal_the_centroid_op(device):
    """cX is exactly the centroid op's part centre (same eps-regularised definition)."""
    from sfpt_warp.ops import part_centroids

    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 11, 3, generator=gen, dtype=F64).to(device)
    w = torch.rand(11, 3, generator=gen, dtype=F64).to(device)
    w[:, 2] = 0.0  # an empty part too
    n = torch.tensor([11, 6], device=device)
    _, _, c = weighted_procrustes(x, x.flip(1), w, n_verts=n, return_centres=True)
    torch.testing.assert_close(c, part_centroids(x, w, n_verts=n), atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_recovers_known_rotations_hard_parts(device, dtype):
    """Noise-free rigid motion per part: R_k exact and Y = R_k (X - cX_k) + cX_k + t_k on the part."""
    gen = torch.Generator().manual_seed(2)
    B, N, K = 2, 48, 4
    x = torch.randn(B, N, 3, generator=gen, dtype=F64)
    rots = torch.stack([torch.stack([random_rotation(gen) for _ in range(K)]) for _ in range(B)])
    shifts = torch.randn(B, K, 3, generator=gen, dtype=F64)
    soft = torch.rand(N, K, generator=gen, dtype=F64)
    labels = soft.argmax(-1)
    y = torch.einsum("bnij,bnj->bni", rots[:, labels], x) + shifts[:, labels]
    r, t, c = weighted_procrustes(*(a.to(device=device, dtype=dtype) for a in (x, y, soft)), hard=True,
                                  return_centres=True)  # fmt: skip
    tol = TOL[dtype] * 10
    torch.testing.assert_close(r.double().cpu(), rots, atol=tol, rtol=0)
    posed = torch.einsum("bnij,bnj->bni", r.double().cpu()[:, labels], x - c.double().cpu()[:, labels])
    posed = posed + (c + t).double().cpu()[:, labels]
    # centres are eps-regularised towards the mesh mean: the fit is exact up to O(eps) = 1e-6
    torch.testing.assert_close(posed, y, atol=max(tol * 10, 2e-6), rtol=0)
    # hard=True equals the soft op on the one-hot weights
    one_hot = torch.nn.functional.one_hot(labels, K).to(dtype=dtype, device=device)
    r2, t2 = weighted_procrustes(x.to(device, dtype), y.to(device, dtype), one_hot)
    torch.testing.assert_close(r2, r, atol=tol, rtol=0)
    torch.testing.assert_close(t2, t, atol=tol, rtol=0)


def test_reflection_gives_proper_rotation(device):
    """Y = mirror image of X: the unconstrained fit is a reflection; ours has det +1 and matches
    the det-corrected reference (the optimum over SO(3))."""
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(1, 20, 3, generator=gen, dtype=F64) * torch.tensor([2.0, 1.0, 0.5], dtype=F64)
    y = x * torch.tensor([-1.0, 1.0, 1.0], dtype=F64)
    w = torch.ones(20, 1, dtype=F64)
    for dtype in (torch.float32, torch.float64):
        r, _ = weighted_procrustes(x.to(device, dtype), y.to(device, dtype), w.to(device, dtype))
        assert_proper(r.double().cpu(), atol=TOL[dtype] * 10)
        torch.testing.assert_close(r.double().cpu(), reference(x, y, w)[0], atol=TOL[dtype] * 10, rtol=0)
        # the plain SVD solution U V^T would be the reflection diag(-1, 1, 1)
        u, _, vh = torch.linalg.svd(torch.einsum("ni,nj->ij", y[0] - y[0].mean(0), x[0] - x[0].mean(0)))
        assert torch.linalg.det(u @ vh) < 0


CASES_UNIQUE = ["cube", "tetrahedron", "octahedron", "axisymmetric", "planar", "identity", "identity_cube",
                "rot180", "rot180_axisymmetric"]  # fmt: skip


def make_case(name: str, seed: int = 0):
    """(x, y, w, true rotations or None) for one hand-made part 0 next to a generic part 1."""
    gen = torch.Generator().manual_seed(seed)
    q = random_rotation(gen)
    shapes = {
        "cube": (cube(), q), "tetrahedron": (tetrahedron(), q), "octahedron": (octahedron(), q),
        "axisymmetric": (axisymmetric(), q), "planar": (planar(gen), q),
        "identity": (torch.randn(7, 3, generator=gen, dtype=F64), torch.eye(3, dtype=F64)),
        "identity_cube": (cube(), torch.eye(3, dtype=F64)),
        "rot180": (torch.randn(7, 3, generator=gen, dtype=F64), axis_angle([1.0, 2.0, -0.5], math.pi)),
        "rot180_axisymmetric": (axisymmetric(), axis_angle([0, 0, 1.0], math.pi)),
        "collinear": (collinear(gen), q), "single": (single(), q),
    }  # fmt: skip
    part0, rot0 = shapes[name]
    x, y, w, rots = two_part_case(part0, rot0, gen, n_parts=3)  # part 2 is empty
    if name.startswith("identity"):
        y = x.clone()
        rots = torch.eye(3, dtype=F64).expand(2, 3, 3)
    return x, y, w, (rots if name in CASES_UNIQUE else None)


@pytest.mark.parametrize("name", CASES_UNIQUE + ["collinear", "single"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_parts_forward_and_finite_gradient(device, name, dtype):
    """Coincident / zero singular values, empty part 2: proper rotations, the true rotation where it
    is unique, the mesh mean as the empty part's centre, and finite gradients everywhere."""
    x, y, w, rots = make_case(name)
    xs, ys, ws = (leaf(a, device, dtype) for a in (x, y, w))
    r, t, c = weighted_procrustes(xs, ys, ws, return_centres=True)
    assert torch.isfinite(r).all() and torch.isfinite(t).all() and torch.isfinite(c).all()
    assert_proper(r.double().cpu(), atol=TOL[dtype] * 10)
    rd = r.detach().double().cpu()
    if rots is not None:
        torch.testing.assert_close(rd[0, :2], rots, atol=TOL[dtype] * 20, rtol=0)
    elif name == "collinear":  # rotation about the line is free; the line itself must map right
        d_x, d_y = x[0, 4] - x[0, 0], y[0, 4] - y[0, 0]
        torch.testing.assert_close(rd[0, 0] @ d_x, d_y, atol=TOL[dtype] * 100, rtol=0)
    # empty part: identity rotation, centre = mesh mean, translation = mean shift
    torch.testing.assert_close(rd[0, 2], torch.eye(3, dtype=F64), atol=TOL[dtype], rtol=0)
    torch.testing.assert_close(c[0, 2].detach().double().cpu(), x[0].mean(0), atol=TOL[dtype] * 10, rtol=0)
    torch.testing.assert_close(t[0, 2].detach().double().cpu(), (y - x)[0].mean(0), atol=TOL[dtype] * 10, rtol=0)
    cot = loss_terms(torch.Generator().manual_seed(5), 1, 3, dtype, device)
    scalar_loss((r, t, c), cot).backward()
    for a in (xs, ys, ws):
        assert a.grad is not None and torch.isfinite(a.grad).all()


# ------------------------------------------------------------------------------------------
# gradients


def _gradcheck_case(x, y, w, n=None, hard=False, eps=1e-6):
    def f(x_, y_, w_):
        return weighted_procrustes(x_, y_, w_, n_verts=n, hard=hard, return_centres=True, eps=eps)

    inputs = tuple(leaf(a, a.device) for a in (x, y, w))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("name", CASES_UNIQUE)
def test_gradcheck_coincident_singular_values(device, name):
    """Central finite differences in float64 exactly where singular values coincide (isotropic,
    axisymmetric, identity covariance) or are zero (planar), and at a 180 degree rotation."""
    x, y, w, _ = make_case(name)
    w = w[:, :2]  # no empty part: its rotation is not differentiable in its (zero) weights
    _gradcheck_case(*(a.to(device) for a in (x, y, w)))


def test_coincident_case_really_coincides():
    """Guard the test above: the hand-made covariances do have repeated singular values."""
    expected_pairs = {"cube": 3, "tetrahedron": 3, "octahedron": 3, "identity_cube": 3, "axisymmetric": 1,
                      "rot180_axisymmetric": 1}  # fmt: skip
    for name, pairs in expected_pairs.items():
        x, y, w, _ = make_case(name)
        p = w[:, 0] > 0
        dx, dy = x[0, p] - x[0, p].mean(0), y[0, p] - y[0, p].mean(0)
        s = torch.linalg.svdvals(dy.T @ dx)
        close = [(i, j) for i in range(3) for j in range(i + 1, 3) if abs(s[i] - s[j]) < 1e-9 * s[0]]
        assert len(close) == pairs, (name, s)


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("eps", [1e-6, 0.5])
def test_gradcheck_generic_soft_padded(device, shared, eps):
    """Generic soft parts, padded batch; eps = 0.5 makes the centroid's mesh-mean term visible."""
    gen = torch.Generator().manual_seed(7)
    B, N, K = 2, 9, 3
    x = torch.randn(B, N, 3, generator=gen, dtype=F64)
    y = torch.randn(B, N, 3, generator=gen, dtype=F64)
    w = torch.rand(N, K, generator=gen, dtype=F64) if shared else torch.rand(B, N, K, generator=gen, dtype=F64)
    _gradcheck_case(x.to(device), y.to(device), w.to(device), n=torch.tensor([N, 7], device=device), eps=eps)


def test_hard_parts_gradient(device):
    """hard=True: gradients to X and Y (finite differences), none to the weights."""
    gen = torch.Generator().manual_seed(8)
    B, N, K = 2, 16, 2
    x = leaf(torch.randn(B, N, 3, generator=gen, dtype=F64), device)
    y = leaf(torch.randn(B, N, 3, generator=gen, dtype=F64), device)
    w = leaf(torch.rand(N, K, generator=gen, dtype=F64), device)
    assert torch.autograd.gradcheck(lambda a, b: weighted_procrustes(a, b, w, hard=True, return_centres=True), (x, y))
    r, t = weighted_procrustes(x, y, w, hard=True)
    (r.sum() + t.sum()).backward()
    assert w.grad is None and x.grad is not None


def test_double_backward_raises(device):
    gen = torch.Generator().manual_seed(9)
    x = leaf(torch.randn(1, 8, 3, generator=gen, dtype=F64), device)
    y = torch.randn(1, 8, 3, generator=gen, dtype=F64).to(device)
    w = torch.rand(8, 2, generator=gen, dtype=F64).to(device)
    r, _ = weighted_procrustes(x, y, w)
    (g,) = torch.autograd.grad(r.square().sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="double backward"):
        g.sum().backward()


# ------------------------------------------------------------------------------------------
# properties, padding


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    shift=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
)
def test_property_translation_and_rotation_equivariance(seed, shift):
    """R(X, Y + tau) = R(X, Y), t -> t + tau; R(X, Q Y) = Q R(X, Y), t -> Q cY - cX."""
    gen = torch.Generator().manual_seed(seed)
    B, N, K = 1, 12, 2
    x = torch.randn(B, N, 3, generator=gen, dtype=F64)
    y = x @ random_rotation(gen).T + 0.3 * torch.randn(B, N, 3, generator=gen, dtype=F64)
    w = torch.rand(N, K, generator=gen, dtype=F64)
    q = random_rotation(gen)
    tau = torch.tensor(shift, dtype=F64)
    r, t, c = weighted_procrustes(x, y, w, return_centres=True)
    r1, t1 = weighted_procrustes(x, y + tau, w)
    torch.testing.assert_close(r1, r, atol=1e-9, rtol=0)
    torch.testing.assert_close(t1, t + tau, atol=1e-9, rtol=0)
    r2, t2 = weighted_procrustes(x, y @ q.T, w)
    torch.testing.assert_close(r2, q @ r, atol=1e-9, rtol=0)
    torch.testing.assert_close(t2, (c + t) @ q.T - c, atol=1e-9, rtol=0)


@pytest.mark.parametrize("shared", [True, False])
def test_padded_batch_equals_one_by_one(device, shared):
    """Different n_verts in one padded batch: outputs and gradients equal each mesh alone;
    padded rows get zero gradient and do not influence anything."""
    gen = torch.Generator().manual_seed(11)
    B, N, K = 3, 14, 3
    counts = [14, 9, 5]
    x = torch.randn(B, N, 3, generator=gen, dtype=F64)
    y = torch.randn(B, N, 3, generator=gen, dtype=F64)
    w = torch.rand(N, K, generator=gen, dtype=F64) if shared else torch.rand(B, N, K, generator=gen, dtype=F64)
    for b in range(1, B):  # garbage in the padding must not matter
        x[b, counts[b] :] = 1e3
        y[b, counts[b] :] = -1e3
    cot = loss_terms(gen, B, K, F64, device)
    xs, ys, ws = (leaf(a, device) for a in (x, y, w))
    out = weighted_procrustes(xs, ys, ws, n_verts=torch.tensor(counts, device=device), return_centres=True)
    scalar_loss(out, cot).backward()
    w_grad_sum = torch.zeros(N, K, dtype=F64)
    for b, n in enumerate(counts):
        xb, yb = (leaf(a[b : b + 1, :n], device) for a in (x, y))
        wb = leaf(w[:n] if shared else w[b : b + 1, :n], device)
        ob = weighted_procrustes(xb, yb, wb, return_centres=True)
        scalar_loss(ob, [g[b : b + 1] for g in cot]).backward()
        for o, o1 in zip(out, ob):
            torch.testing.assert_close(o[b : b + 1], o1.detach(), atol=1e-12, rtol=0)
        torch.testing.assert_close(xs.grad[b, :n], xb.grad[0], atol=1e-10, rtol=0)
        torch.testing.assert_close(ys.grad[b, :n], yb.grad[0], atol=1e-10, rtol=0)
        assert (xs.grad[b, n:] == 0).all() and (ys.grad[b, n:] == 0).all()
        if shared:
            w_grad_sum[:n] += wb.grad.cpu()
        else:
            torch.testing.assert_close(ws.grad[b, :n], wb.grad[0], atol=1e-10, rtol=0)
            assert (ws.grad[b, n:] == 0).all()
    if shared:
        torch.testing.assert_close(ws.grad.cpu(), w_grad_sum, atol=1e-10, rtol=0)


# ------------------------------------------------------------------------------------------
# Warp-native


@wp.kernel
def _dot_loss_kernel(
    r: wp.array2d(dtype=wp.mat33d),
    t: wp.array2d(dtype=wp.vec3d),
    c: wp.array2d(dtype=wp.vec3d),
    gr: wp.array2d(dtype=wp.mat33d),
    gt: wp.array2d(dtype=wp.vec3d),
    gc: wp.array2d(dtype=wp.vec3d),
    loss: wp.array(dtype=wp.float64),
):
    b, k = wp.tid()
    s = wp.ddot(r[b, k], gr[b, k]) + wp.dot(t[b, k], gt[b, k]) + wp.dot(c[b, k], gc[b, k])
    wp.atomic_add(loss, 0, s)


@pytest.mark.parametrize("hard", [False, True])
def test_warp_native_tape_matches_torch_op(device, hard):
    """sfpt_kernels.procrustes.procrustes inside a wp.Tape: tape.backward gives the torch op's grads."""
    gen = torch.Generator().manual_seed(12)
    B, N, K = 2, 10, 3
    x = torch.randn(B, N, 3, generator=gen, dtype=F64)
    y = torch.randn(B, N, 3, generator=gen, dtype=F64)
    w = torch.rand(B, N, K, generator=gen, dtype=F64)
    counts = torch.tensor([10, 8], dtype=torch.int32)
    cot = loss_terms(gen, B, K, F64, "cpu")
    wdev = "cpu" if device == "cpu" else "cuda:0"
    wx, wy = (wp.array(a.numpy(), dtype=wp.vec3d, device=wdev, requires_grad=True) for a in (x, y))
    ww = wp.array(w.numpy(), dtype=wp.float64, device=wdev, requires_grad=True)
    wn = wp.array(counts.numpy(), dtype=wp.int32, device=wdev)
    gr = wp.array(cot[0].numpy(), dtype=wp.mat33d, device=wdev)
    gt, gc = (wp.array(g.numpy(), dtype=wp.vec3d, device=wdev) for g in cot[1:])
    loss = wp.zeros(1, dtype=wp.float64, device=wdev, requires_grad=True)
    tape = wp.Tape()
    with tape:
        state = kp.procrustes(wx, wy, ww, wn, hard=hard, tape=tape)
        wp.launch(_dot_loss_kernel, dim=(B, K), inputs=[state.rotations, state.translations, state.centres,
                                                         gr, gt, gc], outputs=[loss], device=wdev)  # fmt: skip
    tape.backward(loss=loss)

    xs, ys, ws = (leaf(a, device) for a in (x, y, w))
    out = weighted_procrustes(xs, ys, ws, n_verts=counts.to(device), hard=hard, return_centres=True)
    total = scalar_loss(out, [g.to(device) for g in cot])
    total.backward()
    assert loss.numpy()[0] == pytest.approx(total.item(), abs=1e-10)
    np.testing.assert_allclose(wx.grad.numpy(), xs.grad.cpu().numpy(), atol=1e-10)
    np.testing.assert_allclose(wy.grad.numpy(), ys.grad.cpu().numpy(), atol=1e-10)
    want_w = np.zeros((B, N, K)) if hard else ws.grad.cpu().numpy()
    np.testing.assert_allclose(ww.grad.numpy(), want_w, atol=1e-10)
    tape.zero()
    assert not wx.grad.numpy().any() and not state.rotations.grad.numpy().any()


# ------------------------------------------------------------------------------------------
# bad input


def test_bad_input_raises_input_error():
    x = torch.randn(2, 5, 3)
    w = torch.rand(5, 2)
    with pytest.raises(InputError, match="X must have shape"):
        weighted_procrustes(x[..., :2], x[..., :2], w)
    with pytest.raises(InputError, match="Y has shape"):
        weighted_procrustes(x, x[:, :4], w)
    with pytest.raises(InputError, match="weights must have shape"):
        weighted_procrustes(x, x, torch.rand(4, 2))
    with pytest.raises(InputError, match="weights must have shape"):
        weighted_procrustes(x, x, torch.rand(3, 5, 2))
    with pytest.raises(InputError, match="dtype"):
        weighted_procrustes(x, x.double(), w)
    with pytest.raises(InputError, match="n_verts"):
        weighted_procrustes(x, x, w, n_verts=torch.tensor([5, 6]))
    with pytest.raises(InputError, match="n_verts"):
        weighted_procrustes(x, x, w, n_verts=torch.tensor([5]))
