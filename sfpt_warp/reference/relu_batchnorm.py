"""Plain-torch training-mode BatchNorm of a ReLU (oracle and baseline for ``sfpt_warp.ops.relu_batchnorm``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def relu_batchnorm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float = 1e-5):
    """``F.batch_norm(relu(x))`` with batch statistics over the rows of x (M, C), affine
    ``weight``, ``bias`` (C,); returns y (M, C) and the batch mean and biased variance (C,) of
    relu(x) (detached)."""
    r = F.relu(x)
    y = F.batch_norm(r, None, None, weight, bias, True, 0.0, eps)
    var, mean = torch.var_mean(r.detach(), 0, correction=0)
    return y, mean, var
