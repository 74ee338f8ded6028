"""Spear detector on ONNX Runtime: letterbox, run, decode, NMS, back to image pixels.

Our own exported models and external YOLO exports (v5/v7 and v8/11 layouts) run through the same
class; the layout is recognised from the output shape. A model whose card names its classes may
have classes besides `asparagus_spear` (ours: `mother_stalk`, the field's main false alarm): the
detector returns spears only, and `detect_all` every class. Without a card every class is a spear.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ys3am_edge.perception.postprocess import decode, fit_height, letterbox
from ys3am_edge.perception.session import Session, open_session
from ys3am_edge.types import Detection

SPEAR_CLASS = "asparagus_spear"


class Detector:
    def __init__(self, session: Session, conf: float = 0.25, iou: float = 0.5):
        self.session = session
        self.size = int(session.input_shape[-1])  # input width
        # Input height: the width for square models; None where the graph's height is a free axis, and
        # each frame is letterboxed into the least multiple of 32 that holds it (`fit_height`).
        free = not isinstance(session.sess.get_inputs()[0].shape[-2], int)
        self.height = None if free else int(session.input_shape[-2])
        self.conf = conf
        self.iou = iou
        self.classes = list((session.card or {}).get("classes") or [])  # names by class id, from the card
        self.spear_classes = ({i for i, c in enumerate(self.classes) if c == SPEAR_CLASS}
                              if SPEAR_CLASS in self.classes else None)  # None: every class is a spear

    @classmethod
    def open(cls, model: Path, provider: str = "cpu", threads: int = 2, require_card: bool = True,
             conf: float = 0.25, iou: float = 0.5) -> Detector:
        return cls(open_session(model, provider, threads, require_card), conf, iou)

    def input_shape_for(self, hw: tuple[int, int]) -> tuple[int, int, int, int]:
        """The network input a frame of `hw` is letterboxed into."""
        return 1, 3, self.height or fit_height(hw, self.size), self.size

    def __call__(self, rgb: np.ndarray) -> list[Detection]:
        """The spears in an RGB frame, in image pixels."""
        return [d for d in self.detect_all(rgb) if self.is_spear(d)]

    def is_spear(self, d: Detection) -> bool:
        return self.spear_classes is None or d.class_id in self.spear_classes

    def class_name(self, d: Detection) -> str:
        return self.classes[d.class_id] if 0 <= d.class_id < len(self.classes) else f"class {d.class_id}"

    def detect_all(self, rgb: np.ndarray) -> list[Detection]:
        """Every class the model knows (spears and, for a two-class model, mother stalks)."""
        x, lb = letterbox(rgb, self.size, self.height or fit_height(rgb.shape[:2], self.size))
        out = self.session.run(x)[0]
        boxes, scores, classes = decode(out, self.conf, self.iou)
        boxes = lb.to_image(boxes)
        h, w = rgb.shape[:2]
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        return [Detection(tuple(map(float, b)), float(s), int(c)) for b, s, c in zip(boxes, scores, classes)]
