"""`ys3am-edge logs export LOG --frames a:b --out DIR`: logged frames as the files `ys3am-edge
process` reads, plus a depth picture a person can look at.

Per frame NNNNNN: `.color.jpg` (the logged JPEG bytes as they are, no re-encoding; `.color.png` for a
lossless log), `.depth.png` (16-bit, depth units), `.intrinsics.json` (RealSense fields + depth
scale), `.labels.png` (the segmenter's instance labels, when logged: `process --labels` then
re-models exactly the logged masks), `.depth-color.png` (turbo colormap, invalid black, scale
bar), `.frame.json` (the logged stems and the targets sent from the frame).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.fieldlog.reader import logged_frames
from ys3am_edge.logs.plot import write_png


def parse_frames(spec: str) -> range:
    """'a:b' (a <= sequence < b, like a Python slice), 'a:' , ':b' or one number 'n'."""
    text = spec.strip()
    try:
        if ":" not in text:
            n = int(text)
            return range(n, n + 1)
        a, b = text.split(":", 1)
        lo = int(a) if a.strip() else 0
        hi = int(b) if b.strip() else 2**63
    except ValueError:
        raise UserError(f"--frames {spec!r}: expected a:b (sequence numbers, b excluded), a:, :b or n") from None
    if lo < 0 or hi <= lo:
        raise UserError(f"--frames {spec!r}: the range is empty (a must be >= 0 and below b)")
    return range(lo, hi)


def colorize_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """BGR picture of a depth image: near red, far blue (turbo), invalid (0) black, with the metres
    of the two ends written on a bar below."""
    valid = depth > 0
    h, w = depth.shape
    if valid.any():
        z = depth[valid].astype(np.float32) * depth_scale
        lo, hi = float(np.percentile(z, 1)), float(np.percentile(z, 99))
        hi = hi if hi > lo else lo + 1e-3
    else:
        lo, hi = 0.0, 1.0
    zm = depth.astype(np.float32) * depth_scale
    norm = np.clip((hi - zm) / (hi - lo), 0.0, 1.0)  # near = 1 (red end of turbo)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    bar_h = 28
    bar = np.full((bar_h, w, 3), 255, np.uint8)
    ramp = cv2.applyColorMap(np.linspace(255, 0, w // 2).astype(np.uint8)[None, :], cv2.COLORMAP_TURBO)
    x0 = w // 4
    bar[4:14, x0:x0 + ramp.shape[1]] = np.repeat(ramp, 10, axis=0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(bar, f"{lo:.2f} m", (max(x0 - 70, 2), 14), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, f"{hi:.2f} m", (x0 + ramp.shape[1] + 6, 14), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, f"invalid = black; {100 * valid.mean():.0f}% valid", (x0, 26), font, 0.35, (60, 60, 60), 1,
                cv2.LINE_AA)
    return np.vstack([img, bar])


def export(log, frames: range, out: Path) -> list[dict]:
    """Write the frames of `log` in `frames`; returns one entry per frame written (paths, command)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"--out {out}: cannot create it ({err.strerror or err})") from None
    done, without_images = [], []
    for lf in logged_frames(log, frames):
        if lf.color_encoded is None or lf.depth is None or lf.intrinsics is None:
            without_images.append(lf.sequence)
            continue
        stem = out / f"{lf.sequence:06d}"
        ext = "png" if lf.color_format == "png" else "jpg"
        files = {"color": Path(f"{stem}.color.{ext}"), "depth": Path(f"{stem}.depth.png"),
                 "intrinsics": Path(f"{stem}.intrinsics.json"), "depth_color": Path(f"{stem}.depth-color.png"),
                 "frame": Path(f"{stem}.frame.json")}
        try:
            files["color"].write_bytes(lf.color_encoded)
            lf.intrinsics.save_json(files["intrinsics"])
            files["frame"].write_text(json.dumps({"record": lf.record, "targets": lf.targets}, indent=1) + "\n")
        except OSError as err:
            raise UserError(f"--out {out}: cannot write ({err.strerror or err})") from None
        write_png(files["depth"], lf.depth)
        write_png(files["depth_color"], colorize_depth(lf.depth, lf.intrinsics.depth_scale))
        if lf.labels is not None:
            files["labels"] = Path(f"{stem}.labels.png")
            write_png(files["labels"], lf.labels)
        cmd = (f"ys3am-edge process --color {files['color']} --depth {files['depth']} "
               f"--intrinsics {files['intrinsics']}" + (f" --labels {files['labels']}" if "labels" in files else ""))
        done.append({"sequence": lf.sequence, "files": {k: str(v) for k, v in files.items()}, "process": cmd})
    if not done:
        where = f"frames {frames.start}:{frames.stop}" if frames.stop < 2**63 else f"frames from {frames.start}"
        extra = f" ({len(without_images)} of them logged without images)" if without_images else ""
        raise UserError(f"{log}: no logged frame with images in {where}{extra}")
    return done
