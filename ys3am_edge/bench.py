"""Benchmarks. Timing goals are measured here and reported, never asserted in tests."""

from __future__ import annotations

import os
import time

import numpy as np


def bench_sim(frames: int = 30, resolution: str = "640x480", seed: int = 1000, repeats: int = 3) -> dict:
    """Render time of one simulated frame on one core (OpenCV held to one thread), weathers cycled.

    The first frame is rendered and discarded: it builds per-process caches (noise bank, grain
    tile, sRGB table) that a long render amortises. Each frame is rendered `repeats` times and its
    fastest time kept (as `timeit` does): this machine is a shared VM whose neighbours add 10-20 %
    noise to any single run; the per-run medians are reported too.
    """
    import cv2

    from ys3am_edge.sim.render import RenderSettings, render_frame

    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        except OSError:
            pass
    settings = RenderSettings(resolution=resolution)
    render_frame(seed, 10**6, settings)
    runs = np.zeros((repeats, frames))
    stages: dict[str, np.ndarray] = {}
    for r in range(repeats):
        for i in range(frames):
            t0 = time.perf_counter()
            f = render_frame(seed, i, settings)
            runs[r, i] = (time.perf_counter() - t0) * 1000.0
            for k, v in f.timing_ms.items():
                stages.setdefault(k, np.full((repeats, frames), np.inf))[r, i] = v
    t = runs.min(axis=0)
    return {"frames": frames, "repeats": repeats, "resolution": resolution, "median_ms": float(np.median(t)),
            "p95_ms": float(np.percentile(t, 95)), "max_ms": float(t.max()), "mean_ms": float(t.mean()),
            "run_medians_ms": [float(np.median(x)) for x in runs],
            "stage_median_ms": {k: float(np.median(v.min(axis=0))) for k, v in stages.items()}}
