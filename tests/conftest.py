"""Shared fixtures: devices to run Warp on, and the ../shared data folder (skipped where absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import warp as wp

# Tests whose reference runs Warp kernels on the CPU: skipped where Warp was installed without its
# CPU (LLVM) backend, as on the GPU lending machine (its Warp is CUDA-only).
needs_warp_cpu = pytest.mark.skipif(not wp.is_cpu_available(), reason="Warp's CPU backend is not installed")


def _shared_dir() -> Path | None:
    env = os.environ.get("SFPT_SHARED_DIR")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[1].parent / "shared")
    for c in candidates:
        if (c / "data").is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The ``shared`` folder beside the checkout (or $SFPT_SHARED_DIR); skips the test where absent."""
    d = _shared_dir()
    if d is None:
        pytest.skip("../shared data folder not present")
    return d


def _devices() -> list[str]:
    devs = ["cpu"]
    try:
        import torch

        if torch.cuda.is_available():
            devs.append("cuda")
    except ImportError:  # pragma: no cover
        pass
    only = os.environ.get("SFPT_TEST_DEVICES")
    if only:
        devs = [d for d in devs if d in only.split(",")]
    return devs


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """Torch device string to run on: 'cpu' always, 'cuda' where a GPU is present."""
    return request.param
