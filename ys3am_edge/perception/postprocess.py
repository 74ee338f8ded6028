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
    return to_input(canvas), Letterbox(s, px, py, size)


def to_input(canvas: np.ndarray) -> np.ndarray:
    """An HxWx3 uint8 canvas as the network's contiguous 1x3xHxW float32 input in [0, 1]."""
    return np.ascontiguousarray(canvas.astype(np.float32).transpose(2, 0, 1)[None] * np.float32(1 / 255))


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
    return nms(boxes, score, cls, conf, iou, max_det)


def nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, conf: float, iou: float, max_det: int = 100
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-class non-maximum suppression in one call (each class's boxes offset far apart), most
    confident first, at most `max_det`."""
    if not len(boxes):
        return np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64)
    shifted = boxes + (classes.astype(np.float64) * 1e4)[:, None]
    idx = cv2.dnn.NMSBoxes(np.column_stack([shifted[:, :2], shifted[:, 2:] - shifted[:, :2]]).tolist(),
                           scores.astype(float).tolist(), conf, iou, top_k=max_det)
    idx = np.array(idx, np.int64).reshape(-1)
    return boxes[idx], scores[idx], classes[idx]


def tile_origins(length: int, tile: int) -> list[int]:
    """Where tiles of `tile` pixels start to cover `length` pixels, each overlapping the next by at
    least half a tile: an object at most half a tile long lies wholly inside one of them."""
    if length <= tile:
        return [0]
    n = -(-2 * (length - tile) // tile) + 1
    return [int(round(v)) for v in np.linspace(0, length - tile, n)]


@dataclass(frozen=True)
class Tiles:
    """A frame scaled by `scale` and cut into overlapping `height` x `width` tiles at `origins` (x, y)."""

    scale: float
    width: int
    height: int
    scaled_hw: tuple[int, int]
    origins: tuple[tuple[int, int], ...]

    @classmethod
    def plan(cls, hw: tuple[int, int], view_width: int, width: int, height: int | None,
             multiple: int = 32) -> Tiles:
        """Tiles of a frame of `hw` scaled to `view_width` pixels wide, for a model `width` wide and
        `height` high (None: a free height axis, one row of tiles as high as the scaled frame)."""
        h, w = hw
        s = view_width / w
        sh, sw = max(1, int(round(h * s))), max(1, int(round(w * s)))
        th = height or -(-sh // multiple) * multiple
        return cls(s, width, th, (sh, sw),
                   tuple((x, y) for y in tile_origins(sh, th) for x in tile_origins(sw, width)))

    def inputs(self, rgb: np.ndarray):
        """Each tile as an NCHW float32 input in [0, 1] (grey 114 past the frame's edge), with its origin."""
        sh, sw = self.scaled_hw
        interp = cv2.INTER_AREA if self.scale < 1 else cv2.INTER_LINEAR
        img = cv2.resize(rgb, (sw, sh), interpolation=interp)
        for x0, y0 in self.origins:
            canvas = np.full((self.height, self.width, 3), 114, np.uint8)
            crop = img[y0:y0 + self.height, x0:x0 + self.width]
            canvas[:crop.shape[0], :crop.shape[1]] = crop
            yield to_input(canvas), (x0, y0)

    def whole(self, boxes: np.ndarray, origin: tuple[int, int], margin: float = 3.0) -> np.ndarray:
        """Which boxes (tile pixels) are not cut by a tile edge inside the frame. A cut box smaller than
        half a tile is dropped: the overlap shows that object whole in a neighbouring tile. A larger one
        may be whole nowhere, so it stays (NMS picks between the pieces)."""
        keep = np.ones(len(boxes), bool)
        for lo, start, size, full in ((0, origin[0], self.width, self.scaled_hw[1]),
                                      (1, origin[1], self.height, self.scaled_hw[0])):
            cut = np.zeros(len(boxes), bool)
            if start > 0:  # an inner edge before the tile
                cut |= boxes[:, lo] < margin
            if start + size < full:  # an inner edge after it
                cut |= boxes[:, lo + 2] > size - margin
            keep &= ~(cut & (boxes[:, lo + 2] - boxes[:, lo] < size / 2))
        return keep
