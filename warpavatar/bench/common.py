"""Timing helpers shared by the benchmark modules.

A benchmark module ``warpavatar/bench/ops_<name>.py`` exposes
``cases(device: str, quick: bool) -> list[BenchRow]``; each row times one op at one size and,
in the same run, the reference it replaces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import torch

__all__ = ["BenchRow", "time_call", "synchronize"]


@dataclass
class BenchRow:
    op: str  # what is measured, e.g. "mesh_sdf"
    size: str  # human-readable size, e.g. "V=10k F=20k N=100k"
    items: int  # work items per call (queries, points, pixels), for the throughput column
    time_s: float  # median seconds per call of the warpavatar op
    reference: str  # what it replaces, e.g. "trimesh.proximity.signed_distance"
    reference_time_s: float | None  # median seconds per call of the reference (None: not run)

    @property
    def ratio(self) -> float | None:
        return None if self.reference_time_s is None else self.reference_time_s / self.time_s


def synchronize(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
    import warp as wp

    wp.synchronize()


def time_call(fn: Callable[[], object], device: str, *, repeats: int = 5, warmup: int = 1, max_seconds: float = 20.0) -> float:
    """Median wall time of ``fn()`` in seconds, synchronising the device around each call.

    Stops repeating once ``max_seconds`` have been spent (slow references on big sizes).
    """
    for _ in range(warmup):
        fn()
    synchronize(device)
    times = []
    start = time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > max_seconds:
            break
    times.sort()
    return times[len(times) // 2]
