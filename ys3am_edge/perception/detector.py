"""Spear detector on ONNX Runtime: letterbox, run, decode, NMS, back to image pixels.

Our own exported models and external YOLO exports (v5/v7 and v8/11 layouts) run through the same
class; the layout is recognised from the output shape. A model whose card names its classes may
have classes besides `asparagus_spear` (ours: `mother_stalk`, the field's main false alarm): the
detector returns spears only, and `detect_all` every class. Without a card every class is a spear.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ys3am_edge.perception.postprocess import Tiles, decode, fit_height, letterbox, nms
from ys3am_edge.perception.session import Session, open_session
from ys3am_edge.types import Detection

SPEAR_CLASS = "asparagus_spear"


class Detector:
    def __init__(self, session: Session, conf: float = 0.25, iou: float = 0.5, view_width: int | None = None):
        self.session = session
        graph_hw = session.sess.get_inputs()[0].shape[-2:]
        # A free width (`export detector --free-width`): the whole view runs in one pass, its width the
        # view's; `size` is then the width the model was trained at: the session's stand-in for the
        # free axis (the card's input_size, else 640 as for an external YOLO export; session.py).
        self.free_width = not isinstance(graph_hw[1], int)
        self.size = int(session.input_shape[-1])
        # Input height: the width for square models; None where the graph's height is a free axis, and
        # each frame is letterboxed into the least multiple of 32 that holds it (`fit_height`).
        free = not isinstance(graph_hw[0], int)
        self.height = None if free else int(session.input_shape[-2])
        self.conf = conf
        self.iou = iou
        self.view_width: int | None = None
        self.use_view_width(view_width)
        self.classes = list((session.card or {}).get("classes") or [])  # names by class id, from the card
        self.spear_classes = ({i for i, c in enumerate(self.classes) if c == SPEAR_CLASS}
                              if SPEAR_CLASS in self.classes else None)  # None: every class is a spear

    def use_view_width(self, view_width: int | None) -> None:
        """The frame width the detector sees; at most the model's width: one letterboxed pass (None)."""
        self.view_width = view_width if view_width and view_width > self.size else None

    def use_configured_view(self, value: int | None, where: str = "detector model card") -> str:
        """The view as the runtime takes it: `value` (config or command line), else the card's
        `view_width_px`, else one pass (perception/operating.py); returns where it came from."""
        from ys3am_edge.perception.operating import resolve_view_width

        width, source = resolve_view_width(value, self.session.card, self.size, where)
        self.use_view_width(width)
        return source

    @classmethod
    def open(cls, model: Path, provider: str = "cpu", threads: int = 2, require_card: bool = True,
             conf: float = 0.25, iou: float = 0.5, view_width: int | None = None) -> Detector:
        return cls(open_session(model, provider, threads, require_card), conf, iou, view_width)

    def input_shape_for(self, hw: tuple[int, int]) -> tuple[int, int, int, int]:
        """The network input a frame of `hw` is letterboxed into (with tiles: one tile's)."""
        if self.view_width:
            t = self.tiles_for(hw)
            return 1, 3, t.height, t.width
        return 1, 3, self.height or fit_height(hw, self.size), self.size

    def tiles_for(self, hw: tuple[int, int]) -> Tiles:
        """How a frame of `hw` is tiled (only meaningful with `view_width`): tiles of the model's
        width, or for a free-width model one tile as wide as the view (one pass, no tile edges)."""
        view = self.view_width or self.size
        return Tiles.plan(hw, view, view if self.free_width else self.size, self.height)

    def __call__(self, rgb: np.ndarray) -> list[Detection]:
        """The spears in an RGB frame, in image pixels."""
        return [d for d in self.detect_all(rgb) if self.is_spear(d)]

    def is_spear(self, d: Detection) -> bool:
        return self.spear_classes is None or d.class_id in self.spear_classes

    def class_name(self, d: Detection) -> str:
        return self.classes[d.class_id] if 0 <= d.class_id < len(self.classes) else f"class {d.class_id}"

    def detect_all(self, rgb: np.ndarray) -> list[Detection]:
        """Every class the model knows (spears and, for a two-class model, mother stalks)."""
        if self.view_width:
            boxes, scores, classes = self._detect_tiles(rgb)
        else:
            x, lb = letterbox(rgb, self.size, self.height or fit_height(rgb.shape[:2], self.size))
            boxes, scores, classes = decode(self.session.run(x)[0], self.conf, self.iou)
            boxes = lb.to_image(boxes)
        h, w = rgb.shape[:2]
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        return [Detection(tuple(map(float, b)), float(s), int(c)) for b, s, c in zip(boxes, scores, classes)]

    def _detect_tiles(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Boxes (frame pixels), scores and classes over the overlapping tiles, one NMS over all."""
        tiles = self.tiles_for(rgb.shape[:2])
        got = []
        for x, (x0, y0) in tiles.inputs(rgb):
            b, s, c = decode(self.session.run(x)[0], self.conf, self.iou)
            keep = tiles.whole(b, (x0, y0))
            got.append(((b[keep] + [x0, y0, x0, y0]) / tiles.scale, s[keep], c[keep]))
        boxes, scores, classes = (np.concatenate([g[i] for g in got]) for i in range(3))
        return nms(boxes.astype(np.float64), scores, classes.astype(np.int64), self.conf, self.iou)
