"""The per-step work of the joint LBS fit of K part transforms (damped Gauss-Newton), in Warp.

The fit (``sfpt_warp.source_fit``, whose docstring has the objective) minimises, per mesh b,
``mean_i ‖Σ_k w_ik (R_k (v̄_i − C_k) + C_k + t_k) − p_i‖² + μ Σ_k m_k (ρ² (3 − tr R_k R0_kᵀ) + ‖t_k − t0_k‖²)``
over left rotation increments ``R_k ← exp([ω_k]×) R_k`` and translation increments. One step is
four launches here (normal equations, trial transforms, residual, accept) around two torch
products (the vertices' blended affine maps, the gradient's moments) and a torch linear solve; written for float64, which the fit
always computes in.

Arrays (batch first; K parts, N vertices, padded rows i ≥ n_verts[b]):

    moments   (B, K, K) mat44d   Σ_i w_ik w_il h_i h_iᵀ / n_b, h_i = [v̄_i; 1]   (once per fit)
    grad_mom  (B, K, 4, 3) f64   G_ka = Σ_i w_ik h_ia r_i                      (each step, torch)
    rot, R0   (B, K) mat33d      current / start rotations (column-vector convention)
    trans, t0 (B, K) vec3d       current / start translations about the centres
    centres   (B, K) vec3d
    mass      (B, K) f64         Σ_i w_ik / n_b
    mu        (B,) f64           prior strength per mesh (0 = none); rho2 = ρ² a float
    lam       (B,) f64           Levenberg-Marquardt damping, relative to the diagonal
    H, g      (B, 6K, 6K), (B, 6K) f64: the damped normal equations, per part [ω_k; τ_k]

**Normal equations in closed form.** With U_k = [R_k | −R_k C_k] (3 × 4, columns u_ka) the
residual's Jacobian for vertex i and part k is w_ik [−[U_k h_i]× | I], so with M = moments_kl
and P = U_k M U_lᵀ (3 × 3) the (k, l) block of JᵀJ / n is

    [[ tr(P) I − Pᵀ,          [U_k M_{:,3}]× ],
     [ −[U_l M_{3,:}ᵀ]×,       M_33 I         ]]

(from ``−[a]×[b]× = (a·b) I − b aᵀ``), and the half-gradient is g_k = [Σ_a u_ka × G_ka; G_k3] / n
plus the prior's ``μ m_k [ρ² ½ vee(R_k R0_kᵀ); t_k − t0_k]``, whose Gauss-Newton Hessian μ m_k
[ρ² I, I] is added to the diagonal block. The damping adds ``lam · diag(H) + 1e-12 · mean(diag H)``
(the floor keeps an empty part's rows non-singular: it does not move).

Launch layout: normal equations one thread per (b, k, l) (the (k, k) thread also writes g_k and
damps its block); trial transforms one per (b, k); residual one per (b, i) from its blended
affine map Σ_k w_ik [R_k | o_k] (a (N × K) @ (K × 12) product in torch: a BLAS call on the CPU,
where a loop over the parts per vertex is 5× slower); accept one per mesh b, looping over its K parts. No atomics: deterministic on every
device. No launch reads the device from the host.
"""

from __future__ import annotations

import warp as wp

from ._common import VEC12, launch, valid_count

wp.set_module_options({"enable_backward": False})

mat34d = wp.types.matrix(shape=(3, 4), dtype=wp.float64)
vec12d = VEC12[wp.float64]

FLOOR = wp.constant(wp.float64(1e-12))
"""The damping floor, relative to the mean of H's diagonal."""


@wp.func
def _part_map(r: wp.mat33d, c: wp.vec3d):
    """U = [R | −R c] (3 × 4): maps h = [v̄; 1] to R (v̄ − c)."""
    o = -(r @ c)
    return mat34d(
        r[0, 0], r[0, 1], r[0, 2], o[0],
        r[1, 0], r[1, 1], r[1, 2], o[1],
        r[2, 0], r[2, 1], r[2, 2], o[2],
    )  # fmt: skip


@wp.func
def _rot_trace(m: wp.mat44d, u: mat34d):
    """tr(U M Uᵀ) of a diagonal block: its three rotation diagonal entries sum to twice this."""
    p = u @ m @ wp.transpose(u)
    return wp.trace(p)


