"""`ys3am-edge process`: one D435i capture (color, aligned depth, intrinsics, instance labels) to
stem models and cut points, as JSON and optionally an overlay picture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.geometry.frame import FrameGeometry, model_frame
from ys3am_edge.geometry.stem import GeometryParams
from ys3am_edge.types import Intrinsics


def _read(path: Path, what: str, flags: int) -> np.ndarray:
    if not path.exists():
        raise UserError(f"{what} {path}: no such file")
    if not path.is_file():
        raise UserError(f"{what} {path}: not a file")
    try:
        data = np.fromfile(str(path), np.uint8)
    except OSError as err:
        raise UserError(f"{what} {path}: cannot read ({err.strerror or err})") from None
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise UserError(f"{what} {path}: not a readable image")
    return img


def load_capture(color: Path, depth: Path, intrinsics: Path, labels: Path | None):
    if Path(intrinsics).exists() and not Path(intrinsics).is_file():
        raise UserError(f"--intrinsics {intrinsics}: not a file")
    try:
        intr = Intrinsics.load_json(intrinsics)
    except OSError as err:  # unreadable (permissions, I/O)
        raise UserError(f"--intrinsics {intrinsics}: cannot read ({err.strerror or err})") from None
    col = _read(color, "--color", cv2.IMREAD_COLOR)
    dep = _read(depth, "--depth", cv2.IMREAD_UNCHANGED)
    if dep.dtype != np.uint16 or dep.ndim != 2:
        raise UserError(f"--depth {depth}: expected a 16-bit single-channel PNG in depth units, got "
                        f"{dep.dtype} with shape {dep.shape}")
    lab = None
    if labels is not None:
        lab = _read(labels, "--labels", cv2.IMREAD_UNCHANGED)
        if lab.ndim != 2 or lab.dtype not in (np.uint8, np.uint16):
            raise UserError(f"--labels {labels}: expected a single-channel 8- or 16-bit instance-label PNG, got "
                            f"{lab.dtype} with shape {lab.shape}")
    size = (intr.height, intr.width)
    for name, img in (("--color", col), ("--depth", dep), ("--labels", lab)):
        if img is not None and img.shape[:2] != size:
            raise UserError(f"{name}: image is {img.shape[1]}x{img.shape[0]} but the intrinsics say "
                            f"{intr.width}x{intr.height}")
    return cv2.cvtColor(col, cv2.COLOR_BGR2RGB), dep, intr, lab


def process_capture(color: np.ndarray, depth: np.ndarray, intr: Intrinsics, labels: np.ndarray,
                    params: GeometryParams) -> FrameGeometry:
    depth_m = depth.astype(np.float32) * np.float32(intr.depth_scale)
    return model_frame(labels.astype(np.int64), depth_m, intr, params)


NOT_SPEAR_BGR = (255, 0, 255)  # magenta: what the detector saw as not a spear (a mother stalk)


def draw_overlay(color_rgb: np.ndarray, geo: FrameGeometry, intr: Intrinsics, verdicts: list | None = None,
                 not_spears: list | None = None) -> np.ndarray:
    """BGR picture: each modelled stem's sections (green), bottom (cyan; hollow when inferred), top
    (yellow), cut point (red cross). With `verdicts` (harvest/inspect.py): each detection's box with
    its score (orange: harvestable, grey: rejected, with the reason), and a legend. `not_spears`:
    (detection, class name) of the detector's other classes, thin magenta boxes."""
    from ys3am_edge.sim.camera import project

    out = cv2.cvtColor(color_rgb, cv2.COLOR_RGB2BGR)
    by_id = {v.instance.label: v for v in verdicts or []}
    for st in geo.stems:
        if not st.ok:
            continue
        v = by_id.get(st.stem_id)
        rejected = v is not None and v.reason is not None
        section_col = (150, 150, 150) if rejected else (0, 255, 0)
        for sec in st.sections:
            c = np.array(sec.center_m)
            a = np.array(sec.axis)
            side = np.cross(a, c / np.linalg.norm(c))
            side /= np.linalg.norm(side) + 1e-12
            h = 0.5 * sec.length_m * a
            r = sec.radius_m * side
            quad = np.array([c - h - r, c - h + r, c + h + r, c + h - r])
            pts = np.round(project(quad, intr) * 4).astype(np.int32)
            cv2.polylines(out, [pts], True, section_col, 1, cv2.LINE_AA, shift=2)
        for p, col in ((st.bottom_m, (255, 255, 0)), (st.top_m, (0, 255, 255))):
            q = np.round(project(np.array([p]), intr)[0]).astype(int)
            cv2.circle(out, tuple(q), 4, col, -1 if (col != (255, 255, 0) or st.base_seen) else 1)
        if not rejected:
            q = np.round(project(np.array([st.cut_point_m]), intr)[0]).astype(int)
            cv2.drawMarker(out, tuple(q), (0, 0, 255), cv2.MARKER_TILTED_CROSS, 10, 2)
            cv2.putText(out, str(st.stem_id), tuple(q + [6, 0]), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
    for d, name in not_spears or []:
        x0, y0, x1, y1 = (int(round(float(x))) for x in d.box_xyxy)
        cv2.rectangle(out, (x0, y0), (x1, y1), NOT_SPEAR_BGR, 1)
        _label(out, f"{name} {d.score:.2f}", (x0, max(y0 - 3, 10)), NOT_SPEAR_BGR)
    if verdicts is None:
        return out
    for v in verdicts:
        inst = v.instance
        if inst.detection is not None:
            box = inst.detection.box_xyxy
        elif inst.stem is not None and inst.stem.ok:
            continue  # a label image given from outside: no box to draw
        else:
            continue
        x0, y0, x1, y1 = (int(round(float(x))) for x in box)
        ok = v.reason is None
        col = (0, 165, 255) if ok else (150, 150, 150)
        cv2.rectangle(out, (x0, y0), (x1, y1), col, 1 if not ok else 2)
        text = f"{inst.label}: {inst.detection.score:.2f}" + ("" if ok else f" {v.reason.value}")
        if v.over_ripe:
            text += " over-ripe"
        _label(out, text, (x0, max(y0 - 3, 10)), col)
    _legend(out, [((0, 165, 255), "box: harvestable (score)"), ((150, 150, 150), "grey: rejected (reason)"),
                  ((0, 255, 0), "sections"), ((0, 0, 255), "cut point"), ((255, 255, 0), "base (hollow: inferred)"),
                  ((0, 255, 255), "top")] + ([(NOT_SPEAR_BGR, "not a spear")] if not_spears else []))
    return out


def _label(img: np.ndarray, text: str, org: tuple[int, int], col) -> None:
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
    x, y = org
    cv2.rectangle(img, (x, y - h - 2), (x + w + 2, y + 2), (0, 0, 0), -1)
    cv2.putText(img, text, (x + 1, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, col, 1, cv2.LINE_AA)


def _legend(img: np.ndarray, items: list) -> None:
    """A key along the bottom edge."""
    h = img.shape[0]
    x = 4
    cv2.rectangle(img, (0, h - 16), (img.shape[1], h), (0, 0, 0), -1)
    for col, text in items:
        cv2.rectangle(img, (x, h - 12), (x + 8, h - 4), col, -1)
        cv2.putText(img, text, (x + 11, h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.32, (255, 255, 255), 1, cv2.LINE_AA)
        x += 14 + cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.32, 1)[0][0] + 8
