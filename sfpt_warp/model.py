"""The SFPT network (Liao et al., ECCV 2022): skinning predictor, mesh encoder, transformation decoder.

Everything works on padded batches (``sfpt_warp.batch.MeshBatch``): per-vertex tensors are
(B, N, C) with a (B, N) validity mask, and every BatchNorm is *masked* (statistics over valid rows
only), so padding never changes a result. The geometric steps (part centres, weighted Procrustes,
LBS, edge lengths) and, in training, EdgeConv's max and its messages' ReLU + BatchNorm go through
:data:`OPS`, the one place that picks the Warp-backed torch ops of ``sfpt_warp.ops`` (falling back
to the plain-torch ``sfpt_warp.reference`` while an op is missing).

Shapes: B meshes, N vertices, K = 40 parts. Quaternions are xyzw, rotations act on column vectors,
part transforms act about part centres: ``v' = R_k (v − C_k) + C_k + t_k`` (docs/conventions.md).
"""

from __future__ import annotations

import functools
import importlib
import os
import pkgutil
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from sfpt_warp import NUM_PARTS
from sfpt_warp.batch import MeshBatch, PairBatch
from sfpt_warp.errors import InputError
from sfpt_warp.reference.rotations import quat_to_matrix

__all__ = [
    "OPS",
    "set_ops_backend",
    "ops_in_use",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "quat_mul",
    "correct_by_error",
    "MaskedBatchNorm",
    "MLP",
    "EdgeConv",
    "GCU",
    "GCUStack",
    "SkinningPredictor",
    "MeshEncoder",
    "TransformationDecoder",
    "SFPTOutput",
    "SFPT",
    "PRECISIONS",
    "cpu_has_amx",
    "message_precision_for",
    "count_parameters",
    "with_optional_state",
]

# ----------------------------------------------------------------------------------------------
# The one indirection to the geometric ops

OP_NAMES = ("part_centroids", "lbs", "weighted_procrustes", "edge_length_loss", "segment_max", "relu_batchnorm")
_BACKENDS = {"auto": ("sfpt_warp.ops", "sfpt_warp.reference"), "ops": ("sfpt_warp.ops",),
             "reference": ("sfpt_warp.reference",)}
_backend = os.environ.get("SFPT_OPS_BACKEND", "auto")


def set_ops_backend(name: str) -> None:
    """Pick where :data:`OPS` takes the ops from: "auto" (Warp ops, else the torch reference),
    "ops" (Warp only) or "reference" (plain torch only). Also settable by $SFPT_OPS_BACKEND."""
    global _backend
    if name not in _BACKENDS:
        raise ValueError(f"unknown ops backend {name!r}; choose one of {sorted(_BACKENDS)}")
    _backend = name


_cache: dict[tuple[str, str], tuple[Callable, str]] = {}


def _find(mod_name: str, name: str) -> tuple[Callable, str]:
    """``name`` exported by package ``mod_name`` or by one of its public submodules."""
    mod = importlib.import_module(mod_name)
    if hasattr(mod, name):
        return getattr(mod, name), mod_name
    for info in pkgutil.iter_modules(getattr(mod, "__path__", [])):
        if info.name.startswith("_"):
            continue
        sub = importlib.import_module(f"{mod_name}.{info.name}")
        if hasattr(sub, name):
            return getattr(sub, name), sub.__name__
    raise AttributeError(name)


def _resolve(name: str) -> tuple[Callable, str]:
    key = (_backend, name)
    if key in _cache:
        return _cache[key]
    for mod_name in _BACKENDS[_backend]:
        try:
            _cache[key] = _find(mod_name, name)
        except (ImportError, AttributeError):
            continue
        return _cache[key]
    raise RuntimeError(f"op {name!r} is available in none of {_BACKENDS[_backend]}")


def ops_in_use() -> dict[str, str]:
    """{op name: module it resolves to} under the current backend."""
    return {n: _resolve(n)[1] for n in OP_NAMES}


class _Ops:
    """``OPS.lbs(...)`` etc.: resolves each op at call time under the current backend."""

    def __getattr__(self, name: str) -> Callable:
        if name not in OP_NAMES:
            raise AttributeError(name)
        return _resolve(name)[0]


OPS = _Ops()


# ----------------------------------------------------------------------------------------------
# Rotation helpers


# Shepperd's four candidates (from x, y, z, w) of 4q_i·q as linear functions of R's nine entries
# (row-major) and 1: row c, component j lists (coefficient, entry); entry 9 is the constant.
# Candidate c's own 4q_c² = t_c sits on the diagonal (component c).
_SHEPPERD = (
    ((1, 9), (1, 0), (-1, 4), (-1, 8)), ((1, 1), (1, 3)), ((1, 2), (1, 6)), ((1, 7), (-1, 5)),  # from x
    ((1, 1), (1, 3)), ((1, 9), (-1, 0), (1, 4), (-1, 8)), ((1, 5), (1, 7)), ((1, 2), (-1, 6)),  # from y
    ((1, 2), (1, 6)), ((1, 5), (1, 7)), ((1, 9), (-1, 0), (-1, 4), (1, 8)), ((1, 3), (-1, 1)),  # from z
    ((1, 7), (-1, 5)), ((1, 2), (-1, 6)), ((1, 3), (-1, 1)), ((1, 9), (1, 0), (1, 4), (1, 8)),  # from w
)


