"""Depth completion side by side, on simulated frames with true masks: RMSE to the noise-free depth
over the spear pixels, coverage (share of spear pixels with a value) and time.

Methods: raw depth (no completion), ours (mask-guided, per spear ROI), IP_BASIC `fill_in_fast`
reimplemented in metres (whole frame), and librealsense's `hole_filling_filter` in its three modes
(whole frame, run on real librealsense frames injected through a `software_device`).
"""

from __future__ import annotations

import time

import numpy as np

from ys3am_edge.geometry.completion import complete_depth, ip_basic_fill_in_fast
from ys3am_edge.progress import Progress
from ys3am_edge.sim.render import RenderSettings, render_frame


class RealsenseHoleFilling:
    """librealsense's hole-filling filter fed numpy depth through a software device."""

    def __init__(self, width: int, height: int, fx: float, fy: float, ppx: float, ppy: float):
        import pyrealsense2 as rs

        self.rs = rs
        self.dev = rs.software_device()
        self.sensor = self.dev.add_sensor("Depth")
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = width, height, fx, fy, ppx, ppy
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.depth, 0, 0, width, height, 30, 2
        vs.fmt, vs.intrinsics = rs.format.z16, intr
        self.profile = self.sensor.add_video_stream(vs)
        self.sensor.add_read_only_option(rs.option.depth_units, 0.001)
        self.queue = rs.frame_queue(4)
        self.sensor.open(self.profile)
        self.sensor.start(self.queue)
        self.filters = [rs.hole_filling_filter(m) for m in range(3)]
        self.n = 0
        self.width = width

    def frame(self, depth_u16: np.ndarray):
        f = self.rs.software_video_frame()
        f.pixels, f.bpp, f.stride = np.ascontiguousarray(depth_u16), 2, 2 * self.width
        self.n += 1
        f.timestamp, f.domain, f.frame_number = float(self.n), self.rs.timestamp_domain.hardware_clock, self.n
        f.profile = self.profile.as_video_stream_profile()
        self.sensor.on_video_frame(f)
        return self.queue.wait_for_frame(2000)

    def fill(self, frame, mode: int) -> np.ndarray:
        return np.asanyarray(self.filters[mode].process(frame).get_data()).astype(np.float32) * np.float32(0.001)


def run(frames: int = 20, seed: int = 7) -> dict:
    methods = ["raw", "ours", "ip_basic_fill_in_fast", "rs_hole_filling_0", "rs_hole_filling_1", "rs_hole_filling_2"]
    sq = {m: 0.0 for m in methods}
    covered = {m: 0 for m in methods}
    times = {m: [] for m in methods}
    total = 0
    rsf = None
    progress = Progress(frames, "completion comparison", "frames")
    for i in range(frames):
        f = render_frame(seed, i, RenderSettings(weather=("sunny", "cloudy")[i % 2]))
        d = f.depth.astype(np.float32) * np.float32(0.001)
        truth = f.depth_true
        if rsf is None:
            it = f.intrinsics
            try:
                rsf = RealsenseHoleFilling(it.width, it.height, it.fx, it.fy, it.ppx, it.ppy)
            except Exception as err:  # pyrealsense2 missing or unusable: report, do not fake
                rsf = False
                note = f"librealsense unavailable: {err}"
        outputs = {"raw": d}
        t0 = time.perf_counter()
        outputs["ip_basic_fill_in_fast"] = ip_basic_fill_in_fast(d)
        times["ip_basic_fill_in_fast"].append((time.perf_counter() - t0) * 1e3)
        if rsf:
            rf = rsf.frame(f.depth)
            for m in range(3):
                t0 = time.perf_counter()
                outputs[f"rs_hole_filling_{m}"] = rsf.fill(rf, m)
                times[f"rs_hole_filling_{m}"].append((time.perf_counter() - t0) * 1e3)
        ours = np.zeros_like(d)
        t0 = time.perf_counter()
        for k in range(1, int(f.labels.max()) + 1):
            vs, us = np.nonzero(f.labels == k)
            if len(us) == 0:
                continue
            y0, y1, x0, x1 = vs.min(), vs.max() + 1, us.min(), us.max() + 1
            m = f.labels[y0:y1, x0:x1] == k
            filled, _ = complete_depth(d[y0:y1, x0:x1], m)
            ours[y0:y1, x0:x1][m] = filled[m]
        times["ours"].append((time.perf_counter() - t0) * 1e3)
        outputs["ours"] = ours
        mask = f.labels > 0
        total += int(mask.sum())
        for name, out in outputs.items():
            v = out[mask]
            ok = v > 0
            covered[name] += int(ok.sum())
            sq[name] += float(np.sum((v[ok] - truth[mask][ok]) ** 2))
        progress.update()
    res = {"frames": frames, "seed": seed, "spear_pixels": total, "methods": {}}
    for m in methods:
        if covered[m] == 0:
            res["methods"][m] = {"available": False}
            continue
        res["methods"][m] = {"rmse_mm": float(np.sqrt(sq[m] / covered[m]) * 1e3),
                             "coverage_pct": 100.0 * covered[m] / total,
                             "ms_per_frame": float(np.median(times[m])) if times[m] else 0.0}
    if rsf is False:
        res["note"] = note
    return res


def report_markdown(res: dict) -> str:
    lines = [f"{res['frames']} frames (seed {res['seed']}), {res['spear_pixels']} spear pixels (true masks).", "",
             "| method | RMSE to noise-free depth in masks (mm) | coverage of mask pixels | time per frame (ms) |",
             "|---|---|---|---|"]
    for m, r in res["methods"].items():
        if not r.get("available", True):
            lines.append(f"| {m} | not available | | |")
            continue
        lines.append(f"| {m} | {r['rmse_mm']:.2f} | {r['coverage_pct']:.1f} % | {r['ms_per_frame']:.2f} |")
    if "note" in res:
        lines += ["", res["note"]]
    return "\n".join(lines) + "\n"
