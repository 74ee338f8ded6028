"""`train detector --mask-assign`: a label's positive cells are the cells its polygon touches, so
that in a cluster a cell on one spear is never trained to report its neighbour's box."""

import random

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch (the `train` extra) is not installed")

from ys3am_edge.data import Instance, Sample  # noqa: E402
from ys3am_edge.train.detector import (  # noqa: E402
    TeacherLabels,
    TrainConfig,
    _load,
    build_targets,
    cell_pixels,
    label_map,
)

STRIDE = 8


def _poly(x0, y0, x1, y1, w, h):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float) / [w, h]


def _leaning_pair(size=64):
    """Two thin spears leaning into each other, their boxes overlapping: polygons as parallelograms."""
    a = np.array([[10, 60], [16, 60], [40, 4], [34, 4]], float) / size
    b = np.array([[44, 60], [50, 60], [26, 4], [20, 4]], float) / size
    return Sample(image=None, instances=[Instance(0, a), Instance(0, b)])


def test_label_map_fills_each_polygon_with_its_index():
    s = _leaning_pair()
    m = label_map(s, 64, 64)
    assert set(np.unique(m)) == {0, 1, 2}
    assert m[58, 13] == 1 and m[58, 47] == 2 and m[58, 30] == 0


def test_positive_cells_touch_their_own_spear_and_the_rest_get_no_loss():
    s = _leaning_pair()
    m = label_map(s, 64, 64)
    boxes = np.array([i.box for i in s.instances], np.float32) * 64
    plain, plain_box, _ = build_targets([boxes], 64)
    cls_t, box_t, w = build_targets([boxes], 64, idmaps=[m])
    pos = cls_t[0, 0].numpy() > 0
    counts = cell_pixels(m, boxes, STRIDE)
    for c in np.nonzero(pos)[0]:
        k = int(np.argmax(np.all(np.isclose(box_t[0, c].numpy(), boxes), axis=1)))
        assert counts[c, k] > 0, f"cell {c} is trained for box {k} but holds none of its pixels"
    # the box rule puts some positives on cells neither spear touches: those now get no loss
    off = (plain[0, 0].numpy() > 0) & (counts.max(axis=1) <= 0)
    assert off.any()
    assert (w[0, 0].numpy()[off] == 0).all() and not pos[off].any()
    # each spear keeps positives
    owners = {int(np.argmax(np.all(np.isclose(box_t[0, c].numpy(), boxes), axis=1))) for c in np.nonzero(pos)[0]}
    assert owners == {0, 1}


def test_a_label_without_a_polygon_keeps_the_box_rule():
    s = _leaning_pair()
    m = label_map(s, 64, 64)
    boxes = np.array([i.box for i in s.instances], np.float32) * 64
    pseudo = np.array([[52, 10, 60, 40]], np.float32)  # a teacher's box: no pixels in the map
    both = np.concatenate([boxes, pseudo])
    plain, _, _ = build_targets([pseudo], 64)
    cls_t, box_t, _ = build_targets([both], 64, idmaps=[m])
    mine = np.all(np.isclose(box_t[0].numpy(), pseudo[0]), axis=1) & (cls_t[0, 0].numpy() > 0)
    assert np.array_equal(mine, plain[0, 0].numpy() > 0)


def test_a_thin_spear_across_a_thick_one_keeps_a_cell():
    w = h = 64
    thick = _poly(16, 8, 48, 56, w, h)
    thin = np.array([[8, 30], [56, 30], [56, 32], [8, 32]], float) / [w, h]  # across it, 2 rows
    s = Sample(image=None, instances=[Instance(0, thick), Instance(0, thin)])
    m = label_map(s, h, w)
    boxes = np.array([i.box for i in s.instances], np.float32) * 64
    cls_t, box_t, _ = build_targets([boxes], 64, idmaps=[m])
    pos = cls_t[0, 0].numpy() > 0
    assert np.all(np.isclose(box_t[0].numpy()[pos], boxes[1]), axis=1).any()


@pytest.mark.parametrize("mosaic", [0.0, 1.0])
def test_the_map_moves_with_the_boxes_through_flips_zooms_and_mosaics(tmp_path, mosaic):
    import cv2

    from ys3am_edge.data import read_any

    d = tmp_path / "d"
    (d / "images").mkdir(parents=True)
    (d / "labels").mkdir()
    rng = np.random.default_rng(0)
    for n in range(3):
        cv2.imwrite(str(d / "images" / f"{n}.png"), rng.integers(0, 255, (120, 160, 3), np.uint8))
        lines = []
        for k in range(3):
            x0, y0 = 10 + 45 * k + 5 * n, 15 + 10 * n
            p = _poly(x0, y0, x0 + 12, y0 + 60, 160, 120)
            lines.append("0 " + " ".join(f"{v:.5f}" for v in p.reshape(-1)))
        (d / "labels" / f"{n}.txt").write_text("\n".join(lines) + "\n")
    samples = read_any(str(d)).samples
    cfg = TrainConfig(size=64, mosaic=mosaic, mask_assign=True)
    matched = total = 0
    for seed in range(20):
        x, b, *_, idm = _load(samples, 0, cfg, random.Random(seed), True, TeacherLabels())
        assert idm is not None and idm.shape == x.shape[1:]
        counts = cell_pixels(idm, b, STRIDE) if len(b) else None
        total += len(b)
        matched += 0 if counts is None else int((counts.max(axis=0) > 0).sum())
    assert total > 0 and matched >= 0.9 * total
    # without --mask-assign no map is drawn
    assert _load(samples, 0, TrainConfig(size=64, mosaic=mosaic), random.Random(0), True, TeacherLabels())[5] is None
