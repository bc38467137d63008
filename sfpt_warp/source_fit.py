"""Fit the K part transforms jointly to a posed mesh through LBS (damped Gauss-Newton).

Weighted Procrustes (``sfpt_warp.ops.weighted_procrustes``) fits each part on its own: the rigid
motion that best maps the rest vertices to the posed ones *with that part's weights as per-vertex
importance*. But the mesh is posed by the *blend* of all parts, ``v'_i = Σ_k w_ik (R_k (v̄_i − C_k)
+ C_k + t_k)``, so with soft weights the per-part answers are not the transforms that best
reproduce the posed mesh. :func:`fit_lbs_transforms` starts from them and minimises, per mesh b,

    E_b = mean_i ‖LBS(R, t)_i − p_i‖²  +  μ · Σ_k m_k (ρ² (3 − tr R_k R0_kᵀ) + ‖t_k − t0_k‖²)

(m_k = Σ_i w_ik / n: the part's share of the vertices; 3 − tr R R0ᵀ = 2 (1 − cos θ) ≈ θ², θ the
angle between R_k and its start; ρ: a length that makes rotation angles comparable with
translations; (R0, t0) the start), with a few Levenberg-Marquardt-damped
Gauss-Newton steps on rotation increments ``R_k ← exp([ω_k]×) R_k`` and translation increments.
The prior (μ > 0) keeps a part whose vertices are explained by its neighbours from being moved to
compensate them (on the validation characters an unregularised fit transferred worse: docs/model.md).

The normal equations are assembled from weight moments computed once per mesh,
``M0_kl = Σ_i w_ik w_il``, ``M1_kl = Σ_i w_ik w_il v̄_i``, ``M2_kl = Σ_i w_ik w_il v̄_i v̄_iᵀ``, and the
gradient from ``Σ_i w_ik v̄_i r_iᵀ``, so a step costs a few (N × K)·(K × 9) products (the LBS
residual, the gradient) plus a (6K × 6K) solve.

Shapes: rest, posed (B, N, 3) in height-1 units (the network's space), weights (B, N, K) rows on
the simplex, centres (B, K, 3), rotations (B, K, 3, 3) (column-vector convention), translations
(B, K, 3) about the centres (docs/conventions.md); n_verts (B,) for padded batches. Computed in
float64, returned in the input dtype, no autograd (a fit, not a layer).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["FitInfo", "fit_lbs_transforms", "lbs_residual"]


@dataclass
class FitInfo:
    """What :func:`fit_lbs_transforms` did, per mesh (B,): objective and data term (mean squared
    vertex error, height-1 units) at the start and at the end, accepted steps."""

    energy_init: torch.Tensor
    energy_final: torch.Tensor
    mse_init: torch.Tensor
    mse_final: torch.Tensor
    accepted: torch.Tensor


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) → (..., 3, 3) with ``_skew(a) @ b = a × b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape, 3)


def _vee(M: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 3): (M_32 − M_23, M_13 − M_31, M_21 − M_12), twice the axial vector of
    M's skew part (``_vee(_skew(a)) = 2a``)."""
    return torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)


