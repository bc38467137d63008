"""sfpt-warp: skeleton-free pose transfer with differentiable NVIDIA Warp kernels.

Conventions (see docs/conventions.md): +Y up, +Z front, quaternions xyzw, K = 40 parts,
batches padded to the largest vertex count with per-mesh counts.
"""

__version__ = "0.1.0"

NUM_PARTS = 40
