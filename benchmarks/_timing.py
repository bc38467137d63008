"""Timing helper shared by the benchmark scripts (imported as ``_timing`` from beside them)."""

from __future__ import annotations

import statistics
import time

import torch


def median_ms(fn, device: str, reps: int) -> float:
    """Median wall time of ``fn()`` in ms over ``reps`` calls after one warm-up call, the device
    synchronised around each call on CUDA (so the time includes the queued GPU work)."""
    fn()
    times = []
    for _ in range(reps):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)
