"""sfpt_kernels: pure NVIDIA Warp kernels for skeleton-free pose transfer (no torch).

Installed as ``sfpt_kernels`` (the directory is ``kernels/``; the PyPI name ``kernels`` is taken).
Conventions: batch index first, +Y up, quaternions xyzw, rotations act on column vectors.
"""
