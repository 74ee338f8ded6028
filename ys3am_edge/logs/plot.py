"""`ys3am-edge logs plot LOG --out DIR`: PNGs of one run — fps and latency over time, stage times,
targets over time by outcome, and a bird's-eye map of the cut points in the field frame."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.logs.chart import Chart, limits, stack
from ys3am_edge.logs.summary import collect, final_targets

OUTCOME_BGR = {"acked": (44, 160, 44), "rejected": (40, 39, 214), "gave_up": (0, 190, 230),
               "not_sent": (230, 120, 30), "target": (200, 170, 20)}
W, H = 960, 340


def _rolling_median(values: list[float], window: int = 15) -> list[float]:
    a = np.asarray(values, float)
    out = []
    for k in range(len(a)):
        seg = a[max(0, k - window + 1): k + 1]
        seg = seg[np.isfinite(seg)]
        out.append(float(np.median(seg)) if seg.size else float("nan"))
    return out


def write_png(path: Path, img: np.ndarray) -> None:
    """One picture to disk; an unwritable folder is one line, not a traceback."""
    try:
        ok = cv2.imwrite(str(path), img)
    except cv2.error:
        ok = False
    if not ok:
        raise UserError(f"--out {path.parent}: cannot write {path.name}")


def timing(frames: list[dict], t0: float) -> np.ndarray:
    t = np.array([f["capture_t"] - t0 for f in frames], float)
    lat = [float(f.get("latency_ms", float("nan"))) for f in frames]
    end = float(t.max()) if t.size else 1.0
    bins = np.arange(0.0, math.floor(end) + 1.0, 1.0)
    counts = [int(((t >= b) & (t < b + 1.0)).sum()) for b in bins]
    if len(bins) > 1:  # the last bin is partial: leave it out rather than show a false drop
        bins, counts = bins[:-1], counts[:-1]
    xl = (0.0, max(end, 1.0))
    a = Chart(W, H, "Frames processed per second (1 s bins)", "time since the first frame (s)", "fps", xl,
              limits(counts, zero=True))
    a.line(bins + 0.5, counts, "fps")
    if counts:
        a.note(f"mean {np.mean(counts):.1f} fps over {len(counts)} full seconds")
    a.legend()
    b = Chart(W, H, "Latency per frame (capture to targets handed over)", "time since the first frame (s)", "ms", xl,
              limits(lat, zero=True))
    b.dots(t, lat, "each frame", color=(200, 160, 120), radius=2)
    b.line(t, _rolling_median(lat), "median of 15", color=(40, 39, 214))
    finite = [v for v in lat if math.isfinite(v)]
    if finite:
        b.note(f"p50 {np.percentile(finite, 50):.0f} ms, p95 {np.percentile(finite, 95):.0f} ms, "
               f"max {max(finite):.0f} ms")
    b.legend()
    return stack([a.img, b.img])


def stages(frames: list[dict], t0: float) -> np.ndarray:
    t = [f["capture_t"] - t0 for f in frames]
    series = defaultdict(list)
    names = []
    for f in frames:
        for k in f.get("stage_ms") or {}:
            if k not in names:
                names.append(k)
    for f in frames:
        st = f.get("stage_ms") or {}
        for k in names:
            series[k].append(float(st.get(k, float("nan"))))
    smooth = {k: _rolling_median(v) for k, v in series.items()}
    c = Chart(W, 420, "Time per stage (median of 15 frames)", "time since the first frame (s)", "ms",
              (0.0, max(max(t, default=1.0), 1.0)), limits([v for s in smooth.values() for v in s], zero=True))
    for k in names:
        c.line(t, smooth[k], k)
    c.legend()
    return c.img


def targets_over_time(final: dict, t0: float, t_end: float) -> np.ndarray:
    by = defaultdict(list)
    for rec in final.values():
        if isinstance(rec.get("first_t"), (int, float)):
            by[str(rec.get("status"))].append(rec["first_t"] - t0)
    top = max((len(v) for v in by.values()), default=1)
    c = Chart(W, 380, "Targets over time, by what became of them", "time since the first frame (s)",
              "targets (cumulative)", (0.0, max(t_end, 1.0)), (0.0, top * 1.08 + 0.5))
    for status, ts in sorted(by.items()):
        ts = sorted(ts)
        xs, ys = [0.0], [0]
        for k, x in enumerate(ts):  # a step line: the count rises at each target
            xs += [x, x]
            ys += [k, k + 1]
        xs.append(max(t_end, ts[-1]))
        ys.append(len(ts))
        c.line(xs, ys, f"{status} ({len(ts)})", color=OUTCOME_BGR.get(status, (127, 127, 127)))
    if not by:
        c.note("no targets in this log")
    c.legend()
    return c.img


def _field(p, odo) -> tuple[float, float]:
    """Robot-frame point -> field frame with the frame's odometry (x, y, yaw); identity without."""
    if odo is None:
        return float(p[0]), float(p[1])
    x, y, yaw = odo
    c, s = math.cos(yaw), math.sin(yaw)
    return x + c * p[0] - s * p[1], y + s * p[0] + c * p[1]


