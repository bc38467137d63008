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

The normal equations are assembled from the homogeneous weight moments computed once per mesh,
``M_kl = Σ_i w_ik w_il h_i h_iᵀ`` (h_i = [v̄_i; 1]: ``M0 = Σ w w``, ``M1 = Σ w w v̄``, ``M2 = Σ w w v̄ v̄ᵀ``
in one (4 × 4) block; a torch product), and the gradient from ``Σ_i w_ik h_i r_iᵀ``. A step is
the Warp kernels of ``sfpt_kernels.lbs_fit`` (the normal equations in closed form, the trial
transforms, the residual, the accept rule) around two (N × K)·(K × 12) products and a
(6K × 6K) solve: ~12 launches and no host read (``sfpt_warp.ops.lbs_fit.LBSFitSteps``), against
~100 torch operations a step in the plain-torch reference ``sfpt_warp.reference.source_fit``
(same iteration; on a GPU every operation costs host time).

Shapes: rest, posed (B, N, 3) in height-1 units (the network's space), weights (B, N, K) rows on
the simplex, centres (B, K, 3), rotations (B, K, 3, 3) (column-vector convention), translations
(B, K, 3) about the centres (docs/conventions.md); n_verts (B,) for padded batches. Computed in
float64, returned in the input dtype, no autograd (a fit, not a layer).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sfpt_warp.ops.lbs_fit import LBSFitSteps
from sfpt_warp.reference.source_fit import homogeneous_moments, lbs_residual, padded_inputs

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


@torch.no_grad()
def fit_lbs_transforms(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor,
                       rotations: torch.Tensor, translations: torch.Tensor, n_verts: torch.Tensor | None = None,
                       iters: int = 3, mu: float | torch.Tensor = 0.0, rho: float = 0.1, damping: float = 1e-3,
                       tol: float = 1e-6):
    """Refine part transforms so that LBS with ``weights`` reproduces ``posed`` (see the module).

    Args:
        rest, posed: (B, N, 3) the mesh at rest and posed, same vertex order.
        weights: (B, N, K) skinning weights (padded rows ignored).
        centres: (B, K, 3) the part centres the transforms act about.
        rotations, translations: (B, K, 3, 3) / (B, K, 3) the start, e.g. weighted Procrustes.
        n_verts: (B,) valid vertex counts (None = all N).
        iters: Gauss-Newton steps (0 = return the start).
        mu: strength of the prior towards the start (0 = none): a float, or (B,) one per mesh.
        rho: length (height-1 units) that converts rotation angles into distances in the prior.
        damping: initial Levenberg-Marquardt damping, relative to the diagonal.
        tol: stop early once every mesh's last accepted step lowered its objective by less than
            this fraction (one host read per step; 0 = always ``iters`` steps).
    Returns:
        (rotations (B, K, 3, 3), translations (B, K, 3), FitInfo); a step that does not lower a
        mesh's objective is rejected for that mesh (its damping grows), so ``energy_final <=
        energy_init`` per mesh.
    """
    B = rest.shape[0]
    K = weights.shape[-1]
    out_dtype = rotations.dtype
    dt = torch.float64
    x, p, W, h, pm, mask, n = padded_inputs(rest, posed, weights, n_verts)  # zero on padded rows
    C, R, t = centres.to(dt), rotations.to(dt), translations.to(dt)
    if iters <= 0 or K == 0:
        mse = lbs_residual(x, p, W, C, R, t, mask).square().sum((1, 2)) / n
        zero = torch.zeros(B, dtype=torch.long, device=x.device)
        return rotations, translations, FitInfo(mse, mse.clone(), mse.clone(), mse.clone(), zero)
    # one strength per mesh (zeros act as no prior; no host read)
    mu = (mu.to(dtype=dt, device=x.device) if torch.is_tensor(mu) else torch.tensor(float(mu), dtype=dt, device=x.device))
    mu = mu.reshape(-1).expand(B).contiguous()
    counts = None if n_verts is None else n_verts.to(device=x.device, dtype=torch.int32)
    fit = LBSFitSteps(h, x.contiguous(), pm.contiguous(), W.contiguous(), counts, C.contiguous(), R.contiguous(),
                      t.contiguous(), homogeneous_moments(W, x) / n[:, None, None, None, None], W.sum(1) / n[:, None],
                      1.0 / n, mu, float(rho) ** 2, damping)  # fmt: skip
    info = FitInfo(fit.energy.clone(), fit.energy.clone(), fit.mse.clone(), fit.mse.clone(), fit.accepted)
    for _ in range(int(iters)):
        fit.step(tol)
        if tol > 0 and bool(fit.done.all()):
            break
    info.energy_final, info.mse_final = fit.energy, fit.mse
    return fit.rot.to(out_dtype), fit.trans.to(out_dtype), info