def _exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) rotation vectors → (..., 3, 3) rotations (exact at 0, any angle)."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    th = th2.sqrt()
    small = th2 < 1e-12
    a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th.clamp_min(1e-30))
    b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / th2.clamp_min(1e-30))
    S = _skew(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * S + b * (S @ S)


def _blend(W: torch.Tensor, R: torch.Tensor, C: torch.Tensor, t: torch.Tensor):
    """Per-vertex blended affine map of LBS: A_i = Σ_k w_ik R_k (B, N, 3, 3), b_i = Σ_k w_ik (C_k + t_k − R_k C_k)."""
    B, N, K = W.shape
    A = (W @ R.reshape(B, K, 9)).reshape(B, N, 3, 3)
    b = W @ (C + t - (R @ C[..., None])[..., 0])
    return A, b


def lbs_residual(rest, posed, weights, centres, rotations, translations, mask):
    """(B, N, 3) ``LBS(R, t) − posed`` on valid rows, 0 on padding (``mask`` (B, N) float)."""
    A, b = _blend(weights, rotations, centres, translations)
    return ((A @ rest[..., None])[..., 0] + b - posed) * mask[..., None]


def _energy(r, n, R, t, R0, t0, mass, mu, rho2):
    """Objective and data term per mesh (B,); the rotation prior is ρ² (3 − tr R R0ᵀ) ≈ ρ² θ²."""
    data = (r * r).sum((1, 2)) / n
    if mu == 0:
        return data, data
    cos_term = 3.0 - (R * R0).sum((-1, -2))  # 3 − tr(R R0ᵀ) = 2 (1 − cos θ)
    prior = (mass * (rho2 * cos_term + (t - t0).square().sum(-1))).sum(-1)
    return data + mu * prior, data


def _moments(W: torch.Tensor, x: torch.Tensor):
    """M0 (B, K, K), M1 (B, K, K, 3), M2 (B, K, K, 3, 3): Σ_i w_ik w_il · (1, v̄_i, v̄_i v̄_iᵀ).

    One (K·10 × N) @ (N × K) product per mesh (10 = 1 + 3 + the 6 distinct entries of v̄ v̄ᵀ), no
    (N, K, K) intermediate."""
    B, N, K = W.shape
    iu = torch.triu_indices(3, 3, device=x.device)
    f = torch.cat([torch.ones_like(x[..., :1]), x, (x[..., :, None] * x[..., None, :])[..., iu[0], iu[1]]], -1)
    Wf = (W[..., :, None] * f[..., None, :]).reshape(B, N, K * 10)
    M = (Wf.transpose(1, 2) @ W).reshape(B, K, 10, K).permute(0, 1, 3, 2)  # (B, K, K, 10)
    M2 = torch.zeros(B, K, K, 3, 3, dtype=x.dtype, device=x.device)
    M2[..., iu[0], iu[1]] = M[..., 4:]
    M2[..., iu[1], iu[0]] = M[..., 4:]
    return M[..., 0], M[..., 1:4], M2


@torch.no_grad()
def fit_lbs_transforms(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
                       rotations: torch.Tensor, translations: torch.Tensor, n_verts: torch.Tensor | None = None,
                       iters: int = 3, mu: float = 0.0, rho: float = 0.1, damping: float = 1e-3,
                       tol: float = 1e-6):
    """Refine part transforms so that LBS with ``weights`` reproduces ``posed`` (see the module).

    Args:
        rest, posed: (B, N, 3) the mesh at rest and posed, same vertex order.
        weights: (B, N, K) skinning weights (padded rows ignored).
        centres: (B, K, 3) the part centres the transforms act about.
        rotations, translations: (B, K, 3, 3) / (B, K, 3) the start, e.g. weighted Procrustes.
        n_verts: (B,) valid vertex counts (None = all N).
        iters: Gauss-Newton steps (0 = return the start).
        mu: strength of the prior towards the start (0 = none).
        rho: length (height-1 units) that converts rotation angles into distances in the prior.
        damping: initial Levenberg-Marquardt damping, relative to the diagonal.
        tol: stop early once every mesh's last accepted step lowered its objective by less than
            this fraction (one host read per step; 0 = always ``iters`` steps).
    Returns:
        (rotations (B, K, 3, 3), translations (B, K, 3), FitInfo); a step that does not lower a
        mesh's objective is rejected for that mesh (its damping grows), so ``energy_final <=
        energy_init`` per mesh.
    """
    B, N, _ = rest.shape
    K = weights.shape[-1]
    out_dtype = rotations.dtype
    dt = torch.float64
    x, p, W, C = rest.to(dt), posed.to(dt), weights.to(dt), centres.to(dt)
    R, t = rotations.to(dt).clone(), translations.to(dt).clone()
    R0, t0 = R.clone(), t.clone()
    if n_verts is None:
        mask = torch.ones(B, N, dtype=dt, device=x.device)
    else:
        mask = (torch.arange(N, device=x.device)[None] < n_verts.to(x.device)[:, None]).to(dt)
    W = W * mask[..., None]
    n = mask.sum(1).clamp_min(1.0)  # (B,)
    mass = W.sum(1) / n[:, None]  # (B, K)
    rho2 = float(rho) ** 2

    r = lbs_residual(x, p, W, C, R, t, mask)
    energy, mse = _energy(r, n, R, t, R0, t0, mass, mu, rho2)
    info = FitInfo(energy.clone(), energy.clone(), mse.clone(), mse.clone(), torch.zeros(B, dtype=torch.long, device=x.device))
    if iters <= 0 or K == 0:
        return rotations, translations, info

    # Weight moments (once): the normal equations of every step are built from these.
    M0, M1, M2 = _moments(W, x)
    Ck, Cl = C[:, :, None, :], C[:, None, :, :]  # (B, K, 1, 3), (B, 1, K, 3)
    # P_kl = Σ_i w_ik w_il (v̄_i − C_k)(v̄_i − C_l)ᵀ;  Q1_kl = Σ w w (v̄ − C_k);  Q2_kl = Σ w w (v̄ − C_l)
    P = (M2 - M1[..., :, None] * Cl[..., None, :] - Ck[..., :, None] * M1[..., None, :]
         + M0[..., None, None] * Ck[..., :, None] * Cl[..., None, :])
    Q1 = M1 - M0[..., None] * Ck
    Q2 = M1 - M0[..., None] * Cl
    eye3 = torch.eye(3, dtype=dt, device=x.device)
    H_tt = (M0[..., None, None] * eye3) / n[:, None, None, None, None]
    if mu:
        prior_d = mu * torch.cat([rho2 * mass[..., None].expand(B, K, 3), mass[..., None].expand(B, K, 3)], -1)
    lam = torch.full((B,), float(damping), dtype=dt, device=x.device)
    done = torch.zeros(B, dtype=torch.bool, device=x.device)
    for _ in range(int(iters)):
        # Gauss-Newton system per mesh, (6K × 6K), unknowns per part [ω_k (3), τ_k (3)], all / n.
        # Linearised residual: r_i + Σ_k w_ik (ω_k × a_ik + τ_k), a_ik = R_k (v̄_i − C_k).
        S = torch.einsum("bkij,bkljm,blnm->bklin", R, P, R) / n[:, None, None, None, None]  # Σ w w a_k a_lᵀ
        mk = torch.einsum("bkij,bklj->bkli", R, Q1) / n[:, None, None, None]  # Σ w w a_k
        ml = torch.einsum("blij,bklj->bkli", R, Q2) / n[:, None, None, None]  # Σ w w a_l
        trS = S.diagonal(dim1=-2, dim2=-1).sum(-1)
        H_rr = trS[..., None, None] * eye3 - S.transpose(-1, -2)
        H = torch.cat([torch.cat([H_rr, _skew(mk)], -1), torch.cat([-_skew(ml), H_tt], -1)], -2)
        H = H.permute(0, 1, 3, 2, 4).reshape(B, 6 * K, 6 * K)
        # g_k = Σ_i w_ik [a_ik × r_i ; r_i]. With G_k = Σ_i w_ik v̄_i r_iᵀ: Σ_i w_ik (R_k v̄_i) × r_i
        # = (ε_abc (R_k G_k)_bc)_a = −vee(R_k G_k); the centre's part is (R_k C_k) × Σ_i w_ik r_i.
        g_t = W.transpose(1, 2) @ r  # (B, K, 3)
        G = (W.transpose(1, 2) @ (x[..., :, None] * r[..., None, :]).reshape(B, N, 9)).reshape(B, K, 3, 3)
        g_r = -_vee(R @ G) - torch.linalg.cross((R @ C[..., None])[..., 0], g_t, dim=-1)
        g = torch.cat([g_r, g_t], -1) / n[:, None, None]  # (B, K, 6)
        if mu:
            # half-gradient of μ m ρ² (3 − tr R R0ᵀ) w.r.t. a left increment ω: ½ μ m ρ² vee(R R0ᵀ)
            # (= μ m ρ² φ for a small angle φ; the GN Hessian of the term is μ m ρ² I)
            g = g + prior_d * torch.cat([0.5 * _vee(R @ R0.transpose(-1, -2)), t - t0], -1)
            H = H + torch.diag_embed(prior_d.reshape(B, 6 * K))
        diag = H.diagonal(dim1=-2, dim2=-1)
        floor = 1e-12 * diag.mean(-1, keepdim=True).clamp_min(1e-30)  # empty parts: no motion
        A = H + torch.diag_embed(lam[:, None] * diag + floor)
        delta = -torch.linalg.solve(A, g.reshape(B, 6 * K, 1))[..., 0].reshape(B, K, 6)
        R_new = _exp(delta[..., :3]) @ R
        t_new = t + delta[..., 3:]
        r_new = lbs_residual(x, p, W, C, R_new, t_new, mask)
        e_new, mse_new = _energy(r_new, n, R_new, t_new, R0, t0, mass, mu, rho2)
        ok = e_new < energy  # (B,)
        R = torch.where(ok[:, None, None, None], R_new, R)
        t = torch.where(ok[:, None, None], t_new, t)
        r = torch.where(ok[:, None, None], r_new, r)
        gain = torch.where(ok, (energy - e_new) / energy.clamp_min(1e-300), torch.zeros_like(energy))
        energy = torch.where(ok, e_new, energy)
        mse = torch.where(ok, mse_new, mse)
        lam = torch.where(ok, lam / 3.0, lam * 10.0)
        info.accepted += ok.long()
        done = done | (ok & (gain < tol)) | (lam >= 1e4)  # converged, or no step lowers it any more
        if tol > 0 and bool(done.all()):
            break
    info.energy_final, info.mse_final = energy, mse
    return R.to(out_dtype), t.to(out_dtype), info
