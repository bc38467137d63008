"""Test-time refinement of SFPT's part transforms (the authors' inference smoothing, extended).

Given a target at rest, its skinning weights and part centres, and the network's K part transforms
``T_init`` (unit quaternions xyzw + translations, about the part centres: docs/conventions.md), a
few hundred Adam steps minimise, per target b (all terms in units of the normalised height):

    L_b = w_prior  · mean_i ‖LBS(T)_i − LBS(T_init)_i‖₁            closeness to the prediction
        + w_edge   · mean_e | ‖x_i − x_j‖ − ‖x̄_i − x̄_j‖ |           edge lengths vs the target rest
        + w_pseudo · mean_i ‖LBS(T)_i − LBS(T^s)_i‖₁                 the source's part transforms
                                                                      applied to the target's parts

(the pseudo term only when ``source`` is given). The hot path is the Warp-backed torch ops
``sfpt_warp.ops.lbs`` and ``sfpt_warp.ops.edge_length_loss``; everything runs on the inputs' device.

Parameterisation (safe everywhere, exact at the start): per part a rotation delta ``d`` (3,) and a
translation delta ``u`` (3,), with

    q_k = normalise([d_k / 2, 1]) ⊗ q_init_k,     t_k = t_init_k + TRANS_SCALE · u_k

``normalise([d/2, 1])`` is the unit quaternion of a rotation by 2·atan(|d|/2) about d (= |d| to
first order, smooth, no singularity, never degenerate); at d = 0 it is the identity, so
``T = T_init`` exactly when the optimum is the start (no drift). Optionally the weights get a
per-vertex logit offset: ``w = softmax(log(w_init + 1e-6) + o)`` (centres stay fixed).

Early stopping per target: a target stops once its loss has not improved on its best by more than
``tol`` (relative) for ``patience`` consecutive steps; each target returns its best transforms.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn.functional as F

from sfpt_warp.errors import InputError
from sfpt_warp.model import quat_mul
from sfpt_warp.ops import edge_length_loss, lbs

__all__ = ["TRANS_SCALE", "RefineInfo", "quat_mul", "delta_quat", "refine_transforms", "refine_loss_terms"]

TRANS_SCALE = 0.1
"""Translation parameters are in units of 0.1 × height, so one ``lr`` suits rotations and translations."""

_W_EPS = 1e-6


@dataclass
class RefineInfo:
    """What :func:`refine_transforms` reports (B targets).

    Attributes:
        steps: (B,) int64 Adam steps run per target (early stopping may end a target sooner).
        converged: (B,) bool, True where the target stopped early (convergence), else it ran ``steps``.
        loss_init, loss_final: (B,) loss at T_init and at the returned (best) transforms.
        terms_init, terms_final: {"prior", "edge", "pseudo"} → (B,) unweighted terms at start / end.
        history: per step, the summed loss of the still-active targets (floats).
        time_s: wall time of the whole call (seconds, device-synchronised).
        ms_per_target: time_s · 1000 / B.
        weights: (B, N, K) refined weights when ``optimise_weights``, else None.
    """

    steps: torch.Tensor
    converged: torch.Tensor
    loss_init: torch.Tensor
    loss_final: torch.Tensor
    terms_init: dict
    terms_final: dict
    history: list = field(default_factory=list)
    time_s: float = 0.0
    ms_per_target: float = 0.0
    weights: torch.Tensor | None = None

    def __getitem__(self, key: str):
        """Dict-style access (``info["steps"]``)."""
        return getattr(self, key)


# ----------------------------------------------------------------------------------------------
# Rotation helpers (xyzw)


def delta_quat(d: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) xyzw = normalise([d/2, 1]) of rotation parameters d (..., 3).

    A rotation by 2·atan(|d|/2) (≈ |d| radians for small d) about the axis d; identity at d = 0.
    Smooth for every d (no axis-angle singularity at 0).
    """
    return F.normalize(torch.cat([0.5 * d, torch.ones_like(d[..., :1])], -1), dim=-1)


# ----------------------------------------------------------------------------------------------
# Input checks


def _shape_error(name: str, want: str, t) -> InputError:
    got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
    return InputError(f"refine_transforms: {name} must have shape {want}, got {got}")


def _check(name: str, t, shape: tuple, want: str) -> None:
    if not isinstance(t, torch.Tensor) or t.dim() != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, t.shape)):  # fmt: skip
        raise _shape_error(name, want, t)


