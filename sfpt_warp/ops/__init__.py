"""Torch autograd bridge to the Warp kernels in ``sfpt_kernels`` (one op per kernel).

Every op runs on its inputs' device (CPU or CUDA) and torch's current CUDA stream, with
zero-copy views (``wp.from_torch``), in float32 or float64, first-order differentiable.
Plain-torch equivalents with the same signatures live in ``sfpt_warp.reference``.
"""

from .centroids import part_centroids
from .edges import edge_length_loss
from .procrustes import weighted_procrustes
from .relu_batchnorm import relu_batchnorm
from .segment_max import segment_max
from .skinning import lbs, lbs_sparse, quat_to_matrix, topk_weights

__all__ = ["edge_length_loss", "lbs", "lbs_sparse", "part_centroids", "quat_to_matrix", "relu_batchnorm", "segment_max", "topk_weights", "weighted_procrustes"]
