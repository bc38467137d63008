"""Plain-torch references of every op in ``sfpt_warp.ops``: the readable oracle and the benchmark baseline."""

from .centroids import part_centroids
from .edges import edge_length_loss
from .procrustes import weighted_procrustes
from .relu_batchnorm import relu_batchnorm
from .segment_max import segment_max
from .rotations import quat_to_matrix
from .skinning import lbs, lbs_sparse, topk_weights

__all__ = ["edge_length_loss", "lbs", "lbs_sparse", "part_centroids", "quat_to_matrix", "relu_batchnorm", "segment_max", "topk_weights", "weighted_procrustes"]