def _counts(n, B: int, full: int, name: str, device) -> torch.Tensor:
    if n is None:
        return torch.full((B,), full, dtype=torch.int32, device=device)
    n = torch.as_tensor(n, device=device)
    if n.shape != (B,) or n.dtype.is_floating_point:
        raise InputError(f"refine_transforms: {name} must be an integer tensor of shape ({B},), got "
                         f"{tuple(n.shape)} {n.dtype}")  # fmt: skip
    if bool(((n < 0) | (n > full)).any()):
        raise InputError(f"refine_transforms: {name} must lie in [0, {full}], got {n.tolist()}")
    return n.to(torch.int32)


def _check_inputs(rest, weights, centres, quats, translations, edges, source):
    _check("rest", rest, (None, None, 3), "(B, N, 3)")
    B, N, _ = rest.shape
    if rest.dtype not in (torch.float32, torch.float64):
        raise InputError(f"refine_transforms: rest must be float32 or float64, got {rest.dtype}")
    if isinstance(weights, torch.Tensor) and weights.dim() == 2:
        weights = weights.unsqueeze(0).expand(B, -1, -1)
    _check("weights", weights, (B, N, None), f"(B={B}, N={N}, K) or (N, K)")
    K = weights.shape[2]
    _check("centres", centres, (B, K, 3), f"(B={B}, K={K}, 3)")
    _check("quats", quats, (B, K, 4), f"(B={B}, K={K}, 4) xyzw")
    _check("translations", translations, (B, K, 3), f"(B={B}, K={K}, 3)")
    if isinstance(edges, torch.Tensor) and edges.dim() == 2:
        edges = edges.unsqueeze(0).expand(B, -1, -1)
    _check("edges", edges, (B, None, 2), f"(B={B}, E, 2) or (E, 2)")
    if edges.dtype not in (torch.int32, torch.int64):
        raise InputError(f"refine_transforms: edges must be int32 or int64, got {edges.dtype}")
    floats = {"weights": weights, "centres": centres, "quats": quats, "translations": translations}
    for name, t in floats.items():
        if t.dtype != rest.dtype or t.device != rest.device:
            raise InputError(f"refine_transforms: {name} is {t.dtype} on {t.device} but rest is "
                             f"{rest.dtype} on {rest.device}; pass one dtype and device")  # fmt: skip
    for name, t in {"rest": rest, **floats}.items():
        if not bool(torch.isfinite(t).all()):
            raise InputError(f"refine_transforms: {name} holds NaN or inf values")
    if source is not None:
        if not isinstance(source, (tuple, list)) or len(source) != 2:
            raise InputError("refine_transforms: source must be a (rotations, translations) pair")
        s_rot, s_trans = source
        if isinstance(s_rot, torch.Tensor) and s_rot.dim() == 4:
            _check("source rotations", s_rot, (B, K, 3, 3), f"(B={B}, K={K}, 3, 3) or (B, K, 4)")
        else:
            _check("source rotations", s_rot, (B, K, 4), f"(B={B}, K={K}, 4) xyzw or (B, K, 3, 3)")
        _check("source translations", s_trans, (B, K, 3), f"(B={B}, K={K}, 3)")
        source = (s_rot.to(rest), s_trans.to(rest))
    return weights, edges.to(rest.device).contiguous(), source


# ----------------------------------------------------------------------------------------------
# Loss