@wp.kernel
def normal_equations_kernel(
    moments: wp.array3d(dtype=wp.mat44d),
    grad_mom: wp.array4d(dtype=wp.float64),
    rot: wp.array2d(dtype=wp.mat33d),
    trans: wp.array2d(dtype=wp.vec3d),
    centres: wp.array2d(dtype=wp.vec3d),
    rot0: wp.array2d(dtype=wp.mat33d),
    trans0: wp.array2d(dtype=wp.vec3d),
    mass: wp.array2d(dtype=wp.float64),
    mu: wp.array(dtype=wp.float64),
    inv_n: wp.array(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    rho2: wp.float64,
    H: wp.array3d(dtype=wp.float64),
    g: wp.array2d(dtype=wp.float64),
):
    """Thread (b, k, l): the (k, l) 6 × 6 block of the damped H; the (k, k) thread also g_k."""
    b, k, l = wp.tid()
    m = moments[b, k, l]
    uk = _part_map(rot[b, k], centres[b, k])
    ul = _part_map(rot[b, l], centres[b, l])
    p = uk @ m @ wp.transpose(ul)
    tr = wp.trace(p)
    col3 = wp.vec4d(m[0, 3], m[1, 3], m[2, 3], m[3, 3])
    row3 = wp.vec4d(m[3, 0], m[3, 1], m[3, 2], m[3, 3])
    rt = wp.skew(uk @ col3)  # rows ω_k, columns τ_l
    tr_ = -wp.skew(ul @ row3)  # rows τ_k, columns ω_l
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    for i in range(3):
        for j in range(3):
            eye = one if i == j else zero
            H[b, 6 * k + i, 6 * l + j] = tr * eye - p[j, i]
            H[b, 6 * k + i, 6 * l + 3 + j] = rt[i, j]
            H[b, 6 * k + 3 + i, 6 * l + j] = tr_[i, j]
            H[b, 6 * k + 3 + i, 6 * l + 3 + j] = m[3, 3] * eye
    if k != l:
        return
    # the diagonal block: prior, damping, and g_k
    n_parts = rot.shape[1]
    mu_b = mu[b]
    total = zero  # Σ of H's diagonal (prior included), over all parts of the mesh
    for kk in range(n_parts):
        mkk = moments[b, kk, kk]
        total += wp.float64(2.0) * _rot_trace(mkk, _part_map(rot[b, kk], centres[b, kk]))
        total += wp.float64(3.0) * mkk[3, 3] + wp.float64(3.0) * mu_b * mass[b, kk] * (rho2 + one)
    floor = wp.max(FLOOR * total / wp.float64(6 * n_parts), wp.float64(1e-30))
    prior_r = mu_b * mass[b, k] * rho2
    prior_t = mu_b * mass[b, k]
    for i in range(3):
        d = tr - p[i, i] + prior_r
        H[b, 6 * k + i, 6 * k + i] = d + lam[b] * d + floor
        d = m[3, 3] + prior_t
        H[b, 6 * k + 3 + i, 6 * k + 3 + i] = d + lam[b] * d + floor
    # g_k = [Σ_a u_a × G_a ; G_3] / n + prior
    gr = wp.vec3d()
    for a in range(4):
        ga = wp.vec3d(grad_mom[b, k, a, 0], grad_mom[b, k, a, 1], grad_mom[b, k, a, 2])
        gr += wp.cross(wp.vec3d(uk[0, a], uk[1, a], uk[2, a]), ga)
    gt = wp.vec3d(grad_mom[b, k, 3, 0], grad_mom[b, k, 3, 1], grad_mom[b, k, 3, 2])
    rr0 = rot[b, k] @ wp.transpose(rot0[b, k])
    vee = wp.vec3d(rr0[2, 1] - rr0[1, 2], rr0[0, 2] - rr0[2, 0], rr0[1, 0] - rr0[0, 1])
    dt = trans[b, k] - trans0[b, k]
    s = inv_n[b]
    half = wp.float64(0.5)
    for i in range(3):
        g[b, 6 * k + i] = gr[i] * s + prior_r * half * vee[i]
        g[b, 6 * k + 3 + i] = gt[i] * s + prior_t * dt[i]


@wp.func
def _exp_so3(w: wp.vec3d):
    """Rodrigues: I + sinc(θ) S + ½ sinc²(θ/2) S², S = [w]× (series below θ = 1e-4)."""
    th = wp.length(w)
    s = wp.skew(w)
    a = wp.float64(0.0)
    c = wp.float64(0.0)
    if th < wp.float64(1e-4):
        th2 = th * th
        a = wp.float64(1.0) - th2 / wp.float64(6.0)
        c = wp.float64(0.5) - th2 / wp.float64(24.0)
    else:
        h = wp.sin(wp.float64(0.5) * th) / th
        a = wp.sin(th) / th
        c = wp.float64(2.0) * h * h
    return wp.identity(n=3, dtype=wp.float64) + a * s + c * (s @ s)


@wp.kernel
def trial_kernel(
    delta: wp.array2d(dtype=wp.float64),
    rot: wp.array2d(dtype=wp.mat33d),
    trans: wp.array2d(dtype=wp.vec3d),
    centres: wp.array2d(dtype=wp.vec3d),
    rot_new: wp.array2d(dtype=wp.mat33d),
    trans_new: wp.array2d(dtype=wp.vec3d),
    affine_new: wp.array2d(dtype=vec12d),
):
    """Thread (b, k): R' = exp(−[ω_k]×) R_k, t' = t_k − τ_k from the solution δ_k = [ω_k; τ_k]
    (δ = 0 gives R, t exactly), and the part's affine map [R' | C_k + t' − R' C_k] (row-major)."""
    b, k = wp.tid()
    w = wp.vec3d(delta[b, 6 * k], delta[b, 6 * k + 1], delta[b, 6 * k + 2])
    tau = wp.vec3d(delta[b, 6 * k + 3], delta[b, 6 * k + 4], delta[b, 6 * k + 5])
    r = _exp_so3(-w) @ rot[b, k]
    t = trans[b, k] - tau
    c = centres[b, k]
    o = c + t - r @ c
    rot_new[b, k] = r
    trans_new[b, k] = t
    affine_new[b, k] = vec12d(
        r[0, 0], r[0, 1], r[0, 2], o[0],
        r[1, 0], r[1, 1], r[1, 2], o[1],
        r[2, 0], r[2, 1], r[2, 2], o[2],
    )  # fmt: skip


@wp.kernel
def residual_kernel(
    rest: wp.array2d(dtype=wp.vec3d),
    posed: wp.array2d(dtype=wp.vec3d),
    blended: wp.array2d(dtype=vec12d),
    n_verts: wp.array(dtype=wp.int32),
    residual: wp.array2d(dtype=wp.vec3d),
    sq: wp.array2d(dtype=wp.float64),
):
    """Thread (b, i): r_i = A_i [v̄_i; 1] − p_i and ‖r_i‖², with A_i = Σ_k w_ik [R_k | o_k] the
    vertex's blended affine map (a torch product); 0 on padding."""
    b, i = wp.tid()
    if i >= valid_count(n_verts, b, rest.shape[1]):
        residual[b, i] = wp.vec3d()
        sq[b, i] = wp.float64(0.0)
        return
    x = rest[b, i]
    a = blended[b, i]
    y = wp.vec3d(a[0] * x[0] + a[1] * x[1] + a[2] * x[2] + a[3],
                 a[4] * x[0] + a[5] * x[1] + a[6] * x[2] + a[7],
                 a[8] * x[0] + a[9] * x[1] + a[10] * x[2] + a[11])  # fmt: skip
    r = y - posed[b, i]
    residual[b, i] = r
    sq[b, i] = wp.dot(r, r)


@wp.kernel
def accept_kernel(
    sq_sum: wp.array(dtype=wp.float64),
    inv_n: wp.array(dtype=wp.float64),
    mu: wp.array(dtype=wp.float64),
    mass: wp.array2d(dtype=wp.float64),
    rot0: wp.array2d(dtype=wp.mat33d),
    trans0: wp.array2d(dtype=wp.vec3d),
    rot_new: wp.array2d(dtype=wp.mat33d),
    trans_new: wp.array2d(dtype=wp.vec3d),
    rho2: wp.float64,
    tol: wp.float64,
    rot: wp.array2d(dtype=wp.mat33d),
    trans: wp.array2d(dtype=wp.vec3d),
    energy: wp.array(dtype=wp.float64),
    mse: wp.array(dtype=wp.float64),
    lam: wp.array(dtype=wp.float64),
    accepted: wp.array(dtype=wp.int64),
    done: wp.array(dtype=wp.int32),
    ok: wp.array(dtype=wp.int32),
):
    """Thread b: the trial's objective; keep it (and shrink the damping 3×) if it is lower, else
    grow the damping 10×; flag the mesh done once a kept step gains less than ``tol`` (relative)
    or the damping reaches 1e4."""
    b = wp.tid()
    data = sq_sum[b] * inv_n[b]
    prior = wp.float64(0.0)
    for k in range(rot.shape[1]):
        r = rot_new[b, k]
        r0 = rot0[b, k]
        cos_term = wp.float64(3.0)
        for i in range(3):
            for j in range(3):
                cos_term -= r[i, j] * r0[i, j]
        d = trans_new[b, k] - trans0[b, k]
        prior += mass[b, k] * (rho2 * cos_term + wp.dot(d, d))
    e = data + mu[b] * prior
    keep = e < energy[b]  # False for a non-finite trial (a singular solve)
    gain = wp.float64(0.0)
    if keep:
        for k in range(rot.shape[1]):
            rot[b, k] = rot_new[b, k]
            trans[b, k] = trans_new[b, k]
        gain = (energy[b] - e) / wp.max(energy[b], wp.float64(1e-300))
        energy[b] = e
        mse[b] = data
        lam[b] = lam[b] / wp.float64(3.0)
        accepted[b] = accepted[b] + wp.int64(1)
        ok[b] = 1
    else:
        lam[b] = lam[b] * wp.float64(10.0)
        ok[b] = 0
    if (keep and gain < tol) or lam[b] >= wp.float64(1e4):
        done[b] = 1


def normal_equations(moments, grad_mom, rot, trans, centres, rot0, trans0, mass, mu, inv_n, lam, rho2: float,
                     H, g, stream=None) -> None:  # fmt: skip
    """Write the damped normal equations H (B, 6K, 6K) and g (B, 6K) (module docstring)."""
    B, K = rot.shape[0], rot.shape[1]
    launch(normal_equations_kernel, (B, K, K),
           [moments, grad_mom, rot, trans, centres, rot0, trans0, mass, mu, inv_n, lam, float(rho2)], [H, g],
           device=rot.device, stream=stream)  # fmt: skip


def trial(delta, rot, trans, centres, rot_new, trans_new, affine_new, stream=None) -> None:
    """Write the trial transforms and their affine maps (B, K) vec12d from the solution ``delta`` (B, 6K)."""
    launch(trial_kernel, (rot.shape[0], rot.shape[1]), [delta, rot, trans, centres],
           [rot_new, trans_new, affine_new], device=rot.device, stream=stream)  # fmt: skip


def residual(rest, posed, blended, n_verts, out_residual, out_sq, stream=None) -> None:
    """Write the LBS residual (B, N) vec3d and its squared norms (B, N) from the blended maps (B, N) vec12d."""
    launch(residual_kernel, (rest.shape[0], rest.shape[1]), [rest, posed, blended, n_verts],
           [out_residual, out_sq], device=rest.device, stream=stream)


def accept(sq_sum, inv_n, mu, mass, rot0, trans0, rot_new, trans_new, rho2: float, tol: float,
           rot, trans, energy, mse, lam, accepted, done, ok, stream=None) -> None:  # fmt: skip
    """Keep or reject the trial per mesh, updating the state arrays in place (module docstring)."""
    launch(accept_kernel, (rot.shape[0],),
           [sq_sum, inv_n, mu, mass, rot0, trans0, rot_new, trans_new, float(rho2), float(tol)],
           [rot, trans, energy, mse, lam, accepted, done, ok], device=rot.device, stream=stream)
