"""Plain-torch reference of the joint LBS fit of the part transforms (``sfpt_warp.source_fit``).

The same damped Gauss-Newton iteration, objective and acceptance rule as
:func:`sfpt_warp.source_fit.fit_lbs_transforms` (whose docstring has the objective), written with
torch ops only: the normal equations from the homogeneous weight moments by einsum,
``H_kl = Σ_ab M_klab B_kaᵀ B_lb / n``, ``g_k = Σ_a B_kaᵀ G_ka / n`` with
``B_ka = [−[A_k e_a]× | δ_a3 I]`` (3 × 6), ``A_k = [R_k | −R_k C_k]``. About a hundred torch
operations a step: the oracle of the tests and the baseline of ``benchmarks/bench_source_fit.py``.
The weight moments (:func:`homogeneous_moments`), the padded inputs (:func:`padded_inputs`) and
:func:`lbs_residual` are shared with the Warp version. Returns ``(rotations, translations, info)`` with ``info`` a dict of the same
fields as ``sfpt_warp.source_fit.FitInfo``.
"""

from __future__ import annotations

import functools
import math

import torch

__all__ = ["fit_lbs_transforms", "homogeneous_moments", "lbs_residual", "moments", "padded_inputs"]


@functools.lru_cache(maxsize=16)
def _minus_levi_civita(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(3, 3, 3) −ε_abc (ε_012 = 1), made once per dtype and device: ``_skew`` and ``_vee`` are
    single products with it (exact: every term is 0 or ±1 times an entry)."""
    with torch.inference_mode(False):  # ordinary tensors even when first asked for in inference mode
        e = torch.zeros(3, 3, 3, dtype=dtype)
        e[0, 2, 1] = e[2, 1, 0] = e[1, 0, 2] = 1.0
        e[0, 1, 2] = e[1, 2, 0] = e[2, 0, 1] = -1.0
        return e.to(device)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) → (..., 3, 3) with ``_skew(a) @ b = a × b`` (entries −ε_ijm a_m)."""
    return torch.einsum("ijm,...m->...ij", _minus_levi_civita(v.dtype, v.device), v)


def _vee(M: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) → (..., 3): (M_32 − M_23, M_13 − M_31, M_21 − M_12), twice the axial vector of
    M's skew part (``_vee(_skew(a)) = 2a``; entries −ε_abc M_bc)."""
    return torch.einsum("abc,...bc->...a", _minus_levi_civita(M.dtype, M.device), M)


def _exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) rotation vectors → (..., 3, 3) rotations (exact at 0, any angle):
    ``I + sinc(θ) S + ½ sinc²(θ/2) S²`` (S = [w]×, sinc(x) = sin x / x; ½ sinc²(θ/2) = (1 − cos θ)/θ²)."""
    th = torch.linalg.vector_norm(w, dim=-1, keepdim=True)[..., None]
    a = torch.sinc(th / math.pi)
    b = 0.5 * torch.sinc(th / (2.0 * math.pi)).square()
    S = _skew(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * S + b * (S @ S)


def _affine(R: torch.Tensor, C: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Per-part affine map of LBS as (B, K, 3, 4) ``[R_k | C_k + t_k − R_k C_k]`` (acts on [v̄; 1])."""
    return torch.cat([R, (C + t - (R @ C[..., None])[..., 0])[..., None]], -1)


def lbs_residual(rest, posed, weights, centres, rotations, translations, mask):
    """(B, N, 3) ``LBS(R, t) − posed`` on valid rows, 0 on padding (``mask`` (B, N) float)."""
    h = torch.cat([rest, torch.ones_like(rest[..., :1])], -1)
    return _residual_h(h * mask[..., None], posed * mask[..., None], weights, _affine(rotations, centres, translations))