def _mesh_mean(values: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """(B, M) → (B,): sum of rows < n[b] divided by max(n[b], 1) (padded rows are already zero)."""
    return values.sum(1) / n.clamp(min=1).to(values.dtype)


def refine_loss_terms(posed: torch.Tensor, rest: torch.Tensor, anchor: torch.Tensor, pseudo: torch.Tensor | None,
                      edges: torch.Tensor, n_verts: torch.Tensor, n_edges: torch.Tensor) -> dict:  # fmt: skip
    """Unweighted per-target terms (each (B,), height units) of the refinement loss.

    posed, rest, anchor (= LBS(T_init)), pseudo (= LBS(T^s) or None): (B, N, 3) with padded rows
    zero; edges (B, E, 2); n_verts, n_edges (B,) int32. Returns {"prior", "edge", "pseudo"}.
    """
    prior = _mesh_mean((posed - anchor).abs().sum(-1), n_verts)
    edge = _mesh_mean(edge_length_loss(posed, rest, edges, n_edges=n_edges, reduction="none"), n_edges)
    out = {"prior": prior, "edge": edge, "pseudo": torch.zeros_like(prior)}
    if pseudo is not None:
        out["pseudo"] = _mesh_mean((posed - pseudo).abs().sum(-1), n_verts)
    return out


def _total(terms: dict, w_prior: float, w_edge: float, w_pseudo: float) -> torch.Tensor:
    return w_prior * terms["prior"] + w_edge * terms["edge"] + w_pseudo * terms["pseudo"]


def _rows(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) bool mask broadcastable against a (B, ...) tensor."""
    return mask.reshape(-1, *([1] * (like.dim() - 1)))


_CHECK_EVERY = 10  # steps between the early-stop loop's reads of the device


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


_WARMUP = 3  # eager steps before a CUDA graph is captured (lazy state: gradients, kernel modules)


def _use_graph(graph: bool | None, device: torch.device, steps: int) -> bool:
    """Whether the steps run as a CUDA graph: ``graph`` if given (True needs CUDA), else on CUDA
    when there are steps left after the warm-up, unless ``SFPT_REFINE_GRAPH=0`` (the default since
    session 12: on an H100 the graph differs from the eager loop no more than the eager loop
    differs from itself run to run, docs/refine.md)."""
    if graph is None:
        return device.type == "cuda" and steps > _WARMUP + 1 and os.environ.get("SFPT_REFINE_GRAPH", "1") != "0"
    if graph and device.type != "cuda":
        raise InputError(f"refine_transforms: graph=True needs CUDA tensors, got {device}")
    return bool(graph)


_SIDE_STREAMS: dict = {}


def _side_stream(device: torch.device) -> torch.cuda.Stream:
    """One side stream per CUDA device for the warm-up steps (torch's recipe before a capture)."""
    key = torch.device(device).index or 0
    if key not in _SIDE_STREAMS:
        _SIDE_STREAMS[key] = torch.cuda.Stream(device)
    return _SIDE_STREAMS[key]


class _GraphedStep:
    """Call ``step`` (a closure that updates its tensors in place and reads nothing back): the first
    :data:`_WARMUP` calls eagerly on a side stream, then once captured in a CUDA graph, replayed
    from then on (one launch instead of ~60 kernels and their Python). Where the capture fails
    (a new op that syncs), it warns once and goes on eagerly: same results, eager speed."""

    def __init__(self, step: Callable[[], None], device: torch.device):
        self.step, self.device, self.calls = step, device, 0
        self.graph: torch.cuda.CUDAGraph | None = None
        self.eager = False

    def __call__(self) -> None:
        if self.graph is not None:
            self.graph.replay()
        elif self.eager:
            self.step()
        elif self.calls < _WARMUP:
            side, main = _side_stream(self.device), torch.cuda.current_stream(self.device)
            side.wait_stream(main)
            with torch.cuda.stream(side):
                self.step()
            main.wait_stream(side)
            self.calls += 1
        else:
            graph = torch.cuda.CUDAGraph()
            try:
                with torch.cuda.graph(graph):
                    self.step()
            except Exception as e:  # noqa: BLE001 - any capture failure: fall back, do not fail the user
                warnings.warn(f"refine_transforms: CUDA graph capture failed ({type(e).__name__}: {e}); "
                              "running the steps eagerly", RuntimeWarning, stacklevel=3)
                self.eager = True
                self.step()
                return
            self.graph = graph
            graph.replay()


# ----------------------------------------------------------------------------------------------
# The optimiser


class _Adam:
    """Adam (Kingma & Ba; torch.optim.Adam's update, no weight decay) whose every scalar lives in a
    tensor of the parameters' dtype on their device, so that a step is the same arithmetic eagerly
    and replayed from a CUDA graph. (torch's ``capturable`` Adam, needed inside a graph, keeps its
    step count in float32 on the device, the eager one on the host, so the two paths' bias
    corrections differ by float32 rounding: a likely cause of the mismatch in docs/refine.md.)"""

    def __init__(self, params: list[torch.Tensor], lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, (self.b1, self.b2), self.eps = params, float(lr), betas, float(eps)
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = torch.zeros((), dtype=params[0].dtype, device=params[0].device)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """p ← p − lr / (1 − β1ᵗ) · m / (√v / √(1 − β2ᵗ) + ε), m and v the moving moments."""
        self.t.add_(1.0)
        c1 = 1.0 - torch.pow(self.b1, self.t)
        c2 = 1.0 - torch.pow(self.b2, self.t)
        for p, m, v in zip(self.params, self.m, self.v):
            g = p.grad
            m.mul_(self.b1).add_(g, alpha=1.0 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
            p.sub_(self.lr * m / c1 / (v.sqrt() / c2.sqrt() + self.eps))


def refine_transforms(
    rest: torch.Tensor,
    weights: torch.Tensor,
    centres: torch.Tensor,
    quats: torch.Tensor,
    translations: torch.Tensor,
    edges: torch.Tensor,
    n_verts: torch.Tensor | None = None,
    n_edges: torch.Tensor | None = None,
    source: tuple[torch.Tensor, torch.Tensor] | None = None,
    steps: int = 300,
    lr: float = 3e-2,
    w_edge: float = 10.0,
    w_prior: float = 1.0,
    w_pseudo: float = 0.3,
    tol: float = 1e-4,
    patience: int = 20,
    optimise_weights: bool = False,
    graph: bool | None = None,
) -> tuple[torch.Tensor, torch.Tensor, RefineInfo]:
    """Polish the K part transforms of B targets by Adam on prior + edge (+ pseudo) terms.

    Args:
        rest: (B, N, 3) target rest vertices (network space, height 1), padded rows ignored.
        weights: (B, N, K) or (N, K) skinning weights (rows on the simplex).
        centres: (B, K, 3) part centres ``C_k`` the transforms act about.
        quats: (B, K, 4) initial rotations, quaternions xyzw (normalised here).
        translations: (B, K, 3) initial translations ``t_k``.
        edges: (B, E, 2) or (E, 2) int32/int64 unique undirected edges of the target.
        n_verts, n_edges: (B,) integer valid counts, or None (all valid).
        source: optional ``(rotations (B, K, 3, 3) or (B, K, 4) xyzw, translations (B, K, 3))``,
            the source part transforms ``T^s``; enables the pseudo ground truth term.
        steps: maximum Adam steps (0 = evaluate only); lr: Adam learning rate.
        w_edge, w_prior, w_pseudo: term weights (see the module docstring).
        tol, patience: early stop of a target once its best loss has not improved by more than
            ``tol`` (relative) for ``patience`` steps (``tol=0`` or ``patience=0``: never stop early).
        optimise_weights: also optimise a per-vertex logit offset of the weights.
        graph: run the steps as one captured CUDA graph after 3 eager warm-up steps (the same
            arithmetic at a fraction of the launch cost; it matches the eager loop as closely as
            the eager loop matches itself run to run: docs/refine.md); None (default) = on CUDA
            unless the environment sets ``SFPT_REFINE_GRAPH=0``; True needs CUDA tensors.

    Returns:
        quats (B, K, 4) xyzw unit, translations (B, K, 3) (detached, same dtype/device as the
        inputs; each target's best iterate) and a :class:`RefineInfo`.
    Raises:
        InputError: bad shapes, dtypes, devices, counts, non-finite values or settings.
    """
    weights, edges, source = _check_inputs(rest, weights, centres, quats, translations, edges, source)
    if not isinstance(steps, int) or steps < 0 or not lr > 0 or tol < 0 or patience < 0:
        raise InputError(f"refine_transforms: need an integer steps >= 0, lr > 0, tol >= 0 and patience >= 0; "
                         f"got steps={steps!r}, lr={lr}, tol={tol}, patience={patience}")  # fmt: skip
    device, dtype = rest.device, rest.dtype
    B, N, K = weights.shape
    n_verts = _counts(n_verts, B, N, "n_verts", device)
    n_edges = _counts(n_edges, B, edges.shape[1], "n_edges", device)
    _sync(device)
    t_start = time.perf_counter()

    with torch.no_grad():
        rest, centres, weights = rest.contiguous(), centres.contiguous(), weights.contiguous()
        q0 = F.normalize(quats, dim=-1).contiguous()
        t0 = translations.contiguous()
        anchor = lbs(rest, weights, centres, q0, t0, n_verts=n_verts)
        pseudo = None if source is None else lbs(rest, weights, centres, source[0], source[1], n_verts=n_verts)
        log_w0 = torch.log(weights + _W_EPS)

    d = torch.zeros(B, K, 3, device=device, dtype=dtype, requires_grad=True)
    u = torch.zeros(B, K, 3, device=device, dtype=dtype, requires_grad=True)
    o = torch.zeros(B, N, K, device=device, dtype=dtype, requires_grad=True) if optimise_weights else None
    params = [d, u] + ([o] if o is not None else [])
    use_graph = _use_graph(graph, device, steps)
    opt = _Adam(params, lr)

    def evaluate(with_grad: bool):
        with torch.set_grad_enabled(with_grad):
            q = quat_mul(delta_quat(d), q0)
            t = t0 + TRANS_SCALE * u
            w = weights if o is None else torch.softmax(log_w0 + o, dim=-1)
            posed = lbs(rest, w, centres, q, t, n_verts=n_verts)
            terms = refine_loss_terms(posed, rest, anchor, pseudo, edges, n_verts, n_edges)
            return q, t, w, terms

    _, _, _, terms_init = evaluate(False)
    loss_init = _total(terms_init, w_prior, w_edge, w_pseudo).detach()
    # the loop's state: updated in place only (so that one step can be captured in a CUDA graph)
    best_loss = loss_init.clone()
    best = [p.detach().clone() for p in params]
    active = torch.ones(B, dtype=torch.bool, device=device)
    stale = torch.zeros(B, dtype=torch.int64, device=device)
    n_steps = torch.zeros(B, dtype=torch.int64, device=device)
    history = torch.zeros(max(steps, 1), dtype=dtype, device=device)  # per-step losses (read at the end)
    early = tol > 0 and patience > 0

    def step() -> None:
        """One Adam step of the still-active targets; reads nothing back from the device."""
        opt.zero_grad()
        # the loss at the current iterate; its gradient moves it (the step's result is scored next)
        _, _, _, terms = evaluate(True)
        per = _total(terms, w_prior, w_edge, w_pseudo)
        (per * active.to(dtype)).sum().backward()
        with torch.no_grad():
            per = per.detach()
            improved = per < best_loss * (1 - tol) if early else per < best_loss
            better = (per < best_loss) & active
            for p, keep in zip(params, best):
                keep.copy_(torch.where(_rows(better, p), p, keep))
            best_loss.copy_(torch.where(better, per, best_loss))
            stale.copy_(torch.where(improved, torch.zeros_like(stale), stale + 1))
            history.index_copy_(0, n_steps.max().reshape(1), (per * active.to(dtype)).sum().reshape(1))
        # a stopped target's parameters may still drift (Adam's momentum); they are never scored
        # again, so it returns its best iterate up to its stop, whatever the other targets do
        opt.step()
        with torch.no_grad():
            n_steps.add_(active.to(torch.int64))
            if early:
                active.logical_and_(stale < patience)

    runner = _GraphedStep(step, device) if use_graph else step
    for i in range(steps):
        runner()
        # the only host read of the loop, every _CHECK_EVERY steps (a GPU runs ahead in between);
        # steps after the last target stopped change nothing that is returned (nor counted)
        if early and (i + 1) % _CHECK_EVERY == 0 and not bool(active.any()):
            break

    # score the last iterate of the targets still running too, then return every target's best
    with torch.no_grad():
        _, _, _, terms = evaluate(False)
        per = _total(terms, w_prior, w_edge, w_pseudo)
        better = (per < best_loss) & active
        for p, keep in zip(params, best):
            p.copy_(torch.where(_rows(better, p), p, keep))
        q, t, w, terms_final = evaluate(False)
        loss_final = _total(terms_final, w_prior, w_edge, w_pseudo)
    _sync(device)
    elapsed = time.perf_counter() - t_start
    info = RefineInfo(
        steps=n_steps.cpu(), converged=(~active).cpu() if early else torch.zeros(B, dtype=torch.bool),
        loss_init=loss_init, loss_final=loss_final,
        terms_init={k: v.detach() for k, v in terms_init.items()},
        terms_final={k: v.detach() for k, v in terms_final.items()},
        history=history[:int(n_steps.max())].tolist(), time_s=elapsed, ms_per_target=1000.0 * elapsed / max(B, 1),
        weights=w.detach() if optimise_weights else None,
    )  # fmt: skip
    return F.normalize(q, dim=-1).detach(), t.detach(), info
