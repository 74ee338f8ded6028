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


def bench_geometry(frames: int = 20, seed: int = 2024, repeats: int = 3) -> dict:
    """Geometry time on one core (OpenCV held to one thread), true masks, simulated D435i depth.
    Frames are rendered first, untimed; every measurement is repeated `repeats` times and the
    fastest kept (this shared VM adds 10-50 % to any single run).

    - per spear (`median_ms`, `p95_ms`): `model_frame` with the soil given, divided by the frame's
      spears: what the loop pays per spear (the frame's spears share their numpy calls); median and
      p95 over spears, each counted once at its frame's figure (as the per-spear figures before);
    - per spear alone (`alone_*`): `model_stem_pixels` for each spear by itself, median and p95 over
      spears (the figure before the batching);
    - completion (`completion_*`): the depth completion the model runs, on each spear's box;
    - soil plane (`soil_plane_*`): `fit_soil` (soil points, near-spear selection, RANSAC, refit);
    - soil reuse (`soil_reuse_*`): `SoilTracker.fit` on a frame whose plane it holds: the check
      that keeps the plane (and this frame's local soil points), without the fit."""
    import cv2

    from ys3am_edge.geometry.completion import complete_at
    from ys3am_edge.geometry.frame import SoilTracker, fit_soil, model_frame, spear_pixels
    from ys3am_edge.geometry.stem import GeometryParams, model_stem_pixels
    from ys3am_edge.sim.render import RenderSettings, render_frame

    def fastest(fn, *args):
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(*args)
            best = min(best, (time.perf_counter() - t0) * 1e3)
        return best

    cv2.setNumThreads(1)
    rendered = []
    for i in range(frames):
        f = render_frame(seed, i, RenderSettings(weather=("sunny", "cloudy")[i % 2]))
        rendered.append((f.labels, f.depth.astype(np.float32) * np.float32(0.001), f.intrinsics))
    per, alone, comp, soil_t, reuse_t = [], [], [], [], []
    reused = 0
    params = GeometryParams()
    for labels, depth, intr in rendered:
        soil_t.append(fastest(fit_soil, labels, depth, intr))
        soil = fit_soil(labels, depth, intr)
        tracker = SoilTracker()
        tracker.fit(labels, depth, intr)
        reuse_t.append(fastest(tracker.fit, labels, depth, intr))
        reused += not tracker.last_refit
        spears = spear_pixels(labels)
        if not spears:
            continue
        per += [fastest(model_frame, labels, depth, intr, params, soil) / len(spears)] * len(spears)
        for k, us, vs in spears:
            alone.append(fastest(model_stem_pixels, k, us, vs, depth, intr, soil.plane, params, soil.local_points))
            x0, x1, y0, y1 = int(us.min()), int(us.max()) + 1, int(vs.min()), int(vs.max()) + 1
            flat = (vs - y0) * (x1 - x0) + (us - x0)
            roi = np.zeros((y1 - y0, x1 - x0), np.uint8)
            roi.ravel()[flat] = 1
            comp.append(fastest(complete_at, depth[y0:y1, x0:x1], roi, flat))
    return {"frames": frames, "repeats": repeats, "spears": len(alone),
            "median_ms": float(np.median(per)), "p95_ms": float(np.percentile(per, 95)),
            "alone_median_ms": float(np.median(alone)), "alone_p95_ms": float(np.percentile(alone, 95)),
            "completion_median_ms": float(np.median(comp)), "completion_p95_ms": float(np.percentile(comp, 95)),
            "soil_plane_median_ms": float(np.median(soil_t)), "soil_plane_p95_ms": float(np.percentile(soil_t, 95)),
            "soil_reuse_median_ms": float(np.median(reuse_t)), "soil_reuse_p95_ms": float(np.percentile(reuse_t, 95)),
            "soil_reused_frames": reused}


