"""Torch-facing state of the joint LBS fit's Gauss-Newton steps on the Warp kernels of
``sfpt_kernels.lbs_fit`` (float64, no autograd; used by ``sfpt_warp.source_fit``)."""

from __future__ import annotations

import torch

from sfpt_kernels import lbs_fit as K

from ._bridge import counts_view, to_view, warp_stream


class LBSFitSteps:
    """The fit's state (the current transforms, objective, damping, flags per mesh) and one damped
    Gauss-Newton step (:meth:`step`): a torch product for the gradient moments, the normal
    equations kernel, a torch solve, the trial, residual and accept kernels, one torch sum and one
    select; about ten launches and no host read. Warp views of the state are made once.

    Args (float64, one device; B meshes, N vertices, K parts):
        h: (B, N, 4) homogeneous rest points [v̄; 1], zero on padded rows.
        rest, posed: (B, N, 3); weights: (B, N, K) zero on padded rows; n_verts: (B,) int32 or None.
        centres: (B, K, 3); rotations, translations: (B, K, 3, 3), (B, K, 3) the start (copied).
        moments: (B, K, K, 4, 4) Σ_i w_ik w_il h_i h_iᵀ / n_b; mass: (B, K) Σ_i w_ik / n_b;
        inv_n: (B,) 1 / n_b; mu: (B,) prior strength (0 = none); rho2: ρ²; damping: initial λ.
    Attributes after each step: ``rot``, ``trans``, ``energy``, ``mse``, ``accepted`` (B,) int64,
    ``done`` (B,) int32 (converged or stuck), ``ok`` (B,) int32 (the last trial was kept).
    """

    def __init__(self, h, rest, posed, weights, n_verts, centres, rotations, translations, moments, mass, inv_n,
                 mu, rho2: float, damping: float):  # fmt: skip
        B, N, _ = rest.shape
        n_parts = weights.shape[-1]
        like = {"dtype": torch.float64, "device": rest.device}
        self.h, self.weights, self.inv_n, self.rho2 = h, weights, inv_n, float(rho2)
        self.stream = warp_stream(rest.device)
        self.rot, self.trans = rotations.clone(), translations.clone()
        self.rot_new, self.trans_new = torch.empty_like(self.rot), torch.empty_like(self.trans)
        self.affine_new = torch.empty(B, n_parts, 12, **like)
        self.residual = torch.empty(B, N, 3, **like)
        self.residual_new = torch.empty(B, N, 3, **like)
        self.sq = torch.empty(B, N, **like)
        self.H = torch.empty(B, 6 * n_parts, 6 * n_parts, **like)
        self.g = torch.empty(B, 6 * n_parts, **like)
        self.lam = torch.full((B,), float(damping), **like)
        self.accepted = torch.zeros(B, dtype=torch.int64, device=rest.device)
        self.done = torch.zeros(B, dtype=torch.int32, device=rest.device)
        self.ok = torch.zeros(B, dtype=torch.int32, device=rest.device)
        v = {name: to_view(t, kind) for name, t, kind in (
            ("rest", rest, "vec3"), ("posed", posed, "vec3"), ("weights", weights, "scalar"),
            ("centres", centres, "vec3"), ("rot", self.rot, "mat33"), ("trans", self.trans, "vec3"),
            ("rot0", rotations.contiguous(), "mat33"), ("trans0", translations.contiguous(), "vec3"),
            ("rot_new", self.rot_new, "mat33"), ("trans_new", self.trans_new, "vec3"),
            ("affine_new", self.affine_new, "vec12"),
            ("residual_new", self.residual_new, "vec3"), ("sq", self.sq, "scalar"),
            ("moments", moments.contiguous(), "mat44"), ("mass", mass.contiguous(), "scalar"),
            ("mu", mu.contiguous(), "scalar"), ("inv_n", inv_n.contiguous(), "scalar"),
            ("lam", self.lam, "scalar"), ("H", self.H, "scalar"), ("g", self.g, "scalar"),
            ("accepted", self.accepted, "scalar"), ("done", self.done, "scalar"), ("ok", self.ok, "scalar"),
        )}  # fmt: skip
        v["n_verts"] = counts_view(n_verts, rest.device)
        self._v = v
        # the start: its residual and objective (the prior is 0 there); a zero step is exact
        self._trial(torch.zeros(B, 6 * n_parts, **like))
        self.residual.copy_(self.residual_new)
        self.mse = self.sq.sum(1) * inv_n
        self.energy = self.mse.clone()
        v["energy"], v["mse"] = to_view(self.energy), to_view(self.mse)

    def _trial(self, delta: torch.Tensor) -> None:
        """Trial transforms from the step ``delta`` (B, 6K), their residual and its squared norms."""
        v = self._v
        K.trial(to_view(delta), v["rot"], v["trans"], v["centres"], v["rot_new"], v["trans_new"], v["affine_new"],
                stream=self.stream)  # fmt: skip
        blended = self.weights @ self.affine_new  # (B, N, 12): Σ_k w_ik [R_k | o_k]
        K.residual(v["rest"], v["posed"], to_view(blended, "vec12"), v["n_verts"], v["residual_new"], v["sq"],
                   stream=self.stream)  # fmt: skip

    def step(self, tol: float) -> None:
        """One damped Gauss-Newton step for every mesh (a mesh marked done keeps stepping; its
        steps change it by less than ``tol`` of its objective)."""
        v = self._v
        B, N, _ = self.h.shape
        n_parts = self.weights.shape[-1]
        # G_ka = Σ_i w_ik h_ia r_i: one (K × N) @ (N × 12) product per mesh
        grad_mom = (self.weights.transpose(1, 2) @ (self.h[..., :, None] * self.residual[..., None, :]).reshape(B, N, 12))
        grad_mom = grad_mom.reshape(B, n_parts, 4, 3)
        K.normal_equations(v["moments"], to_view(grad_mom), v["rot"], v["trans"], v["centres"], v["rot0"],
                           v["trans0"], v["mass"], v["mu"], v["inv_n"], v["lam"], self.rho2, v["H"], v["g"],
                           stream=self.stream)  # fmt: skip
        # solve_ex: no host read of the factorisation's status (a singular system gives a
        # non-finite step, whose objective is not lower: rejected by the accept kernel)
        delta = torch.linalg.solve_ex(self.H, self.g[..., None])[0][..., 0].contiguous()
        self._trial(delta)
        sq_sum = self.sq.sum(1)
        K.accept(to_view(sq_sum), v["inv_n"], v["mu"], v["mass"], v["rot0"], v["trans0"], v["rot_new"], v["trans_new"],
                 self.rho2, float(tol), v["rot"], v["trans"], v["energy"], v["mse"], v["lam"], v["accepted"],
                 v["done"], v["ok"], stream=self.stream)  # fmt: skip
        self.residual = torch.where(self.ok.view(B, 1, 1).bool(), self.residual_new, self.residual)
