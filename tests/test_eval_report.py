"""`eval detect --report DIR` (PR plot, worst-image sheets, per-image table, report.md) and the
one-line errors of `eval detect`, on tiny datasets written in tmp_path."""

import csv
import json
import math

import cv2
import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.eval import report as rp

MODELS = rp.Path(__file__).resolve().parents[1] / "models"
DET = MODELS / "ys3am-lite0-320-int8.onnx"
SEG = MODELS / "ys3am-seg5-lite0-64-int8.onnx"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    assert main(["sim", "render", "--count", "3", "--seed", "9", "--out", str(out), "--workers", "1"]) == 0
    return out / "yolo"


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img.shape[1], img.shape[0]


def _error_lines(err):
    """stderr without the progress lines: what a person reads as the error."""
    lines = [x for x in err.strip().splitlines() if not x.startswith("eval detect ")]
    assert "Traceback" not in err
    return lines


def _sheet_height(n_tiles):
    return rp.HEADER + max(math.ceil(n_tiles / rp.COLUMNS), 1) * (rp.TILE[1] + rp.CAPTION)


def test_report_files_and_counts_agree_with_the_metrics(sim, tmp_path, capsys):
    out = tmp_path / "report" / "deeper"
    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(sim), "--model", str(DET), "--segmenter", str(SEG), "--conf", "0.4",
                 "--report", str(out), "--worst", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["images"] == 3 and res["instances"] > 0 and res["conf"] == 0.4
    assert _png_size(out / "pr.png") == rp.PR_SIZE

    with open(out / "per-image.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == res["images"]
    tot = {k: sum(int(r[k]) for r in rows) for k in ("n_gt", "n_det", "tp", "fp", "fn")}
    assert tot["n_gt"] == res["instances"]
    assert (tot["tp"], tot["fp"], tot["fn"]) == (res["tp"], res["fp"], res["fn"])
    assert tot["tp"] + tot["fp"] == tot["n_det"]
    assert res["precision"] == pytest.approx(tot["tp"] / max(tot["n_det"], 1))
    assert res["recall"] == pytest.approx(tot["tp"] / tot["n_gt"])
    for r in rows:
        assert int(r["tp"]) + int(r["fn"]) == int(r["n_gt"]) and rp.Path(r["image"]).exists()

    n_miss = sum(1 for r in rows if int(r["fn"]))
    n_fp = sum(1 for r in rows if int(r["fp"]))
    assert _png_size(out / "worst-misses.png") == (rp.COLUMNS * rp.TILE[0], _sheet_height(min(n_miss, 2)))
    assert _png_size(out / "worst-false-positives.png") == (rp.COLUMNS * rp.TILE[0], _sheet_height(min(n_fp, 2)))
    md = (out / "report.md").read_text()
    for name in ("pr.png", "worst-misses.png", "worst-false-positives.png", "per-image.csv"):
        assert f"]({name})" in md
    assert f"| {res['tp']} | {res['fp']} | {res['fn']} |" in md
    assert res["report"]["md"] == str(out / "report.md")


def test_tile_draws_boxes_labels_and_masks():
    img = np.full((120, 160, 3), 128, np.uint8)
    boxes = np.array([[10, 10, 50, 100], [90, 20, 120, 90]], float)
    gt = np.array([[12, 12, 50, 98], [130, 10, 150, 60]], float)
    masks = np.zeros((2, 120, 160), bool)
    masks[0, 20:90, 20:40] = True
    counts = {"n_gt": 2, "n_det": 2, "tp": 1, "fp": 1, "fn": 1}
    tile = rp.draw_tile(img, "x.png", boxes, np.array([0.9, 0.6]), np.array([True, False]), gt,
                        np.array([True, False]), masks, counts)
    assert tile.shape == (rp.TILE[1] + rp.CAPTION, rp.TILE[0], 3)
    area = tile[rp.CAPTION:]
    for color in (rp.DET, rp.GT, rp.MASK):
        assert (np.abs(area.astype(int) - color).sum(axis=2) < 30).sum() > 20, color
    plain = rp.draw_tile(img, "x.png", np.zeros((0, 4)), np.zeros(0), np.zeros(0, bool), np.zeros((0, 4)),
                         np.zeros(0, bool), None, {**counts, "n_gt": 0})
    assert (np.abs(plain[rp.CAPTION:].astype(int) - rp.DET).sum(axis=2) < 30).sum() == 0


def test_unwritable_report_dir_is_one_line(sim, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(sim), "--model", str(DET), "--report", str(blocker / "rep")]) == 2
    err = _error_lines(capsys.readouterr().err)
    assert len(err) == 1 and "--report" in err[0] and "cannot write" in err[0]


def test_no_readable_image_is_one_line_not_nan(tmp_path, capsys):
    ds = tmp_path / "ds"
    (ds / "images").mkdir(parents=True)
    (ds / "labels").mkdir()
    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(ds), "--model", str(DET)]) == 2
    out = capsys.readouterr()
    err = _error_lines(out.err)
    assert "nan" not in out.out and len(err) == 1 and "no images" in err[0]
    (ds / "images" / "broken.png").write_bytes(b"not a png at all")
    (ds / "labels" / "broken.txt").write_text("0 0.1 0.1 0.2 0.1 0.2 0.3\n")
    assert main(["eval", "detect", "--data", str(ds), "--model", str(DET), "--report", str(tmp_path / "r")]) == 2
    out = capsys.readouterr()
    err = _error_lines(out.err)
    assert "nan" not in out.out and len(err) == 1 and "could be read" in err[0] and "broken.png" in err[0]


def test_images_without_labels_give_no_ap_rather_than_nan(tmp_path, capsys):
    ds = tmp_path / "ds"
    (ds / "images").mkdir(parents=True)
    cv2.imwrite(str(ds / "images" / "empty.png"), np.full((96, 128, 3), 90, np.uint8))
    capsys.readouterr()
    assert main(["eval", "detect", "--data", str(ds), "--model", str(DET), "--report", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "nan" not in out and "mAP50 n/a" in out
    assert _png_size(tmp_path / "r" / "pr.png") == rp.PR_SIZE