def bench_detect(model, runs: int = 50, threads: int = 2, view_width: int | None = None) -> dict:
    """Detector time per frame (letterbox or tiles + ORT runs + decode) on a simulated 640x480 frame."""
    from ys3am_edge.perception.detector import Detector
    from ys3am_edge.sim.render import render_frame

    det = Detector.open(model, threads=threads, require_card=False)
    det.use_configured_view(view_width)  # as the runtime
    rgb = render_frame(5, 0).color
    for _ in range(3):
        det(rgb)
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        det(rgb)
        t.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "input": list(det.input_shape_for(rgb.shape[:2])),
            "tiles": len(det.tiles_for(rgb.shape[:2]).origins) if det.view_width else 1,
            "view_width": det.view_width or det.size}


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

    from ys3am_edge.perception.postprocess import fit_height, letterbox
    from ys3am_edge.sim.render import render_frame

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.enable_profiling = True
    opts.profile_file_prefix = os.path.join(tempfile.mkdtemp(), "ys3am")
    sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    height, size = sess.get_inputs()[0].shape[-2:]
    rgb = render_frame(5, 0).color
    # a free height (`export detector --height fit`): the canvas the runtime gives this frame
    x, _ = letterbox(rgb, int(size), height if isinstance(height, int) else fit_height(rgb.shape[:2], int(size)))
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


def paper_model_frame(labels, depth_m, intr, params, soil=None):
    """`model_frame` with the paper's per-stem method (geometry/paper.py) in place of ours: the same
    soil plane, then each spear from its full-image mask (as the paper's method takes it)."""
    from ys3am_edge.geometry.frame import FrameGeometry, fit_soil
    from ys3am_edge.geometry.paper import model_stem_paper

    soil = soil or fit_soil(labels, depth_m, intr)
    stems = [model_stem_paper(int(k), labels == k, depth_m, intr, params) for k in np.unique(labels) if k]
    return FrameGeometry(stems, soil.plane, soil.rms_m)


class PoolSource:
    """A rendered pool as a recording-like source: `count` frames (the pool cycled), each stamped
    when it is read, then EndOfStream."""

    realtime = False

    def __init__(self, pool, count: int):
        self.pool, self.count, self.next = pool, count, 0

    def read(self):
        from ys3am_edge.camera.base import EndOfStream
        from ys3am_edge.types import Frame

        if self.next >= self.count:
            raise EndOfStream
        color, depth, intr, g, _ = self.pool[self.next % len(self.pool)]
        self.next += 1
        return Frame(color, depth, intr, time.monotonic(), self.next - 1, g)


