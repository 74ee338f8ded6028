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


def bench_geometry(frames: int = 20, seed: int = 2024) -> dict:
    """Time of depth completion + section model per spear (true masks, simulated D435i depth), one
    core; each spear modelled three times, the fastest kept. Frames are rendered first, untimed."""
    import cv2

    from ys3am_edge.geometry.completion import complete_depth
    from ys3am_edge.geometry.frame import near_spears, soil_points
    from ys3am_edge.geometry.soil import fit_soil_plane
    from ys3am_edge.geometry.stem import model_stem_pixels, stem_roi
    from ys3am_edge.sim.render import RenderSettings, render_frame

    cv2.setNumThreads(1)
    per, soil, comp = [], [], []
    for i in range(frames):
        f = render_frame(seed, i, RenderSettings(weather=("sunny", "cloudy")[i % 2]))
        depth = f.depth.astype(np.float32) * np.float32(0.001)
        t0 = time.perf_counter()
        pts = near_spears(soil_points(depth, f.labels > 0, f.intrinsics), f.labels, depth, f.intrinsics)
        plane, _ = fit_soil_plane(pts)
        soil.append((time.perf_counter() - t0) * 1e3)
        local = pts[:: max(len(pts) // 4000, 1)]
        vs, us = np.nonzero(f.labels)
        lab = f.labels[vs, us]
        for k in range(1, int(f.labels.max()) + 1):
            sel = lab == k
            best = np.inf
            for _ in range(3):
                t0 = time.perf_counter()
                model_stem_pixels(k, us[sel], vs[sel], depth, f.intrinsics, plane, soil_points=local)
                best = min(best, (time.perf_counter() - t0) * 1e3)
            per.append(best)
            u, v = us[sel], vs[sel]
            if len(u):  # the completion alone, on the same ROI the model uses
                (x0, x1, y0, y1), roi = stem_roi(u, v, depth.shape)
                best_c = np.inf
                for _ in range(3):
                    t0 = time.perf_counter()
                    complete_depth(depth[y0:y1, x0:x1], roi)
                    best_c = min(best_c, (time.perf_counter() - t0) * 1e3)
                comp.append(best_c)
    per = np.array(per)
    return {"spears": len(per), "median_ms": float(np.median(per)), "p95_ms": float(np.percentile(per, 95)),
            "completion_median_ms": float(np.median(comp)), "completion_p95_ms": float(np.percentile(comp, 95)),
            "soil_plane_median_ms": float(np.median(soil)), "soil_plane_p95_ms": float(np.percentile(soil, 95))}


def bench_detect(model, runs: int = 50, threads: int = 2) -> dict:
    """Detector time per frame (letterbox + ORT run + decode) on a simulated 640x480 frame."""
    from ys3am_edge.perception.detector import Detector
    from ys3am_edge.sim.render import render_frame

    det = Detector.open(model, threads=threads, require_card=False)
    rgb = render_frame(5, 0).color
    for _ in range(3):
        det(rgb)
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        det(rgb)
        t.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "input": list(det.session.input_shape)}


def bench_segment(model, boxes: int = 10, runs: int = 50, threads: int = 2) -> dict:
    """Segmenter time per spear with `boxes` spears batched in one call (crops, run, paste)."""
    from ys3am_edge.perception.segmenter import Segmenter
    from ys3am_edge.sim.render import render_frame

    seg = Segmenter.open(model, threads=threads, require_card=False)
    f = render_frame(5, 0)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(0, 560, boxes)
    y0 = rng.uniform(0, 300, boxes)
    b = np.stack([x0, y0, x0 + rng.uniform(10, 40, boxes), y0 + rng.uniform(60, 170, boxes)], axis=1)
    for _ in range(3):
        seg(f.color, b)
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        seg(f.color, b)
        t.append((time.perf_counter() - t0) * 1e3 / boxes)
    return {"median_ms_per_spear": float(np.median(t)), "p95_ms_per_spear": float(np.percentile(t, 95)),
            "boxes": boxes}


def op_time_shares(model, runs: int = 20, threads: int = 2) -> dict:
    """Share of ORT kernel time per operator type (ORT's own profiler), e.g. what the float
    HardSigmoid between DequantizeLinear/QuantizeLinear costs in an int8 graph."""
    import json as _json
    import os
    import tempfile

    import onnxruntime as ort

    from ys3am_edge.perception.postprocess import letterbox
    from ys3am_edge.sim.render import render_frame

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.enable_profiling = True
    opts.profile_file_prefix = os.path.join(tempfile.mkdtemp(), "ys3am")
    sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    size = sess.get_inputs()[0].shape[-1]
    x, _ = letterbox(render_frame(5, 0).color, int(size))
    for _ in range(runs):
        sess.run(None, {sess.get_inputs()[0].name: x})
    trace = _json.loads(open(sess.end_profiling()).read())
    by_op: dict[str, float] = {}
    for ev in trace:
        if ev.get("cat") == "Node" and ev.get("name", "").endswith("_kernel_time"):
            op = ev.get("args", {}).get("op_name", "?")
            by_op[op] = by_op.get(op, 0.0) + ev.get("dur", 0)
    total = sum(by_op.values()) or 1.0
    return {op: round(100.0 * t / total, 2) for op, t in sorted(by_op.items(), key=lambda kv: -kv[1])}


def bench_loop(frames: int = 60, max_spears: int = 10, seed: int = 3000, live_seconds: float = 0.0,
               detector: str | None = None) -> dict:
    """The harvest loop's latency from frame capture to targets sent, per stage: 640x480 simulated
    frames, the shipped int8 models (2 ORT threads each), at most `max_spears` detections per frame,
    the controller simulator on a virtual CAN bus in the same process (as in the embedded default).

    `processing`: each frame is handed to the loop the moment the previous one is done, so latency is
    the loop's own time. With `live_seconds`, also the real loop against the simulated camera at
    30 fps for that long (newest-frame hand-over: latency then includes the wait for the loop)."""
    import uuid
    from dataclasses import replace

    from firmware_bridge.client import ControllerClient
    from firmware_bridge.simulator import ControllerSimulator
    from firmware_bridge.transport import open_link
    from ys3am_edge.camera.simulated import render_pool
    from ys3am_edge.config import Config
    from ys3am_edge.geometry.stem import params_from_config
    from ys3am_edge.harvest.handeye import HandEye
    from ys3am_edge.harvest.select import SelectionRules, TargetSelector
    from ys3am_edge.runtime.bridge import client_settings, link_settings, simulator_settings, workspace
    from ys3am_edge.runtime.loop import HarvestLoop
    from ys3am_edge.runtime.perception import Perception
    from ys3am_edge.types import Frame

    cfg = Config()
    models = replace(cfg.models, max_spears=max_spears, **({"detector": detector} if detector else {}))
    cfg = replace(cfg, sim=replace(cfg.sim, seed=seed), models=models,
                  bridge=replace(cfg.bridge, can_channel=f"bench-{uuid.uuid4().hex}",
                                 simulator=replace(cfg.bridge.simulator, cycle_time_s=0.05, queue_size=64)))
    pool = render_pool(cfg, frames)
    perception = Perception.from_config(cfg.models)
    ls = link_settings(cfg.bridge)
    sim = ControllerSimulator(open_link(ls), simulator_settings(cfg.bridge)).start()
    client = ControllerClient(open_link(ls), client_settings(cfg.bridge)).start()
    client.wait_link_up(2.0)

    def new_loop(source):
        selector = TargetSelector(SelectionRules.from_config(cfg.harvest, perception.card),
                                  HandEye.from_config(cfg.hand_eye), workspace(cfg.bridge))
        return HarvestLoop(source, perception, params_from_config(cfg), selector, client)

    loop = new_loop(None)
    dets = []
    truth_spears = []
    try:
        for k, (color, depth, intr, g, truth) in enumerate(pool):
            r = loop.process(Frame(color, depth, intr, time.monotonic(), k, g))
            dets.append(r.detections)
            truth_spears.append(len(truth["spears"]))
        out = {"frames": frames, "max_spears": max_spears, "detector": cfg.models.detector,
               "processing": loop.summary(1.0),
               "detections_per_frame": {"mean": float(np.mean(dets)), "max": int(np.max(dets))},
               "spears_in_view_mean": float(np.mean(truth_spears))}
        if live_seconds:
            from ys3am_edge.camera.base import LatestFrame
            from ys3am_edge.camera.simulated import SimulatedSource

            frames_src = LatestFrame(SimulatedSource(cfg, pool=pool))
            live = new_loop(frames_src)
            t0 = time.monotonic()
            while time.monotonic() - t0 < live_seconds:
                live.step()
            out["live_30fps"] = live.summary(time.monotonic() - t0)
            frames_src.close()
    finally:
        client.close()
        sim.close()
    return out
