"""Torch autograd bridge to the Warp kernels in ``sfpt_kernels`` (one op per kernel)."""