def bench_loop(frames: int = 60, max_spears: int = 10, seed: int = 3000, live_seconds: float = 0.0,
               detector: str | None = None, paper: bool = True, base=None) -> dict:
    """The benchmark of record for the harvest loop (docs/loop-speed.md): 640x480 simulated frames of
    fixed seeds, the shipped int8 models, at most `max_spears` detections per frame, the controller
    simulator on a virtual CAN bus in this process (as in the embedded default). The loop is the
    service's own (`runtime/build.py`).

    `processing` / `processing_pipelined`: every frame of the pool, the next read when the loop is
    ready for it (without / with perception of the next frame on a second thread): latency is the
    loop's own time, fps its throughput. `paper_geometry`: the same, with the paper's geometry
    method (`geometry/paper.py`) in place of ours. With `live_seconds`: the real loop against the
    30 fps simulated camera (newest-frame hand-over), both ways: live fps, frames skipped, and
    latency including the wait for the loop. Latency is capture -> targets handed to the sender;
    `capture_to_send_ms` is capture -> the sender's thread put the target on the bus. `base`: the
    Config whose models (files, ORT threads) and run settings are measured (default: the embedded
    default); the camera, controller and seed are always the benchmark's own."""
    import uuid
    from dataclasses import replace

    from ys3am_edge.camera.base import EndOfStream
    from ys3am_edge.camera.simulated import render_pool
    from ys3am_edge.config import Config
    from ys3am_edge.runtime import build
    from ys3am_edge.runtime.perception import Perception

    cfg = base if base is not None else Config()
    models = replace(cfg.models, max_spears=max_spears, **({"detector": detector} if detector else {}))
    cfg = replace(cfg, sim=replace(cfg.sim, seed=seed), models=models,
                  bridge=replace(cfg.bridge, can_channel=f"bench-{uuid.uuid4().hex}",
                                 simulator=replace(cfg.bridge.simulator, cycle_time_s=0.05, queue_size=64)))
    pool = render_pool(cfg, frames)
    perception = Perception.from_config(cfg.models)
    sim, client = build.simulated_controller(cfg)
    build.freeze_start_up()  # as the service does before its loop

    def over_pool(pipeline: bool, geometry=None) -> tuple[dict, list]:
        loop = build.harvest_loop(cfg, PoolSource(pool, frames), perception, client, pipeline=pipeline)
        if geometry is not None:
            loop.model_frame = geometry
        dets = []
        t0 = time.monotonic()
        try:
            while True:
                r = loop.step(timeout=5.0)
                if r is not None:
                    dets.append(r.detections)
        except EndOfStream:
            pass
        elapsed = time.monotonic() - t0
        out = loop.summary(elapsed)
        loop.close()
        return out, dets

    out = {"frames": frames, "max_spears": max_spears, "detector": cfg.models.detector, "seed": seed,
           "threads": {"detector": cfg.models.detector_threads, "segmenter": cfg.models.segmenter_threads}}
    try:
        over_pool(False)  # warm-up: caches, ORT's first runs, the selector's first tracks
        out["processing"], dets = over_pool(False)
        out["processing_pipelined"], _ = over_pool(True)
        if paper:
            out["paper_geometry"], _ = over_pool(False, paper_model_frame)
            ours, theirs = out["processing"]["stage_ms"]["geometry"], out["paper_geometry"]["stage_ms"]["geometry"]
            out["paper_geometry_ratio"] = {q: round(theirs[q] / ours[q], 2) if ours[q] else None
                                           for q in ("p50", "p95")}
        out["detections_per_frame"] = {"mean": float(np.mean(dets)), "max": int(np.max(dets))}
        out["spears_in_view_mean"] = float(np.mean([len(p[4]["spears"]) for p in pool]))
        if live_seconds:
            import shutil
            import tempfile

            from ys3am_edge.camera.base import LatestFrame
            from ys3am_edge.camera.simulated import SimulatedSource
            from ys3am_edge.fieldlog import FieldLog

            for key, pipeline, logged in (("live_30fps", False, False), ("live_30fps_pipelined", True, False),
                                          ("live_30fps_logged", False, True)):
                frames_src = LatestFrame(SimulatedSource(cfg, pool=pool))
                log_dir = tempfile.mkdtemp(prefix="ys3am-bench-log-") if logged else None
                flog = FieldLog(log_dir, "all") if logged else None  # every frame's images, as `run` does
                live = build.harvest_loop(cfg, frames_src, perception, client, flog, pipeline=pipeline)
                t0 = time.monotonic()
                while time.monotonic() - t0 < live_seconds:
                    live.step()
                s = live.summary(time.monotonic() - t0)
                live.close()
                frames_src.close()
                if flog is not None:
                    flog.close(5.0)
                    s["fieldlog"] = flog.status()
                    shutil.rmtree(log_dir, ignore_errors=True)
                seen = s["frames"] + s["frames_skipped"]
                s["skipped_fraction"] = round(s["frames_skipped"] / seen, 4) if seen else None
                out[key] = s
    finally:
        client.close()
        sim.close()
    return out


LOOP_MODES = (("processing", "every frame, the next read when the loop is ready"),
              ("processing_pipelined", "the same, perception of the next frame on a second thread"),
              ("paper_geometry", "every frame, the paper's geometry method in place of ours"),
              ("live_30fps", "live, 30 fps simulated camera, newest frame"),
              ("live_30fps_pipelined", "live, 30 fps simulated camera, pipelined"),
              ("live_30fps_logged", "live, 30 fps simulated camera, field log with every frame's images"))


