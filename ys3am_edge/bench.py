"""Benchmarks. Timing goals are measured here and reported, never asserted in tests."""

from __future__ import annotations

import os
import time

import numpy as np


def bench_sim(frames: int = 30, resolution: str = "640x480", seed: int = 1000) -> dict:
    """Render time of one simulated frame on one core (OpenCV held to one thread), weathers cycled.

    The first frame is rendered and discarded: it builds per-process caches (noise bank, grain
    tile, sRGB table) that a long render amortises.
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
    totals, stages = [], {}
    for i in range(frames):
        t0 = time.perf_counter()
        f = render_frame(seed, i, settings)
        totals.append((time.perf_counter() - t0) * 1000.0)
        for k, v in f.timing_ms.items():
            stages.setdefault(k, []).append(v)
    t = np.array(totals)
    return {"frames": frames, "resolution": resolution, "median_ms": float(np.median(t)),
            "p95_ms": float(np.percentile(t, 95)), "max_ms": float(t.max()), "mean_ms": float(t.mean()),
            "stage_median_ms": {k: float(np.median(v)) for k, v in stages.items()}}
