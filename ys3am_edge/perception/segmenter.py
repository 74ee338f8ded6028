"""Box-prompted segmenter on ONNX Runtime: the paper's SAM stage sized for the edge.

Each box is grown by a margin (the card's `crop_margin`: the one the model was trained with),
cropped, resized to the model's square input and stacked with a fourth channel marking the box
inside the crop (the prompt) and, for models with five input channels, a fifth marking the *other*
boxes of the frame inside the crop (the neighbours in a cluster: what the mask must not bleed
into); all boxes of a frame go through one batched call; each mask is resized back and pasted at
full resolution.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.perception.session import Session, open_session

CROP = 48  # default crop side; a model's own input size wins at run time
MARGIN = 0.15


def crop_margin(card: dict | None) -> float:
    """The margin the model was trained with (its card's `crop_margin`; cards from before it was
    configurable: MARGIN). A value outside [0, 1] is a broken card, said in one line."""
    if not card or "crop_margin" not in card:
        return MARGIN
    m = card["crop_margin"]
    if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0.0 <= m <= 1.0:
        from ys3am_edge.errors import UserError

        raise UserError(f"segmenter model card: crop_margin {m!r} is not a fraction in [0, 1]")
    return float(m)


def _box_in_crop(box, x0, y0, sx, sy, crop) -> tuple[int, int, int, int]:
    bx0, by0 = int((box[0] - x0) * sx), int((box[1] - y0) * sy)
    bx1, by1 = int(np.ceil((box[2] - x0) * sx)), int(np.ceil((box[3] - y0) * sy))
    return max(bx0, 0), max(by0, 0), min(bx1, crop), min(by1, crop)


def crop_boxes(rgb: np.ndarray, boxes: np.ndarray, crop: int = CROP, margin: float = MARGIN,
               context: bool = False, others: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(B,4 or 5,crop,crop) float32 inputs and the (B,4) integer crop windows [x0, y0, x1, y1].
    With `context`, channel 4 marks the other boxes (`others`, default: the rest of `boxes`)."""
    h, w = rgb.shape[:2]
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    bw = np.maximum(boxes[:, 2] - boxes[:, 0], 1.0)
    bh = np.maximum(boxes[:, 3] - boxes[:, 1], 1.0)
    mx, my = np.maximum(margin * bw, 3.0), np.maximum(margin * bh, 3.0)
    win = np.stack([np.floor(boxes[:, 0] - mx), np.floor(boxes[:, 1] - my), np.ceil(boxes[:, 2] + mx),
                    np.ceil(boxes[:, 3] + my)], axis=1)
    win[:, [0, 2]] = win[:, [0, 2]].clip(0, w)
    win[:, [1, 3]] = win[:, [1, 3]].clip(0, h)
    win = win.astype(np.int64)
    x = np.zeros((len(boxes), 5 if context else 4, crop, crop), np.float32)
    for i, (x0, y0, x1, y1) in enumerate(win):
        if x1 - x0 < 1 or y1 - y0 < 1:
            continue
        patch = cv2.resize(rgb[y0:y1, x0:x1], (crop, crop), interpolation=cv2.INTER_LINEAR)
        x[i, :3] = patch.transpose(2, 0, 1) * np.float32(1 / 255)
        sx, sy = crop / (x1 - x0), crop / (y1 - y0)
        bx0, by0, bx1, by1 = _box_in_crop(boxes[i], x0, y0, sx, sy, crop)
        x[i, 3, by0:by1, bx0:bx1] = 1.0
        if context:
            rest = np.delete(boxes, i, axis=0) if others is None else np.asarray(others, float).reshape(-1, 4)
            near = rest[(rest[:, 2] > x0) & (rest[:, 0] < x1) & (rest[:, 3] > y0) & (rest[:, 1] < y1)]
            for b in near:
                ox0, oy0, ox1, oy1 = _box_in_crop(b, x0, y0, sx, sy, crop)
                x[i, 4, oy0:oy1, ox0:ox1] = 1.0
    return x, win


def window_masks(probs: np.ndarray, win: np.ndarray, thr: float = 0.5) -> list[np.ndarray]:
    """Each (crop,crop) probability map resized to its window, thresholded: one bool (h,w) mask per
    window (a 0x0 mask for an empty window). The loop works in windows: a full-image mask per spear
    costs a 640x480 pass each time it is written or searched."""
    out = []
    for i, (x0, y0, x1, y1) in enumerate(win):
        if x1 - x0 < 1 or y1 - y0 < 1:
            out.append(np.zeros((0, 0), bool))
            continue
        m = cv2.resize(probs[i].astype(np.float32), (int(x1 - x0), int(y1 - y0)), interpolation=cv2.INTER_LINEAR)
        out.append(m > thr)
    return out


class Segmenter:
    def __init__(self, session: Session):
        self.session = session
        self.crop = int(session.input_shape[-1])
        self.context = len(session.input_shape) == 4 and session.input_shape[1] == 5
        self.margin = crop_margin(session.card)

    @classmethod
    def open(cls, model: Path, provider: str = "cpu", threads: int = 2, require_card: bool = True) -> Segmenter:
        return cls(open_session(model, provider, threads, require_card))

    def __call__(self, rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Boolean masks (B,H,W) for boxes (B,4) xyxy in image pixels, one batched call: `windows`,
        each mask pasted into a full-resolution image."""
        win, masks = self.windows(rgb, boxes)
        out = np.zeros((len(masks), *rgb.shape[:2]), bool)
        for i, ((x0, y0, x1, y1), m) in enumerate(zip(win, masks)):
            if m.size:
                out[i, y0:y1, x0:x1] = m
        return out

    def windows(self, rgb: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """The masks for boxes (B,4) xyxy, each only over its crop window: windows (B,4) as x0, y0,
        x1, y1 (clipped to the image) and one bool mask per window."""
        if len(boxes) == 0:
            return np.zeros((0, 4), np.int64), []
        x, win = crop_boxes(rgb, boxes, self.crop, margin=self.margin, context=self.context)
        probs = self.session.sess.run(None, {self.session.input_name: x})[0][:, 0]
        return win, window_masks(probs, win)