@functools.lru_cache(maxsize=16)
def _shepperd_map(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(16, 9) matrix and (16,) bias of ``_SHEPPERD``, made once per dtype and device (entries 0, ±1:
    the candidates are exact sums and differences of R's entries)."""
    with torch.inference_mode(False):  # ordinary tensors even when first asked for in inference mode
        A = torch.zeros(16, 10, dtype=dtype)
        for row, terms in enumerate(_SHEPPERD):
            for coef, entry in terms:
                A[row, entry] = coef
        A = A.to(device)
        return A[:, :9].contiguous(), A[:, 9].contiguous()


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices → unit quaternions xyzw with w ≥ 0, robust near 180° (Shepperd's method).

    The four candidates 4q_c·q (c ∈ {x, y, z, w}) are linear in R's entries (one product with a
    constant 16 × 9 map); candidate c has 4q_c² = t_c ∈ {1 + r00 − r11 − r22, …, 1 + tr R} as its
    own component, and the one with the largest t_c (always ≥ 1 for a rotation) is normalised, so
    no branch is ill-posed.
    Args:
        R: (..., 3, 3) proper rotations.
    Returns:
        (..., 4) xyzw, unit length, w ≥ 0 (``q`` and ``-q`` are the same rotation).
    """
    A, b = _shepperd_map(R.dtype, R.device)
    cands = F.linear(R.flatten(-2), A, b).unflatten(-1, (4, 4))  # (..., 4 candidates, 4)
    best = cands.diagonal(dim1=-2, dim2=-1).argmax(-1)  # the largest t_c
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., 3:4] < 0, -q, q)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b of quaternions (..., 4) xyzw: rotate by b, then by a."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], -1)  # fmt: skip


def correct_by_error(t: torch.Tensor, q: torch.Tensor, t_true: torch.Tensor, q_true: torch.Tensor,
                     t_est: torch.Tensor, q_est: torch.Tensor, a_rot: float, a_trans: float):
    """A transform corrected by the error of an estimate whose right answer is known (the
    decoder's self-correction): ``t + α_t (t_true − t_est)`` and ``nlerp(1, q_true ⊗ q_est*, α_r) ⊗ q``
    (nlerp = normalised linear blend with the identity, in the w ≥ 0 hemisphere: exact at α = 0
    and 1). Translations (..., 3), unit quaternions (..., 4) xyzw; returns (t', q')."""
    t = t + a_trans * (t_true - t_est)
    if a_rot:
        err = quat_mul(q_true, q_est * q_est.new_tensor([-1.0, -1.0, -1.0, 1.0]))
        err = torch.where(err[..., 3:] < 0, -err, err)
        ident = torch.zeros_like(err)
        ident[..., 3] = 1
        q = quat_mul(F.normalize(torch.lerp(ident, err, a_rot), dim=-1, eps=1e-8), q)
    return t, q


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternions xyzw (normalised here) → (..., 3, 3) rotation matrices acting on column vectors."""
    return quat_to_matrix(F.normalize(q, dim=-1))


# ----------------------------------------------------------------------------------------------
# Layers


def _full_precision(x: torch.Tensor) -> torch.Tensor:
    """float16 / bfloat16 (autocast) → float32; other dtypes unchanged."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _sync_batchnorm() -> bool:
    """True when training runs data-parallel over several processes."""
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


class MaskedBatchNorm(nn.Module):
    """BatchNorm over the last dimension whose statistics use valid rows only.

    Train mode: mean and biased variance over rows with ``mask`` True (exactly BatchNorm1d on the
    concatenated valid rows); running statistics updated with momentum and the unbiased variance,
    as torch does. Eval mode: running statistics. Invalid rows of the output are zero.
    """

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.num_features, self.eps, self.momentum = num_features, eps, momentum
        self.weight = nn.Parameter(torch.ones(num_features))
        self.bias = nn.Parameter(torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    @staticmethod
    def _synced_statistics(flat: torch.Tensor, m: torch.Tensor | None):
        """Mean and biased variance over the valid rows of *every* process (data parallel): the
        statistics one process would compute on the whole global batch. Two differentiable
        all-reduces (sums, then centred squares), so gradients flow across ranks too."""
        from torch.distributed.nn.functional import all_reduce

        mm = torch.ones(flat.shape[0], 1, dtype=flat.dtype, device=flat.device) if m is None else m
        packed = all_reduce(torch.cat([(flat * mm).sum(0), mm.sum().reshape(1)]))
        n = packed[-1]
        mean = packed[:-1] / n.clamp_min(1)
        centred = flat - mean
        var = all_reduce((centred.square() * mm).sum(0)) / n.clamp_min(1)
        return mean, var, n, centred

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        """x: (..., C); mask: (...) bool or None (all valid); rows: optional (V,) int64 flat indices
        of the valid rows (``MeshBatch.valid_rows``: saves a device sync). Returns (..., C), zero
        on invalid rows. Under ``torch.distributed`` with several processes, training statistics
        are synchronised.

        The single-process path is torch's fused ``F.batch_norm`` on the valid rows (gathered, then
        scattered back): the same numbers as the explicit formulas in a few kernels instead of ~15.
        """
        shape = x.shape
        flat = _full_precision(x).reshape(-1, shape[-1])  # statistics in float32 under autocast
        if mask is not None and rows is None:
            rows = mask.reshape(-1).nonzero().squeeze(1)
        if rows is not None and rows.shape[0] == flat.shape[0]:
            rows = None  # every row valid (an unpadded batch): no gather and scatter back
        n_rows = flat.shape[0] if rows is None else rows.shape[0]
        if not (self.training and (_sync_batchnorm() or n_rows < 2)):
            sel = flat if rows is None else flat.index_select(0, rows)
            y = F.batch_norm(sel, self.running_mean, self.running_var, self.weight, self.bias,
                             self.training, self.momentum, self.eps)
            if self.training:
                with torch.no_grad():
                    self.num_batches_tracked += 1
            if rows is not None:
                y = flat.new_zeros(flat.shape).index_copy(0, rows, y)
            return y.reshape(shape)
        return self._explicit(flat, mask).reshape(shape)

    fused_devices = ("cuda",)
    """Device types where :meth:`relu_forward` trains with the fused op. Not the CPU: there Warp runs
    a kernel on one thread, and torch's multi-threaded ReLU + BatchNorm make a training step ~1.9×
    faster (docs/kernels.md)."""

    def relu_forward(self, x: torch.Tensor) -> torch.Tensor:
        """``self(F.relu(x))`` for (R, C) rows that are all valid (EdgeConv's messages). Training on
        one process with gradients, on a device of ``fused_devices``: the fused
        ``OPS.relu_batchnorm`` (the ReLU's output never stored, sfpt_warp.ops.relu_batchnorm),
        running statistics updated as torch does; elsewhere the plain path."""
        flat = _full_precision(x)
        fused = (self.training and torch.is_grad_enabled() and flat.requires_grad and flat.dim() == 2
                 and flat.shape[0] >= 2 and flat.device.type in self.fused_devices
                 and flat.dtype in (torch.float32, torch.float64) and flat.dtype == self.weight.dtype)
        if not fused or _sync_batchnorm():  # data parallel: the synchronised statistics of forward()
            return self(F.relu(x))
        y, mean, var = OPS.relu_batchnorm(flat, self.weight, self.bias, self.eps)
        with torch.no_grad():
            n = flat.shape[0]
            self.running_mean.lerp_(mean.to(self.running_mean.dtype), self.momentum)
            self.running_var.lerp_((var * (n / (n - 1))).to(self.running_var.dtype), self.momentum)
            self.num_batches_tracked += 1
        return y

    def _explicit(self, flat: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Training statistics by explicit formulas: data parallel (synchronised) or < 2 valid rows
        (where ``F.batch_norm`` refuses; the variance is then 0). flat: (R, C) → (R, C)."""
        m = None if mask is None else mask.reshape(-1, 1).to(flat.dtype)
        if _sync_batchnorm():
            mean, var, n, centred = self._synced_statistics(flat, m)
        else:
            n = torch.tensor(float(flat.shape[0]), dtype=flat.dtype, device=flat.device) if m is None else m.sum()
            w = None if m is None else m.T / n.clamp_min(1)  # (1, rows): masked mean as one matmul
            mean = flat.mean(0) if w is None else (w @ flat)[0]
            centred = flat - mean
            sq = centred.square()
            var = sq.mean(0) if w is None else (w @ sq)[0]  # biased, as BatchNorm normalises
        with torch.no_grad():
            unbiased = var * (n / (n - 1).clamp_min(1))
            self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), self.momentum)
            self.running_var.lerp_(unbiased.detach().to(self.running_var.dtype), self.momentum)
            self.num_batches_tracked += 1
        y = torch.addcmul(self.bias, centred, self.weight * torch.rsqrt(var + self.eps))
        return y if m is None else y * m


class MLP(nn.Module):
    """Stack of (Linear → ReLU → MaskedBatchNorm) layers; ``dims`` = [in, h1, ..., out]."""

    def __init__(self, dims: list[int]):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.norms = nn.ModuleList(MaskedBatchNorm(b) for b in dims[1:])

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        """x: (..., in); mask: (...) bool or None; rows: optional flat valid-row indices (see
        :class:`MaskedBatchNorm`). Returns (..., out), zero on invalid rows."""
        for lin, bn in zip(self.linears, self.norms):
            x = bn(F.relu(lin(x)), mask, rows)
        return x


def _fold_batchnorm(bn: MaskedBatchNorm, lin: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    """``lin`` applied after ``bn`` in eval mode (y = s·r + t per channel) as one linear layer on r:
    weight W diag(s) (out, in) and bias W t + b (out,)."""
    s = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    t = torch.addcmul(bn.bias, bn.running_mean, s, value=-1.0)
    return lin.weight * s, torch.addmv(lin.bias, lin.weight, t)


class EdgeConv(nn.Module):
    """Static EdgeConv: ``x'_i = max_{j ∈ N(i) ∪ {i}} MLP([x_i, x_j − x_i])``.

    Uses the batch's flattened directed graph (``nbr_dst``, ``nbr_src``: global indices b·N + i,
    self-loops included); max aggregation by ``scatter_reduce(amax)``. Messages exist for valid
    edges only, so the message MLP's BatchNorm sees no padding. Padded vertices get zero.

    The first message layer is evaluated per vertex, not per edge: with its weight split as
    ``[A | B]``, ``A x_i + B (x_j − x_i) + b = ((A − B) x_i + b) + B x_j`` (same maths, ~7× fewer rows
    on a triangle mesh, no (M, 2·C) concatenation). At inference both terms come from one product
    with the stacked weight ``[A − B; B]`` and each message sums its two rows in one
    ``embedding_bag`` pass (``MeshBatch.pair_index``) instead of two gathers and an add: the same
    sums bitwise, 1–6 % off a CPU transfer (docs/benchmarks.md, session 22).
    """

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.mlp = MLP([2 * c_in, c_out, c_out])
        self.c_out = c_out
        self._folded = None  # (parameter versions, inference weights): see _inference_weights
        # the inference pass's per-message product and max in bfloat16 (SFPT.set_message_precision)
        self.bf16_messages = False

    def forward(self, x: torch.Tensor, mesh: MeshBatch) -> torch.Tensor:
        """x: (B, N, C_in) → (B, N, C_out)."""
        B, N, C = x.shape
        flat = x.reshape(B * N, C)
        first = self.mlp.linears[0]
        if not self.training and not torch.is_grad_enabled():  # inference
            w_pair, b_pair, folded, sign = self._inference_weights()
            # both terms in one product, interleaved per vertex: row 2i (A − B) x_i + b, row 2i + 1 B x_i;
            # then each message's two rows summed in one pass (the same sums as the gathers below)
            table = F.linear(flat, w_pair, b_pair).view(2 * B * N, self.c_out)
            msg = F.embedding_bag(mesh.pair_index, table, mode="sum")  # (M, out)
            return self._inference(msg, mesh, B, N, folded, sign)
        w_d = first.weight[:, C:]
        own = F.linear(flat, first.weight[:, :C] - w_d, first.bias)  # (B·N, out): (A − B) x_i + b
        nbr = F.linear(flat, w_d)  # (B·N, out): B x_j
        # index_select, not own[idx]: the same gather, ~2.5x faster on the CPU
        msg = own.index_select(0, mesh.nbr_dst).add_(nbr.index_select(0, mesh.nbr_src))  # (M, out)
        msg = self.mlp.norms[0].relu_forward(msg)  # bn(relu(·)), fused in training
        for lin, bn in zip(self.mlp.linears[1:], self.mlp.norms[1:]):
            msg = bn.relu_forward(lin(msg))
        if msg.requires_grad and msg.dtype in (torch.float32, torch.float64):  # (BatchNorm: float32 under autocast)
            # OPS' (Warp) max keeps each maximum's message: a one-pass backward (sfpt_warp.ops.segment_max)
            g = mesh.groups
            return OPS.segment_max(msg, g.order, g.offsets).reshape(B, N, self.c_out)
        out = msg.new_zeros(B * N, self.c_out)
        idx = mesh.nbr_dst.unsqueeze(-1).expand(-1, self.c_out)
        out = out.scatter_reduce(0, idx, msg, reduce="amax", include_self=False)
        return out.reshape(B, N, self.c_out)

    def _inference_weights(self):
        """The inference weights derived from the parameters: the first layer's split ``(A − B, B)``
        stacked into one (2·out, in) weight with the bias ``(b, 0)``, the later layers with the
        BatchNorms before them folded in (:func:`_fold_batchnorm`; the last one's rows signed) and
        the last BatchNorm's signs (see :meth:`_inference`). Made once and kept while no parameter
        or statistic changes (their version counters, storage, dtype and device are the key: an
        optimiser step, ``load_state_dict`` or ``.to()`` remakes them), so an inference pass
        issues none of these ~13 small operations."""
        lins, norms = self.mlp.linears, self.mlp.norms
        tensors = [t for lin in lins for t in (lin.weight, lin.bias)]
        tensors += [t for bn in norms for t in (bn.weight, bn.bias, bn.running_mean, bn.running_var)]
        key = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)
        if self._folded is None or self._folded[0] != key:
            with torch.inference_mode(False), torch.no_grad():  # ordinary tensors, usable anywhere
                C = lins[0].weight.shape[1] // 2
                w_d = lins[0].weight[:, C:]
                w_pair = torch.cat([lins[0].weight[:, :C] - w_d, w_d])  # (2·out, in): [A − B; B]
                b_pair = torch.cat([lins[0].bias, torch.zeros_like(lins[0].bias)])
                sign = torch.where(norms[-1].weight < 0, -1.0, 1.0).to(lins[0].weight.dtype)
                folded = []
                for lin, bn in zip(lins[1:], norms[:-1]):
                    w, b = _fold_batchnorm(bn, lin)
                    if lin is lins[-1]:
                        w, b = w * sign[:, None], b * sign
                    folded.append((w, b))
            self._folded = (key, (w_pair, b_pair, folded, sign))
        return self._folded[1]

    def _inference(self, msg: torch.Tensor, mesh: MeshBatch, B: int, N: int, folded, sign) -> torch.Tensor:
        """Inference (eval mode, no autograd) from the first layer's pre-activations msg (M, out):
        the same values with no BatchNorm pass over the M messages.

        In eval mode each BatchNorm is ``y = s·r + t`` per channel, so the ones between two linear
        layers fold into the next layer (``W diag(s)``, ``W t + b``). The last ReLU + BatchNorm
        runs on the N vertices after the max: it is monotone in r like the ReLU, so
        ``max_j bn(relu(z_j)) = bn(relu(max_j z_j))`` where s ≥ 0 and ``bn(relu(min_j z_j))`` where
        s < 0; the min is taken as the max of the exactly negated channel (weight rows × −1; the
        sign of s is the sign of the BatchNorm weight).

        The last layer's bias is added after the max, on the N vertices instead of the M messages
        (``max_j (a_j + b) = max_j a_j + b``; every valid vertex has a message, its self-loop), and
        the ReLUs run in place on the messages, which nothing else holds: two fewer (M, C) passes.

        With ``bf16_messages`` (:meth:`SFPT.set_message_precision`) the last product and the
        max run in bfloat16 — inputs and max rounded to 8 bits of mantissa, the product
        summed in float32 by the CPU's matrix units — and the result returns to the input's dtype
        before the bias; everything else runs in the input's dtype.
        """
        norms = self.mlp.norms
        *hidden, (w_last, b_last) = folded
        for w, b in hidden:
            msg = F.linear(msg.relu_(), w, b)
        msg = msg.relu_()
        if self.bf16_messages:  # the (M, C) product and max in bfloat16 (float32 sums)
            msg, w_last = msg.to(torch.bfloat16), w_last.to(torch.bfloat16)
        msg = F.linear(msg, w_last)  # its bias after the max
        out = msg.new_zeros(B * N, self.c_out)
        idx = mesh.nbr_dst.unsqueeze(-1).expand(-1, self.c_out)
        out = out.scatter_reduce_(0, idx, msg, reduce="amax", include_self=False)
        out = out.to(b_last.dtype).add_(b_last).mul_(sign)
        return norms[-1](out.relu_(), mesh.mask.reshape(B * N), mesh.valid_rows).reshape(B, N, self.c_out)


class GCU(nn.Module):
    """GCU(in → out): EdgeConv with message MLP [2·in, out, out], then a per-vertex MLP [out, out]."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv = EdgeConv(c_in, c_out)
        self.mlp = MLP([c_out, c_out])

    def forward(self, x: torch.Tensor, mesh: MeshBatch) -> torch.Tensor:
        """x: (B, N, in) → (B, N, out), zero on padding."""
        return self.mlp(self.conv(x, mesh), mesh.mask, mesh.valid_rows)


class GCUStack(nn.Module):
    """GCU(6→64) → GCU(64→128) → GCU(128→256); returns the three outputs concatenated (B, N, 448)."""

    def __init__(self, c_in: int = 6, widths: tuple[int, ...] = (64, 128, 256)):
        super().__init__()
        dims = (c_in,) + tuple(widths)
        self.blocks = nn.ModuleList(GCU(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.out_dim = sum(widths)

    def forward(self, mesh: MeshBatch) -> torch.Tensor:
        x, outs = mesh.features(), []
        for blk in self.blocks:
            x = blk(x, mesh)
            outs.append(x)
        return torch.cat(outs, dim=-1)


def column_normalise(W: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """W̃_ik = w_ik / Σ_i w_ik over valid vertices. W: (B, N, K), mask: (B, N) → (B, N, K)."""
    W = W * mask.unsqueeze(-1).to(W.dtype)
    return W / (W.sum(1, keepdim=True) + eps)


class SkinningPredictor(nn.Module):
    """Per-vertex skinning weights from a rest mesh (no global feature).

    GCU stack (448) → MLP [448, 256] → MLP [256, 256, 128] → Linear(128, K) → softmax over K.
    """

    def __init__(self, num_parts: int = NUM_PARTS):
        super().__init__()
        self.gcu = GCUStack()
        self.mlp1 = MLP([448, 256])
        self.mlp2 = MLP([256, 256, 128])
        self.head = nn.Linear(128, num_parts)
        self.piece_smoothing = True  # eval mode: sfpt_warp.piece_smoothing on meshes in many pieces

    def forward(self, mesh: MeshBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (logits (B, N, K), W (B, N, K) rows on the simplex, W̃ (B, N, K) columns summing
        to 1 over valid vertices); all zero on padded rows. In eval mode with
        :attr:`piece_smoothing`, W of a mesh in many pieces is smoothed over its edges and across
        touching pieces (``sfpt_warp.piece_smoothing``); W̃, the encoder's pooling, stays raw."""
        h = self.mlp2(self.mlp1(self.gcu(mesh), mesh.mask, mesh.valid_rows), mesh.mask, mesh.valid_rows)
        mask = mesh.mask.unsqueeze(-1).to(h.dtype)
        logits = _full_precision(self.head(h)) * mask
        W = torch.softmax(logits, dim=-1) * mask
        W_pool = column_normalise(W, mesh.mask)
        if self.piece_smoothing and not self.training:
            from sfpt_warp.piece_smoothing import smooth_piece_weights

            W = smooth_piece_weights(W, mesh)
        return logits, W, W_pool


class MeshEncoder(nn.Module):
    """Part latent codes Z (B, K, 128) of a (rest or posed) mesh, pooled with that character's weights.

    GCU stack (448) → per-vertex MLP [448, 256] ‖ broadcast MLP [448, 256] of the masked global max
    (512 per vertex) → ``Z_k = Σ_i w̃_ik x_i`` → Linear(512, 128) → ReLU → BatchNorm.
    """

    def __init__(self, latent: int = 128):
        super().__init__()
        self.gcu = GCUStack()
        self.local = MLP([448, 256])
        self.glob = MLP([448, 256])
        self.proj = nn.Linear(512, latent)
        self.norm = MaskedBatchNorm(latent)

    def forward(self, mesh: MeshBatch, w_tilde: torch.Tensor) -> torch.Tensor:
        """mesh: B meshes; w_tilde: (B, N, K) column-normalised weights → Z (B, K, 128)."""
        h = self.gcu(mesh)
        local = self.local(h, mesh.mask, mesh.valid_rows)
        g = h.masked_fill(~mesh.mask.unsqueeze(-1), float("-inf")).amax(dim=1)  # (B, 448)
        g = self.glob(g)  # BatchNorm over the B meshes
        x = torch.cat([local, g.unsqueeze(1).expand(-1, h.shape[1], -1)], dim=-1)
        x = x * mesh.mask.unsqueeze(-1).to(x.dtype)
        Z = torch.einsum("bnk,bnc->bkc", w_tilde, x)
        return self.norm(F.relu(self.proj(Z)))


class TransformationDecoder(nn.Module):
    """Per-part absolute target transform from ``[Z^s − Z̄^s, Z̄^t, T^s_k]`` (263).

    Linear 256 → ReLU → 128 → ReLU → 128 → ReLU → 7 = translation (3) + quaternion xyzw (4,
    normalised). The last bias starts at the identity transform (t = 0, q = (0, 0, 0, 1)).
    """

    def __init__(self, latent: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(2 * latent + 7, 256), nn.ReLU(),
            nn.Linear(256, 128), nn.ReLU(),
            nn.Linear(128, 128), nn.ReLU(),
            nn.Linear(128, 7),
        )
        with torch.no_grad():
            self.net[-1].bias.copy_(torch.tensor([0, 0, 0, 0, 0, 0, 1.0]))
        # saved with the weights, so a network trained anchored is loaded anchored
        self.register_buffer("anchored", torch.zeros((), dtype=torch.bool))
        self._anchor = False  # host copy of the buffer: forward never reads a device tensor
        # (rotation, translation) strengths of the source self-correction, saved with the weights
        self.register_buffer("self_correction", torch.zeros(2))
        self._correction = (0.0, 0.0)  # host copy

    @property
    def anchor(self) -> bool:
        """Compose with the inverse no-motion output (see :meth:`forward`); stored in the weights."""
        return self._anchor

    @anchor.setter
    def anchor(self, value: bool) -> None:
        self._anchor = bool(value)
        self.anchored.fill_(self._anchor)

    @property
    def correction(self) -> tuple[float, float]:
        """(α_rot, α_trans) in [0, 1] of the source self-correction (see :meth:`forward`); (0, 0) =
        off. Stored in the weights as ``decoder.self_correction``."""
        return self._correction

    @correction.setter
    def correction(self, value) -> None:
        a_rot, a_trans = (float(v) for v in value)
        if not (0.0 <= a_rot <= 1.0 and 0.0 <= a_trans <= 1.0):
            raise ValueError(f"self-correction strengths must lie in [0, 1], got {(a_rot, a_trans)}")
        self._correction = (a_rot, a_trans)
        self.self_correction.copy_(torch.tensor(self._correction))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if prefix + "anchored" in state_dict:
            self._anchor = bool(state_dict[prefix + "anchored"])
        if prefix + "self_correction" in state_dict:
            self._correction = tuple(float(v) for v in state_dict[prefix + "self_correction"])

    def _raw(self, dz_src, z_tgt, t_src):
        out = self.net(torch.cat([dz_src, z_tgt, t_src], dim=-1))
        return out[..., :3], F.normalize(out[..., 3:], dim=-1, eps=1e-8)

    def forward(self, dz_src: torch.Tensor, z_tgt: torch.Tensor, t_src: torch.Tensor,
                z_src: torch.Tensor | None = None):
        """(B, K, 128), (B, K, 128), (B, K, 7) → translations (B, K, 3), unit quaternions (B, K, 4).

        With ``anchor`` set, the output is composed with the inverse of the decoder's output for
        no motion (``dz = 0``, identity source transforms) on the same target, so a source at rest
        gives the identity on any target: ``q = q_d ⊗ q_a*``, ``t = t_d − R(q) t_a`` (transforms
        about the part centres).

        With a self-correction ``(α_r, α_t) ≠ (0, 0)`` (:attr:`correction`), ``z_src`` (B, K, 128),
        the source's rest code, is required: the decoder also transfers the source onto *itself*,
        whose right answer is known (``t_src`` = its Procrustes transforms ``(t^s, q^s)``), and
        the target's output is corrected by that error, ``t = t̂ + α_t (t^s − t̂^s)``,
        ``q = nlerp(1, q^s ⊗ q̂^s*, α_r) ⊗ q̂`` (nlerp: normalised linear blend with the identity,
        in the w ≥ 0 hemisphere; exact at α = 0 and 1, smooth everywhere). Where the decoder's
        error depends on the pose more than on the target, this cancels it; a source posed onto
        itself becomes exact for α = (1, 1).
        """
        a_rot, a_trans = self._correction
        if a_rot == 0.0 and a_trans == 0.0:
            return self._decode(dz_src, z_tgt, t_src)
        if z_src is None:
            raise ValueError("TransformationDecoder: the self-correction needs z_src (the source's rest code)")
        # the target and the source itself in one pass of the MLP (stacked on the batch axis)
        t2, q2 = self._decode(torch.cat([dz_src, dz_src]), torch.cat([z_tgt, z_src]), torch.cat([t_src, t_src]))
        (t, t_s), (q, q_s) = t2.chunk(2), q2.chunk(2)
        true_t, true_q = t_src[..., :3], F.normalize(t_src[..., 3:], dim=-1, eps=1e-8)
        return correct_by_error(t, q, true_t, true_q, t_s, q_s, a_rot, a_trans)

    def _decode(self, dz_src, z_tgt, t_src):
        """The decoder's (anchored, where set) output before any self-correction."""
        t, q = self._raw(dz_src, z_tgt, t_src)
        if not self.anchor:
            return t, q
        ident = torch.zeros_like(t_src)
        ident[..., 6] = 1
        t_a, q_a = self._raw(torch.zeros_like(dz_src), z_tgt, ident)
        q = quat_mul(q, q_a * q_a.new_tensor([-1.0, -1.0, -1.0, 1.0]))
        return t - (quaternion_to_matrix(q) @ t_a[..., None])[..., 0], q


# ----------------------------------------------------------------------------------------------
# The full network

WHOLE_PIECE = 0.5
"""A source whose largest connected piece holds at least this share of its vertices counts as
one piece for :attr:`SFPT.source_fit_whole`."""


@dataclass
class SFPTOutput:
    """What :class:`SFPT` returns (B samples, Ns / Nt vertices, K parts).

    Attributes:
        tgt_pred: (B, Nt, 3) predicted target in the source's pose, ``V̂^t``; padded rows zero.
        src_logits, tgt_logits: (B, Ns, K) / (B, Nt, K) skinning logits (zero on padding).
        src_weights, tgt_weights: (B, Ns, K) / (B, Nt, K) skinning weights W (rows on the simplex).
        src_centres, tgt_centres: (B, K, 3) part centres ``C_k`` on the rest meshes.
        src_rot, src_trans: (B, K, 3, 3) / (B, K, 3) source part transforms by weighted Procrustes
            (proper rotations) between source rest and posed; ``src_quat`` (B, K, 4) the same, xyzw.
        tgt_quat, tgt_trans: (B, K, 4) xyzw / (B, K, 3) decoded target part transforms.
        src_code, tgt_code: (B, K, 128) rest encodings ``Z`` of the source and the target.
        cycle_src_pred: (B, Ns, 3) the source re-predicted from ``V̂^t`` (target → source), when the
            cycle pass ran; else None.
    """

    tgt_pred: torch.Tensor
    src_logits: torch.Tensor
    tgt_logits: torch.Tensor
    src_weights: torch.Tensor
    tgt_weights: torch.Tensor
    src_centres: torch.Tensor
    tgt_centres: torch.Tensor
    src_rot: torch.Tensor
    src_trans: torch.Tensor
    src_quat: torch.Tensor
    tgt_quat: torch.Tensor
    tgt_trans: torch.Tensor
    src_code: torch.Tensor
    tgt_code: torch.Tensor
    cycle_src_pred: torch.Tensor | None = None


PRECISIONS = ("auto", "float32", "bfloat16")


def cpu_has_amx() -> bool:
    """Whether this CPU has Intel AMX tiles (bfloat16 matrix units; Sapphire Rapids and later), as
    torch's CPU check reports it (False where torch cannot tell)."""
    check = getattr(torch.cpu, "_is_amx_tile_supported", None)
    try:
        return bool(check()) if check is not None else False
    except RuntimeError:
        return False


def message_precision_for(precision: str, device) -> str:
    """"float32" or "bfloat16" for ``precision`` on ``device``: "auto" is bfloat16 on a CPU with
    AMX (the messages' product ~5× faster there, a transfer 12–21 % faster, PMD within 0.002 of
    float32 on the test and validation splits: docs/usage.md) and float32 elsewhere (CUDA, other CPUs);
    "float32" and "bfloat16" are taken as they are."""
    if precision not in PRECISIONS:
        raise InputError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    return "bfloat16" if torch.device(device).type == "cpu" and cpu_has_amx() else "float32"


class SFPT(nn.Module):
    """Skeleton-free pose transfer: skinning predictor + mesh encoder + transformation decoder.

    Args:
        num_parts: K.
        hard_source_parts: if True, ``T^s`` uses hard parts (argmax of W^s, the authors' code);
            default False = soft weighted Procrustes on W^s (proper rotations in both cases).
    """

    def __init__(self, num_parts: int = NUM_PARTS, hard_source_parts: bool = False):
        super().__init__()
        self.num_parts = num_parts
        self.hard_source_parts = hard_source_parts
        self.skinning = SkinningPredictor(num_parts)
        self.encoder = MeshEncoder()
        self.decoder = TransformationDecoder()
        # (Gauss-Newton steps, prior strength μ) of the joint LBS fit of T^s, saved with the weights
        self.register_buffer("source_fit", torch.zeros(2))
        self._source_fit = (0, 0.0)  # host copy
        # μ of that fit for a source in one main piece (inference only; < 0 = the same μ for all)
        self.register_buffer("source_fit_whole_mu", torch.tensor(-1.0))
        self._fit_whole: float | None = None  # host copy
        # (start, full) angles in degrees of undoing the source's global motion (sfpt_warp.upright)
        self.register_buffer("upright", torch.zeros(2))
        self._upright = (0.0, 0.0)

    @property
    def source_fit_setting(self) -> tuple[int, float]:
        """(steps, μ) of the joint LBS fit that refines the source's Procrustes transforms
        (:func:`sfpt_warp.source_fit.fit_lbs_transforms`); (0, ·) = Procrustes only. Stored in the
        weights as ``source_fit``."""
        return self._source_fit

    @source_fit_setting.setter
    def source_fit_setting(self, value) -> None:
        steps, mu = value
        if int(steps) != steps or steps < 0 or not (float(mu) >= 0.0):
            raise ValueError(f"source fit: steps must be an integer >= 0 and mu >= 0, got {value}")
        self._source_fit = (int(steps), float(mu))
        self.source_fit.copy_(torch.tensor([float(steps), float(mu)]))

    @property
    def source_fit_whole(self) -> float | None:
        """μ of the joint fit, instead of :attr:`source_fit_setting`'s, for a source whose largest
        connected piece holds at least :data:`WHOLE_PIECE` of its vertices, at inference (eval
        mode) only; None = one μ for every source. A source in many pieces (a kitbashed rigged
        character) keeps the stronger prior: its predicted weights are less reliable, and a
        weaker prior lets the fit follow them (docs/model.md). Stored in the weights as
        ``source_fit_whole_mu`` (−1 = None)."""
        return self._fit_whole

    @source_fit_whole.setter
    def source_fit_whole(self, value) -> None:
        if value is not None and not float(value) >= 0.0:
            raise ValueError(f"source_fit_whole must be None or >= 0, got {value}")
        self._fit_whole = None if value is None else float(value)
        self.source_fit_whole_mu.fill_(-1.0 if value is None else float(value))

    def _fit_strengths(self, rest: MeshBatch, mu: float):
        """μ of the joint fit: ``mu``, or per source (B,) where :attr:`source_fit_whole` applies."""
        if self._fit_whole is None or self.training:
            return mu
        from sfpt_warp.batch import largest_piece_fraction

        whole = largest_piece_fraction(rest) >= WHOLE_PIECE
        B = rest.verts.shape[0]
        if len(whole) != B:  # frames of one source share its topology
            whole = np.repeat(whole, B)
        return torch.as_tensor(np.where(whole, self._fit_whole, mu), dtype=torch.float64)

    @property
    def upright_setting(self) -> tuple[float, float]:
        """(start, full) in degrees: the source's global rigid motion is undone before the network
        and redone on the target's parts where its angle exceeds ``start`` (fully from ``full``;
        :mod:`sfpt_warp.upright`); (0, 0) = off. Stored in the weights as ``upright``."""
        return self._upright

    @upright_setting.setter
    def upright_setting(self, value) -> None:
        start, full = (float(v) for v in value)
        if not (0.0 <= start <= full <= 180.0):
            raise ValueError(f"upright: need 0 <= start <= full <= 180 (degrees), got {value}")
        self._upright = (start, full)
        self.upright.copy_(torch.tensor([start, full]))

    @property
    def message_precision(self) -> str:
        """"float32" (default) or "bfloat16": the dtype of EdgeConv's per-message product and max
        at inference (eval mode, no autograd; training is always float32)."""
        flags = {m.bf16_messages for m in self.modules() if isinstance(m, EdgeConv)}
        return "bfloat16" if flags == {True} else "float32"

    def set_message_precision(self, precision: str, device=None) -> str:
        """Set :attr:`message_precision` from ``precision`` ("auto", "float32", "bfloat16";
        :func:`message_precision_for` resolves "auto" for ``device``, default this model's).
        Returns the precision set."""
        if device is None:
            device = next(self.parameters()).device
        chosen = message_precision_for(precision, device)
        for m in self.modules():
            if isinstance(m, EdgeConv):
                m.bf16_messages = chosen == "bfloat16"
        return chosen

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if prefix + "source_fit" in state_dict:
            steps, mu = (float(v) for v in state_dict[prefix + "source_fit"])
            self._source_fit = (int(steps), float(f"{mu:.6g}"))  # the float32 buffer, as written
        if prefix + "source_fit_whole_mu" in state_dict:
            v = float(state_dict[prefix + "source_fit_whole_mu"])
            self._fit_whole = None if v < 0 else float(f"{v:.6g}")
        if prefix + "upright" in state_dict:
            self._upright = tuple(float(f"{float(v):.6g}") for v in state_dict[prefix + "upright"])

    def source_transforms(self, rest: MeshBatch, posed: MeshBatch, weights: torch.Tensor,
                          centres: torch.Tensor | None = None):
        """Part transforms of the source from its rest and posed meshes (weights detached).

        Weighted Procrustes per part, then, where :attr:`source_fit_setting` asks for it, the
        joint LBS fit of all parts to the posed mesh (``sfpt_warp.source_fit``), about
        ``centres`` (B, K, 3): the part centres of ``weights`` on ``rest``, computed here if None.
        Returns (R (B, K, 3, 3), t (B, K, 3), q (B, K, 4) xyzw, T (B, K, 7) = [t, q] decoder input).
        """
        W = weights.detach().to(rest.verts.dtype)
        R, t = OPS.weighted_procrustes(rest.verts, posed.verts, W, n_verts=rest.n_verts,
                                       hard=self.hard_source_parts)
        steps, mu = self._source_fit
        if steps:
            from sfpt_warp.source_fit import fit_lbs_transforms

            C = OPS.part_centroids(rest.verts, W, n_verts=rest.n_verts) if centres is None else centres
            R, t, _ = fit_lbs_transforms(rest.verts, posed.verts, W, C, R, t, n_verts=rest.n_verts,
                                         iters=steps, mu=self._fit_strengths(rest, mu))
        q = matrix_to_quaternion(R)
        return R, t, q, torch.cat([t, q], dim=-1)

    def pose_parts(self, src_rest: MeshBatch, src_posed: MeshBatch, Ws: torch.Tensor, Ws_pool: torch.Tensor,
                   src_c: torch.Tensor, z_rest: torch.Tensor, z_tgt: torch.Tensor, tgt_rest: MeshBatch,
                   tgt_c: torch.Tensor):
        """The pose-dependent half of SFPT: the posed source's encoding, the source's part
        transforms and the decoded target part transforms, given the rest halves (``Ws`` (B, Ns, K)
        skinning weights and ``Ws_pool`` their pooling weights, ``src_c`` / ``tgt_c`` (B, K, 3) part
        centres, ``z_rest`` / ``z_tgt`` (B, K, 128) rest encodings). Where :attr:`upright_setting`
        asks for it, the source's global motion is undone first and redone on both sets of parts.

        Returns (R (B, K, 3, 3), t (B, K, 3), q (B, K, 4) the source's; tgt_q (B, K, 4) unit xyzw,
        tgt_t (B, K, 3) the target's, about ``tgt_c``), in ``tgt_rest``'s dtype for the target's.
        """
        dt = tgt_rest.verts.dtype
        motion = None
        if self._upright[1] > 0:
            from sfpt_warp.upright import global_motion

            motion = global_motion(src_rest.verts, src_posed.verts, src_rest.n_verts, *self._upright)
            if motion.active:
                src_posed = replace(src_posed, verts=motion.undo_points(src_posed.verts, src_posed.mask),
                                    normals=motion.undo_normals(src_posed.normals))
            else:
                motion = None
        z_posed = self.encoder(src_posed, Ws_pool)
        R, t, q, T = self.source_transforms(src_rest, src_posed, Ws, centres=src_c)
        tgt_t, tgt_q = self.decoder(z_posed - z_rest, z_tgt, T, z_src=z_rest)
        tgt_t, tgt_q = tgt_t.to(dt), F.normalize(tgt_q.to(dt), dim=-1)
        if motion is not None:
            from sfpt_warp.upright import vertex_centroid

            q, t = motion.redo_transforms(q, t, src_c.to(t.dtype), motion.c_rest)
            R = quaternion_to_matrix(q)
            pivot = vertex_centroid(tgt_rest.verts, tgt_rest.n_verts)
            tgt_q, tgt_t = motion.redo_transforms(tgt_q, tgt_t, tgt_c, pivot)
        return R, t, q, tgt_q, tgt_t

    def transfer(self, src_rest: MeshBatch, src_posed: MeshBatch, tgt_rest: MeshBatch,
                 src_skin=None, tgt_skin=None, codes=None) -> SFPTOutput:
        """Pose ``tgt_rest`` like ``src_posed``.

        ``src_skin`` / ``tgt_skin`` = (logits, W, W̃) already predicted on that rest mesh, and
        ``codes`` = (Z_src, Z_tgt) (B, K, 128) their rest encodings (all reused by the cycle
        pass); computed here when None.
        """
        src_skin = self.skinning(src_rest) if src_skin is None else src_skin
        tgt_skin = self.skinning(tgt_rest) if tgt_skin is None else tgt_skin
        (s_logits, Ws, Ws_t), (t_logits, Wt, Wt_t) = src_skin, tgt_skin
        # Pooling uses the rest-mesh weights, detached (the paper's training recipe).
        Ws_t, Wt_t = Ws_t.detach(), Wt_t.detach()
        if codes is None:
            codes = self.encoder(src_rest, Ws_t), self.encoder(tgt_rest, Wt_t)
        z_rest, z_tgt = codes
        # The geometric ops take one float dtype (that of the meshes), also under autocast.
        dt = tgt_rest.verts.dtype
        Ws, Wt = Ws.to(dt), Wt.to(dt)
        src_c = OPS.part_centroids(src_rest.verts, Ws, n_verts=src_rest.n_verts)
        tgt_c = OPS.part_centroids(tgt_rest.verts, Wt, n_verts=tgt_rest.n_verts)
        R, t, q, tgt_q, tgt_t = self.pose_parts(src_rest, src_posed, Ws, Ws_t, src_c, z_rest, z_tgt, tgt_rest, tgt_c)
        pred = OPS.lbs(tgt_rest.verts, Wt, tgt_c, tgt_q, tgt_t, n_verts=tgt_rest.n_verts)
        return SFPTOutput(
            tgt_pred=pred, src_logits=s_logits, tgt_logits=t_logits, src_weights=Ws, tgt_weights=Wt,
            src_centres=src_c, tgt_centres=tgt_c, src_rot=R, src_trans=t, src_quat=q,
            tgt_quat=tgt_q, tgt_trans=tgt_t, src_code=z_rest, tgt_code=z_tgt,
        )

    def forward(self, batch: PairBatch, cycle: bool | None = None) -> SFPTOutput:
        """Transfer each sample's source pose onto its target.

        Args:
            batch: collated pair samples (``sfpt_warp.batch.collate_pairs``).
            cycle: also run target → source on the prediction (for the cycle loss). None = only
                in training mode and only if the batch has an unpaired sample.
        """
        out = self.transfer(batch.src_rest, batch.src_posed, batch.tgt_rest)
        if cycle is None:
            cycle = self.training and not bool(batch.paired.all())
        if cycle:  # the rest meshes' encodings are those of the forward pass (same meshes, same weights)
            back = self.transfer(
                batch.tgt_rest, batch.tgt_rest.with_verts(out.tgt_pred), batch.src_rest,
                src_skin=(out.tgt_logits, out.tgt_weights, column_normalise(out.tgt_weights, batch.tgt_rest.mask)),
                tgt_skin=(out.src_logits, out.src_weights, column_normalise(out.src_weights, batch.src_rest.mask)),
                codes=(out.tgt_code, out.src_code),
            )
            out.cycle_src_pred = back.tgt_pred
        return out


# State-dict entries that weights written before they existed lack, with the value that reproduces
# those weights' behaviour.
OPTIONAL_STATE = {"decoder.anchored": lambda: torch.zeros((), dtype=torch.bool),
                  "decoder.self_correction": lambda: torch.zeros(2),
                  "source_fit": lambda: torch.zeros(2),
                  "source_fit_whole_mu": lambda: torch.tensor(-1.0),
                  "upright": lambda: torch.zeros(2)}


def with_optional_state(tensors: dict) -> dict:
    """``tensors`` (an SFPT state dict) with the :data:`OPTIONAL_STATE` entries it lacks filled in."""
    return {**{k: make() for k, make in OPTIONAL_STATE.items() if k not in tensors}, **tensors}


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