def loop_report(runs: list[dict], command: str) -> str:
    """docs/loop-speed.md from `bench_loop` runs: each figure as the range over the runs."""

    def rng(values, fmt="{:.1f}"):
        values = [v for v in values if v is not None]
        if not values:
            return "–"
        lo, hi = min(values), max(values)
        return fmt.format(lo) if len(values) == 1 or fmt.format(lo) == fmt.format(hi) else \
            f"{fmt.format(lo)}–{fmt.format(hi)}"

    r0 = runs[0]
    lines = ["# Loop speed: capture → targets", "",
             f"Written by `{command}` ({len(runs)} run{'s' if len(runs) > 1 else ''}; each figure is the range "
             "over the runs). The benchmark of record for issue 13: 640×480 simulated frames of fixed seed "
             f"{r0['seed']}, {r0['frames']} frames, at most {r0['max_spears']} spears per frame, the shipped "
             f"int8 models (`{r0['detector']}`; ORT threads: detector {r0['threads']['detector']}, segmenter "
             f"{r0['threads']['segmenter']}), the controller simulator on a virtual CAN bus, the service's own "
             "loop (`runtime/build.py`). Latency is capture → targets handed to the sender thread; "
             "capture → send is when the sender's thread began putting each target on the bus. "
             "Goals: p95 ≤ 33 ms; live ≥ 29.5 fps with ≤ 2 % of frames skipped.", "",
             "| mode | fps | skipped | latency p50 | p95 | p99 | capture → send p50 | p95 |",
             "|---|---|---|---|---|---|---|---|"]
    for key, title in LOOP_MODES:
        if key not in r0:
            continue
        ss = [r[key] for r in runs if key in r]
        skipped = rng([s.get("skipped_fraction") for s in ss], "{:.1%}") if key.startswith("live") else "–"
        lines.append(f"| {title} | {rng([s['fps'] for s in ss])} | {skipped} | "
                     + " | ".join(rng([s["latency_ms"][q] for s in ss]) for q in ("p50", "p95", "p99")) + " | "
                     + " | ".join(rng([s["capture_to_send_ms"][q] for s in ss]) for q in ("p50", "p95")) + " |")
    lines += ["", "Stage times, ms (p50 / p95 / p99):", "",
              "| mode | " + " | ".join(s for s in ("detect", "segment", "geometry", "select", "send")) + " |",
              "|---|---|---|---|---|---|"]
    for key, title in LOOP_MODES:
        if key not in r0:
            continue
        ss = [r[key] for r in runs if key in r]
        cells = []
        for stage in ("detect", "segment", "geometry", "select", "send"):
            cells.append(" / ".join(rng([s["stage_ms"][stage][q] for s in ss], "{:.2f}" if stage in
                                        ("select", "send") else "{:.1f}") for q in ("p50", "p95", "p99")))
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    if "paper_geometry_ratio" in r0:
        lines += ["", "The paper's geometry method against ours, on the same frames and masks (its time ÷ ours): "
                  f"p50 {rng([r['paper_geometry_ratio']['p50'] for r in runs], '{:.2f}')}×, "
                  f"p95 "
                  f"{rng([r['paper_geometry_ratio']['p95'] for r in runs], '{:.2f}')}×."]
    logged = [r["live_30fps_logged"] for r in runs
              if "live_30fps_logged" in r and r["live_30fps_logged"].get("fieldlog")]
    if logged:
        cpu = [s["fieldlog"]["writer_cpu_ms_per_frame"] for s in logged]
        mb_min = [s["fieldlog"]["bytes"] / 1e6 / (s["frames"] / s["fps"]) * 60 for s in logged if s["fps"]]
        lines += ["", f"The field log with every frame's images (as `run` writes it): writer thread CPU "
                  f"{rng(cpu)} ms per frame, {rng(mb_min, '{:.0f}')} MB per minute; its cost shows in the "
                  "logged row's fps against the row without."]
    d = [r["detections_per_frame"]["mean"] for r in runs]
    lines += ["", f"Detections per frame: mean {rng(d)}; spears in view (truth) mean "
              f"{r0['spears_in_view_mean']:.1f}.", "", LOOP_DESIGN]
    return "\n".join(lines)


LOOP_DESIGN = """## How the loop spends its time (the parts these figures measure)

- **Perception** (`runtime/loop.py: perceive`): the detector (EfficientNet-Lite0 int8, 320 px, 2 ORT
  threads) and the segmenter (one batch of crops at its input size, 64 px for the shipped
  pretrained-encoder model, 2 threads). Masks stay in their crop
  windows: the label image is written window by window and each spear's pixels are found in its
  window (a full 640x480 mask per spear cost ~0.3 ms each time it was written or searched).
- **Geometry** (`geometry/`): the soil plane (reused between frames while a check on a few
  hundred soil pixels still fits it, `[geometry] soil_reuse`), then every spear's section model.
- **Hand-over** (`runtime/sender.py`): targets go to the sender's thread; the loop never waits
  for the bus (the client's acknowledgement wait and retries took up to 150 ms on the loop's
  thread before). E-stop, link, target age and workspace are checked when a target goes out.
- **Figures** (`runtime/stats.py`): one stats object, one lock; the status line, the metrics, the
  summary and the field log read the same snapshot under the same names.
- **Pipelining** (`run.pipeline`, `runtime/pipeline.py`): perception of frame t+1 on a second thread
  while frame t is modelled. On this 2-core machine it raises live throughput a little (fewer frames
  skipped) but every stage runs slower — both halves are partly Python and hold the GIL, and ORT's
  threads and the geometry share two cores — so the latency from capture to target is worse (p95
  ~10–15 ms more). A target's age is a cut-point error on a moving machine, so the default is off;
  on a machine with more cores it may pay (run this benchmark there).
"""
