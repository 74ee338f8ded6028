"""Contact sheet of simulated frames, for a person to judge whether it looks like an asparagus bed:
per frame the color image (captioned with its view: the steep arm camera or the harvester's low
camera), the D435i depth colour-mapped (black = no depth, as for the sky), and the color with the
spear instance masks, true axes, base and cut points drawn over it, and the mother stalks (the
explicit negatives) tinted magenta with their boxes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.sim.camera import project
from ys3am_edge.sim.render import RenderSettings, SimFrame, render_frame
from ys3am_edge.types import Intrinsics

TILE = (320, 240)


def colorize_depth(depth: np.ndarray, depth_scale: float, near: float = 0.2, far: float = 1.5) -> np.ndarray:
    """BGR image of depth: turbo colour map from `near` (red) to `far` (blue), black where invalid."""
    z = depth.astype(np.float32) * depth_scale
    norm = np.clip((far - z) / (far - near), 0, 1)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[depth == 0] = 0
    return img


def _palette(k: int) -> tuple[int, int, int]:
    hue = (k * 47) % 180
    c = cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(c[0]), int(c[1]), int(c[2])


def overlay_truth(frame: SimFrame) -> np.ndarray:
    """BGR color frame with instance masks, projected true axes, base and cut points."""
    bgr = cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)
    out = (bgr * 0.6).astype(np.uint8)
    labels = frame.labels
    for spear in frame.truth["spears"]:
        k = spear["id"]
        m = labels == k
        if m.any():
            col = np.array(_palette(k), np.float32)
            out[m] = (0.45 * out[m] + 0.55 * col).astype(np.uint8)
    if frame.negatives is not None:
        neg = frame.negatives > 0
        if neg.any():
            out[neg] = (0.5 * out[neg] + 0.5 * np.array([200, 0, 200], np.float32)).astype(np.uint8)
        for ng in frame.truth.get("negatives", []):
            if ng["visible_box"] and ng["visible_pixels"] >= 40:
                x0, y0, x1, y1 = (int(v) for v in ng["visible_box"])
                cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 0, 255), 1)
    intr = Intrinsics.from_dict(frame.truth["intrinsics"])
    for spear in frame.truth["spears"]:
        pts = project(np.array(spear["axis_m"]), intr)
        cv2.polylines(out, [np.round(pts * 4).astype(np.int32)], False, (0, 255, 255), 1, cv2.LINE_AA, shift=2)
        base = project(np.array([spear["base_m"]]), intr)[0]
        cut = project(np.array([spear["cut_point_m"]]), intr)[0]
        cv2.circle(out, tuple(np.round(base).astype(int)), 4, (255, 255, 0), -1 if spear["base_visible"] else 1)
        cv2.drawMarker(out, tuple(np.round(cut).astype(int)), (0, 0, 255), cv2.MARKER_TILTED_CROSS, 9, 2)
    return out


def _caption(img: np.ndarray, text: str) -> None:
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def frame_strip(frame: SimFrame) -> np.ndarray:
    """color | depth | overlay, each TILE sized, with captions."""
    color = cv2.resize(cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR), TILE, interpolation=cv2.INTER_AREA)
    depth = cv2.resize(colorize_depth(frame.depth, frame.intrinsics.depth_scale), TILE,
                       interpolation=cv2.INTER_NEAREST)
    over = cv2.resize(overlay_truth(frame), TILE, interpolation=cv2.INTER_AREA)
    n = len(frame.truth["spears"])
    where = "greenhouse" if frame.truth.get("environment", {}).get("greenhouse") else "field"
    _caption(color, f"#{frame.index} {frame.view} {frame.weather} {where}  {n} spears")
    sky = 100.0 * frame.truth.get("sky_pixels", 0) / frame.depth.size
    _caption(depth, f"depth, {100 * float((frame.depth == 0).mean()):.0f}% invalid, sky {sky:.0f}%")
    _caption(over, f"masks, axes, base o, cut x; {len(frame.truth.get('negatives', []))} stalks (magenta)")
    strip = np.hstack([color, depth, over])
    cv2.rectangle(strip, (0, 0), (strip.shape[1] - 1, strip.shape[0] - 1), (40, 40, 40), 1)
    return strip


def contact_sheet(frames: list[SimFrame], columns: int = 2) -> np.ndarray:
    strips = [frame_strip(f) for f in frames]
    blank = np.zeros_like(strips[0])
    while len(strips) % columns:
        strips.append(blank)
    rows = [np.hstack(strips[i:i + columns]) for i in range(0, len(strips), columns)]
    return np.vstack(rows)


def render_preview(out: Path, seed: int, settings: RenderSettings, count: int = 12) -> Path:
    frames = [render_frame(seed, i, settings) for i in range(count)]
    sheet = contact_sheet(frames)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise OSError(f"cannot write {out}")
    return out
