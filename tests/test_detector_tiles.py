"""The detector's tiled view (`models.detector_view_width_px`): the frame scaled to a width above the
model's input and covered by overlapping tiles, one NMS over all of them."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.test_perception import _boxes_v8, _constant_model
from ys3am_edge.config import ModelsConfig
from ys3am_edge.eval.detect import iou_matrix
from ys3am_edge.perception.detector import Detector
from ys3am_edge.perception.postprocess import Tiles, tile_origins
from ys3am_edge.runtime.perception import Perception
from ys3am_edge.sim.render import render_frame

SHIPPED = "models/ys3am-lite0-320-int8.onnx"


@pytest.mark.parametrize("length,tile", [(480, 320), (481, 320), (640, 320), (1000, 320), (96, 64), (320, 320)])
def test_tile_origins_cover_the_frame_each_overlapping_the_next_by_half_a_tile(length, tile):
    xs = tile_origins(length, tile)
    assert xs[0] == 0 and xs[-1] + tile == length
    assert all(0 < b - a <= tile / 2 for a, b in zip(xs, xs[1:]))
    assert tile_origins(tile - 5, tile) == [0]


def test_a_small_box_cut_by_an_inner_tile_edge_is_dropped_and_one_at_the_frame_edge_kept():
    t = Tiles.plan((480, 640), 480, 320, None)
    assert t.scale == 0.75 and t.scaled_hw == (360, 480) and t.height == 384
    assert t.origins == ((0, 0), (160, 0))
    boxes = np.array([[0.0, 10, 20, 100],  # at the frame's left edge: whole
                      [300, 10, 319, 100],  # cut by the first tile's right edge, inside the frame
                      [100, 10, 319, 100]], float)  # cut, but wider than half a tile: kept
    assert tiles_whole(t, boxes, (0, 0)) == [True, False, True]
    right = np.array([[1.0, 10, 20, 100], [300, 10, 319.5, 100]])  # the second tile ends at the frame's edge
    assert tiles_whole(t, right, (160, 0)) == [False, True]


def tiles_whole(t: Tiles, boxes: np.ndarray, origin) -> list[bool]:
    return [bool(v) for v in t.whole(boxes, origin)]


def test_each_tile_s_boxes_come_back_in_frame_pixels(tmp_path):
    """A model whose output is the same two boxes on every input: each 64-wide tile of a 96-wide frame
    (origins 0 and 32) reports them at its own place, and the frame's height clips them."""
    model = _constant_model(tmp_path / "det.onnx", _boxes_v8(), size=64, shape=[1, 3, "height", 64])
    det = Detector.open(model, conf=0.25, view_width=96)
    assert det.tiles_for((48, 96)).origins == ((0, 0), (32, 0)) and det.input_shape_for((48, 96)) == (1, 3, 64, 64)
    got = sorted(tuple(round(v, 3) for v in d.box_xyxy) for d in det(np.zeros((48, 96, 3), np.uint8)))
    assert got == [(16, 10, 24, 48), (47, 10, 53, 30), (48, 10, 56, 48), (79, 10, 85, 30)]
    half = Detector.open(model, conf=0.25, view_width=192)  # scale 2: tile pixels are half frame pixels
    tiles = half.tiles_for((48, 96))
    assert tiles.scale == 2.0 and all(y == 0 for _, y in tiles.origins)
    boxes = np.array([d.box_xyxy for d in half(np.zeros((48, 96, 3), np.uint8))])
    assert len(boxes) and np.allclose(np.sort(boxes[:, 2] - boxes[:, 0])[:2], [3, 3])  # 6 tile px wide


def test_a_view_no_wider_than_the_model_is_the_single_pass():
    rgb = render_frame(5, 0).color
    one = Detector.open(SHIPPED, conf=0.3)
    same = Detector.open(SHIPPED, conf=0.3, view_width=320)
    assert same.view_width is None
    assert [d.box_xyxy for d in one(rgb)] == [d.box_xyxy for d in same(rgb)]


