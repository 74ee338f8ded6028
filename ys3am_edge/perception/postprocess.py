"""Letterbox, detector output decoding (ours and YOLO-family exports), and NMS, vectorized.

Output layouts recognised from the shape (documented in the README):
- YOLOv5 / YOLOv7: [1, N, 5 + C] rows of (cx, cy, w, h, objectness, class scores...);
- YOLOv8 / YOLO11: [1, 4 + C, N] columns of (cx, cy, w, h, class scores...);
boxes in input pixels of the letterboxed image. The two are told apart by which axis is the long
one (N anchors far outnumber the 4 + C or 5 + C channels).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ys3am_edge.errors import UserError


@dataclass(frozen=True)
class Letterbox:
    scale: float
    pad_x: float
    pad_y: float
    size: int

    def to_image(self, boxes: np.ndarray) -> np.ndarray:
        """Boxes (N,4) xyxy in letterboxed pixels -> original image pixels."""
        b = boxes.astype(np.float64).copy()
        b[:, [0, 2]] = (b[:, [0, 2]] - self.pad_x) / self.scale
        b[:, [1, 3]] = (b[:, [1, 3]] - self.pad_y) / self.scale
        return b


def fit_height(hw: tuple[int, int], size: int, multiple: int = 32) -> int:
    """The least multiple of `multiple` that holds an image of `hw` scaled to `size` wide, at most
    `size` (an image taller than wide gets the square canvas): 256 for 640 x 480 at 320."""
    h, w = hw
    return min(size, max(multiple, -(-round(h * size / w) // multiple) * multiple))


def letterbox(rgb: np.ndarray, size: int, height: int | None = None) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio into a `height` x `size` canvas (default square; grey 114
    padding, centred); returns NCHW float32 in [0, 1] and the mapping back. A 4:3 camera frame in a
    320 x 256 canvas keeps the scale of a 320 x 320 one with a fifth fewer pixels to run."""
    h, w = rgb.shape[:2]
    ch = size if height is None else int(height)
    s = min(size / w, ch / h)
    nw, nh = int(round(w * s)), int(round(h * s))
    canvas = np.full((ch, size, 3), 114, np.uint8)
    px, py = (size - nw) // 2, (ch - nh) // 2
    canvas[py:py + nh, px:px + nw] = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
    x = canvas.astype(np.float32).transpose(2, 0, 1)[None] * np.float32(1 / 255)
    return np.ascontiguousarray(x), Letterbox(s, px, py, size)


def detect_layout(out: np.ndarray) -> str:
    if out.ndim != 3 or out.shape[0] != 1:
        raise UserError(f"detector output of shape {out.shape}: expected [1, N, 5+C] (YOLOv5/v7) or "
                        "[1, 4+C, N] (YOLOv8/YOLO11)")
    return "v8" if out.shape[1] < out.shape[2] else "v5"


def decode(out: np.ndarray, conf: float = 0.25, iou: float = 0.5, max_det: int = 100
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (K,4) xyxy, scores (K,), class ids (K,) after confidence filter and per-class NMS."""
    layout = detect_layout(out)
    if layout == "v8":
        rows = out[0].T  # (N, 4 + C)
        cls_scores = rows[:, 4:]
    else:
        rows = out[0]
        cls_scores = rows[:, 5:] * rows[:, 4:5] if rows.shape[1] > 5 else rows[:, 4:5]
    if cls_scores.shape[1] == 0:
        raise UserError(f"detector output of shape {out.shape} has no class scores")
    cls = np.argmax(cls_scores, axis=1)
    score = cls_scores[np.arange(len(cls)), cls]
    keep = score >= conf
    if not keep.any():
        return np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64)
    r, score, cls = rows[keep], score[keep], cls[keep]
    cx, cy, w, h = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    # Per-class NMS in one call: offset each class's boxes far apart.
    off = (cls.astype(np.float64) * 1e4)[:, None]
    shifted = boxes + off
    idx = cv2.dnn.NMSBoxes(np.column_stack([shifted[:, :2], shifted[:, 2:] - shifted[:, :2]]).tolist(),
                           score.astype(float).tolist(), conf, iou, top_k=max_det)
    idx = np.array(idx, np.int64).reshape(-1)
    return boxes[idx], score[idx], cls[idx]