def _residual_h(h: torch.Tensor, posed: torch.Tensor, W: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """``Σ_k w_ik T_k h_i − p_i`` (B, N, 3) from homogeneous rest points h (B, N, 4) (zero rows on
    padding, with ``posed`` zero there too: the residual is then 0 there) and T (B, K, 3, 4)."""
    return torch.einsum("bnk,bkij,bnj->bni", W, T, h) - posed


def _energy(r, n, R, t, R0, t0, mass, mu, rho2):
    """Objective and data term per mesh (B,); the rotation prior is ρ² (3 − tr R R0ᵀ) ≈ ρ² θ²;
    ``mu``: a float, or (B,) per mesh, or None (no prior)."""
    data = r.square().sum((1, 2)) / n
    if mu is None:
        return data, data
    cos_term = 3.0 - (R * R0).sum((-1, -2))  # 3 − tr(R R0ᵀ) = 2 (1 − cos θ)
    prior = (mass * (rho2 * cos_term + (t - t0).square().sum(-1))).sum(-1)
    return data + mu * prior, data


def moments(W: torch.Tensor, x: torch.Tensor):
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


def homogeneous_moments(W: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B, K, K, 4, 4) ``Σ_i w_ik w_il h_i h_iᵀ`` with h_i = [v̄_i; 1] (from :func:`moments`)."""
    M0, M1, M2 = moments(W, x)
    top = torch.cat([M2, M1[..., :, None]], -1)  # (B, K, K, 3, 4)
    bottom = torch.cat([M1, M0[..., None]], -1)[..., None, :]  # (B, K, K, 1, 4)
    return torch.cat([top, bottom], -2)


def padded_inputs(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, n_verts: torch.Tensor | None):
    """The fit's float64 inputs with padded rows zeroed: x, p (B, N, 3), W (B, N, K), h (B, N, 4)
    the homogeneous rest points [v̄_i; 1], pm (B, N, 3) the posed points, mask (B, N) and the
    valid counts n (B,) (at least 1). With h, pm and W zero on padding, the moments, the
    gradient and every residual ignore padded rows without a mask."""
    B, N, _ = rest.shape
    dt = torch.float64
    x, p, W = rest.to(dt), posed.to(dt), weights.to(dt)
    if n_verts is None:
        mask = torch.ones(B, N, dtype=dt, device=x.device)
        h, pm = torch.cat([x, mask[..., None]], -1), p
    else:
        mask = (torch.arange(N, device=x.device)[None] < n_verts.to(x.device)[:, None]).to(dt)
        W = W * mask[..., None]
        h, pm = torch.cat([x, mask[..., None]], -1) * mask[..., None], p * mask[..., None]
    return x, p, W, h, pm, mask, mask.sum(1).clamp_min(1.0)


@torch.no_grad()
def fit_lbs_transforms(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
                       rotations: torch.Tensor, translations: torch.Tensor, n_verts: torch.Tensor | None = None,
                       iters: int = 3, mu: float | torch.Tensor = 0.0, rho: float = 0.1, damping: float = 1e-3,
                       tol: float = 1e-6):
    """The torch reference of :func:`sfpt_warp.source_fit.fit_lbs_transforms`: the same arguments,
    iteration and result, with the info as a dict of the same fields (``energy_init``,
    ``energy_final``, ``mse_init``, ``mse_final``, ``accepted``).
    """
    B, N, _ = rest.shape
    K = weights.shape[-1]
    out_dtype = rotations.dtype
    dt = torch.float64
    x, p, W, h, pm, mask, n = padded_inputs(rest, posed, weights, n_verts)
    C = centres.to(dt)
    R, t = rotations.to(dt).clone(), translations.to(dt).clone()
    R0, t0 = R.clone(), t.clone()
    mass = W.sum(1) / n[:, None]  # (B, K)
    rho2 = float(rho) ** 2
    if torch.is_tensor(mu):  # one strength per mesh (zeros act as no prior; no host read)
        mu = mu.to(dtype=dt, device=x.device).reshape(B)
    else:
        mu = float(mu) or None

    r = _residual_h(h, pm, W, _affine(R, C, t))
    energy, mse = _energy(r, n, R, t, R0, t0, mass, mu, rho2)
    info = {"energy_init": energy.clone(), "energy_final": energy.clone(), "mse_init": mse.clone(),
            "mse_final": mse.clone(), "accepted": torch.zeros(B, dtype=torch.long, device=x.device)}
    if iters <= 0 or K == 0:
        return rotations, translations, info

    # The linearised residual is r_i + Σ_k w_ik J_ik [ω_k; τ_k] with J_ik = [−[a_ik]× | I],
    # a_ik = R_k (v̄_i − C_k) = A_k h_i, A_k = [R_k | −R_k C_k] (3 × 4). J is linear in h:
    # J_ik = Σ_a h_ia B_ka, B_ka = [−[A_k e_a]× | δ_a3 I] (3 × 6), so the normal equations are
    #   H_kl = Σ_ab M_klab B_kaᵀ B_lb / n,  g_k = Σ_a B_kaᵀ G_ka / n,
    # with the homogeneous weight moments M_kl = Σ_i w_ik w_il h_i h_iᵀ (once per mesh) and
    # G_ka = Σ_i w_ik h_ia r_i (one (K × N) @ (N × 12) product per step).
    Mn = homogeneous_moments(W, x) / n[:, None, None, None, None]  # (B, K, K, 4, 4)
    levi = -_minus_levi_civita(dt, x.device)  # ε
    trans_part = torch.zeros(4, 3, 3, dtype=dt, device=x.device)
    trans_part[3] = torch.eye(3, dtype=dt, device=x.device)  # δ_a3 I
    trans_part = trans_part.expand(B, K, 4, 3, 3)
    Wt = W.transpose(1, 2)  # (B, K, N)
    n3 = n.view(B, 1, 1)
    if mu is not None:
        mu_k = mu.view(B, 1, 1) if torch.is_tensor(mu) else mu
        prior_d = mu_k * torch.cat([rho2 * mass[..., None].expand(B, K, 3), mass[..., None].expand(B, K, 3)], -1)
        H_prior = torch.diag_embed(prior_d.reshape(B, 6 * K))
        R0t = R0.transpose(-1, -2)
    lam = torch.full((B,), float(damping), dtype=dt, device=x.device)
    done = torch.zeros(B, dtype=torch.bool, device=x.device)
    for _ in range(int(iters)):
        RC = (R @ C[..., None])[..., 0]  # (B, K, 3)
        A = torch.cat([R, -RC[..., None]], -1)  # (B, K, 3, 4)
        # −[A e_a]×_ij = ε_ijm A_ma (the rotation columns of B_ka), then the translation columns
        Bm = torch.cat([torch.einsum("ijm,bkma->bkaij", levi, A), trans_part], -1)  # (B, K, 4, 3, 6)
        H = torch.einsum("bklac,bkaij,blcim->bkjlm", Mn, Bm, Bm).reshape(B, 6 * K, 6 * K)
        G = (Wt @ (h[..., :, None] * r[..., None, :]).reshape(B, N, 12)).reshape(B, K, 4, 3)
        g = torch.einsum("bkaij,bkai->bkj", Bm, G) / n3  # (B, K, 6)
        if mu is not None:
            # half-gradient of μ m ρ² (3 − tr R R0ᵀ) w.r.t. a left increment ω: ½ μ m ρ² vee(R R0ᵀ)
            # (= μ m ρ² φ for a small angle φ; the GN Hessian of the term is μ m ρ² I)
            g = g + prior_d * torch.cat([0.5 * _vee(R @ R0t), t - t0], -1)
            H = H + H_prior
        diag = H.diagonal(dim1=-2, dim2=-1)
        floor = 1e-12 * diag.mean(-1, keepdim=True).clamp_min(1e-30)  # empty parts: no motion
        # solve_ex: no host read of the factorisation's status (a singular system gives a non-finite
        # step, whose energy is not lower: rejected below)
        sol = torch.linalg.solve_ex(H + torch.diag_embed(lam[:, None] * diag + floor), g.reshape(B, 6 * K, 1))[0]
        delta = sol.reshape(B, K, 6)
        R_new = _exp(-delta[..., :3]) @ R
        t_new = t - delta[..., 3:]
        r_new = _residual_h(h, pm, W, _affine(R_new, C, t_new))
        e_new, mse_new = _energy(r_new, n, R_new, t_new, R0, t0, mass, mu, rho2)
        ok = e_new < energy  # (B,)
        ok3 = ok.view(B, 1, 1)
        R = torch.where(ok3[..., None], R_new, R)
        t = torch.where(ok3, t_new, t)
        r = torch.where(ok3, r_new, r)
        gain = torch.where(ok, (energy - e_new) / energy.clamp_min(1e-300), torch.zeros_like(energy))
        energy = torch.where(ok, e_new, energy)
        mse = torch.where(ok, mse_new, mse)
        lam = torch.where(ok, lam / 3.0, lam * 10.0)
        info["accepted"] += ok.long()
        done = done | (ok & (gain < tol)) | (lam >= 1e4)  # converged, or no step lowers it any more
        if tol > 0 and bool(done.all()):
            break
    info["energy_final"], info["mse_final"] = energy, mse
    return R.to(out_dtype), t.to(out_dtype), info