def test_the_tiled_view_gives_one_box_per_spear_inside_the_frame_and_keeps_the_sure_ones():
    """On a simulated frame: no two boxes of the tiled view overlap beyond the NMS IoU, all lie in the
    frame, and every spear the single pass finds surely (score >= 0.7) is boxed again (IoU >= 0.3: at
    1.5x the scale a box may end elsewhere on the spear, or split one that held two; a box mapped back
    with a wrong offset or scale overlaps nothing)."""
    rgb = render_frame(6, 0).color  # at least three spears the single pass scores 0.7 or more
    h, w = rgb.shape[:2]
    tiled = Detector.open(SHIPPED, conf=0.3, view_width=480)
    boxes = np.array([d.box_xyxy for d in tiled(rgb)]).reshape(-1, 4)
    assert len(boxes)
    iou = iou_matrix(boxes, boxes)
    np.fill_diagonal(iou, 0)
    assert iou.max() <= tiled.iou + 1e-6
    assert (boxes[:, [0, 2]] >= 0).all() and (boxes[:, [0, 2]] <= w).all()
    assert (boxes[:, [1, 3]] >= 0).all() and (boxes[:, [1, 3]] <= h).all()
    sure = np.array([d.box_xyxy for d in Detector.open(SHIPPED, conf=0.7)(rgb)]).reshape(-1, 4)
    assert len(sure) >= 3 and (iou_matrix(sure, boxes).max(axis=1) >= 0.3).all()


def _card_variant(tmp_path, **changes):
    """The shipped detector beside a copy of its card with `changes` (None: the key removed)."""
    import json
    import shutil

    onnx = tmp_path / "det.onnx"
    shutil.copy(SHIPPED, onnx)
    card = json.loads(open(SHIPPED.replace(".onnx", ".json")).read())
    for k, v in changes.items():
        card.pop(k, None) if v is None else card.__setitem__(k, v)
    (tmp_path / "det.json").write_text(json.dumps(card))
    return str(onnx)


def test_the_view_width_comes_from_the_config_else_the_card_else_one_pass(tmp_path):
    """`models.detector_view_width_px` set: it wins. Not set: the card's `view_width_px`, the view the
    detector was trained for. A card without one: the model's width, one letterboxed pass."""
    from ys3am_edge.config import HarvestConfig
    from ys3am_edge.errors import UserError
    from ys3am_edge.perception.operating import effective_thresholds

    p = Perception.from_config(ModelsConfig(detector_view_width_px=480))
    assert p.detector.view_width == 480 and len(p.detector.tiles_for((480, 640)).origins) == 2
    trained = _card_variant(tmp_path, view_width_px=560)
    assert Perception.from_config(ModelsConfig(detector=trained)).detector.view_width == 560
    single = ModelsConfig(detector=trained, detector_view_width_px=320)
    assert Perception.from_config(single).detector.view_width is None
    (tmp_path / "b").mkdir()
    plain = _card_variant(tmp_path / "b", view_width_px=None)
    assert Perception.from_config(ModelsConfig(detector=plain)).detector.view_width is None
    import json

    card = json.loads((tmp_path / "det.json").read_text())
    eff = effective_thresholds(ModelsConfig(), HarvestConfig(), card)["models.detector_view_width_px"]
    assert eff["value"] == 560 and "view_width_px" in eff["source"]
    (tmp_path / "c").mkdir()
    bad = _card_variant(tmp_path / "c", view_width_px="wide")
    with pytest.raises(UserError, match="view_width_px"):
        Perception.from_config(ModelsConfig(detector=bad))


@pytest.mark.parametrize("cmd", [["eval", "detect", "--data", "x", "--view-width", "0"],
                                 ["bench", "detect", "--model", "m.onnx", "--view-width", "wide"],
                                 ["models", "threshold", "--model", "m.onnx", "--data", "x", "--view-width", "5"]])
def test_a_bad_view_width_on_the_command_line_is_one_line(cmd):
    r = subprocess.run([sys.executable, "-m", "ys3am_edge", *cmd], capture_output=True, text=True)
    last = r.stderr.strip().splitlines()[-1]  # argparse: the usage line, then the error naming the option
    assert r.returncode == 2 and "argument --view-width" in last and "Traceback" not in r.stderr


def test_a_free_width_model_runs_the_view_in_one_pass_at_its_cards_width_else_640(tmp_path):
    model = _constant_model(tmp_path / "fw.onnx", _boxes_v8(), size=64, shape=[1, 3, "height", "width"])
    det = Detector.open(model, conf=0.25, view_width=96)
    assert det.free_width and det.size == 64 and det.view_width == 96
    assert det.tiles_for((48, 96)).origins == ((0, 0),) and det.input_shape_for((48, 96)) == (1, 3, 64, 96)
    got = sorted(tuple(round(v, 3) for v in d.box_xyxy) for d in det(np.zeros((48, 96, 3), np.uint8)))
    assert got == [(16, 10, 24, 48), (47, 10, 53, 30)]  # one pass: each box once, no tile origin added
    model.with_suffix(".json").unlink()  # an external export without a card: 640, as before
    bare = Detector.open(model, conf=0.25, require_card=False)
    assert bare.free_width and bare.size == 640 and bare.input_shape_for((480, 640)) == (1, 3, 480, 640)