def cut_map(final: dict, frames: list[dict]) -> np.ndarray:
    odo = {f["sequence"]: f.get("odometry") for f in frames if "sequence" in f}
    pts = defaultdict(list)
    for rec in final.values():
        p = rec.get("position_m")
        if not p or len(p) < 2:
            continue
        pts[str(rec.get("status"))].append(_field(p, odo.get(rec.get("frame"))))
    path = [(o[0], o[1]) for o in (f.get("odometry") for f in frames) if o]
    xs = [p[0] for v in pts.values() for p in v] + [p[0] for p in path]
    ys = [p[1] for v in pts.values() for p in v] + [p[1] for p in path]
    xl, yl = limits(xs + [0.0], 0.15), limits(ys + [0.0], 0.15)
    c = Chart(760, 620, "Cut points, bird's-eye, field frame (x along the drive, y to the left)", "x (m)", "y (m)",
              xl, yl, equal=True)
    if path:
        c.line([p[0] for p in path], [p[1] for p in path], "robot path (odometry)", color=(150, 150, 150))
    else:
        c.note("no odometry in this log: field frame = robot frame (the harvester taken as standing still)")
    c.dots([0.0], [0.0], "robot base at start", color=(0, 0, 0), radius=4, filled=False)
    # acked as dots, the other outcomes as rings of their own size: a spear tried twice shows both
    rings = {"rejected": 7, "not_sent": 10, "gave_up": 13}
    for status, p in sorted(pts.items(), key=lambda kv: kv[0] != "acked"):
        c.dots([a for a, _ in p], [b for _, b in p], f"{status} ({len(p)})",
               color=OUTCOME_BGR.get(status, (127, 127, 127)), radius=rings.get(status, 4) if status != "acked" else 4,
               filled=status == "acked")
    if not pts:
        c.note("no targets in this log")
    c.legend()
    return c.img


def plot(log, out: Path) -> list[Path]:
    c = collect(log)
    frames = sorted((f for f in c["frames"] if isinstance(f.get("capture_t"), (int, float))),
                    key=lambda f: f["capture_t"])
    if not frames:
        raise UserError(f"{log}: the log holds no frames to plot")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"--out {out}: cannot create it ({err.strerror or err})") from None
    t0 = frames[0]["capture_t"]
    t_end = frames[-1]["capture_t"] - t0
    final = final_targets(c["targets"])
    written = []
    for name, img in (("timing.png", timing(frames, t0)), ("stages.png", stages(frames, t0)),
                      ("targets.png", targets_over_time(final, t0, t_end)), ("map.png", cut_map(final, frames))):
        write_png(out / name, img)
        written.append(out / name)
    return written
