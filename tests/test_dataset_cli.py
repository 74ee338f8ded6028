"""Dataset files, YOLO-seg and COCO export, determinism, and the command line."""

import hashlib
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.sim.dataset import merge_polygons


def _digests(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "data.yaml"}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    base = tmp_path_factory.mktemp("sim")
    a, b = base / "a", base / "b"
    assert main(["sim", "render", "--count", "4", "--seed", "9", "--out", str(a), "--workers", "2"]) == 0
    assert main(["sim", "render", "--count", "4", "--seed", "9", "--out", str(b), "--workers", "1"]) == 0
    return a, b


def test_same_seed_same_bytes_whatever_the_workers(rendered, tmp_path):
    a, b = rendered
    da, db = _digests(a), _digests(b)
    assert len(da) == 4 * 6 + 4 * 2 + 3 and da == db
    assert main(["sim", "render", "--count", "1", "--seed", "10", "--out", str(tmp_path / "c")]) == 0
    assert _digests(tmp_path / "c")["frames/000000.color.png"] != da["frames/000000.color.png"]


def test_frame_files_read_back(rendered):
    a, _ = rendered
    truth = json.loads((a / "frames" / "000001.json").read_text())
    depth = cv2.imread(str(a / truth["files"]["depth"]), cv2.IMREAD_UNCHANGED)
    labels = cv2.imread(str(a / truth["files"]["labels"]), cv2.IMREAD_UNCHANGED)
    true = cv2.imread(str(a / truth["files"]["depth_true"]), cv2.IMREAD_UNCHANGED)
    color = cv2.imread(str(a / truth["files"]["color"]))
    assert depth.dtype == np.uint16 and labels.dtype == np.uint16 and true.dtype == np.uint16
    assert color.shape == (480, 640, 3)
    assert labels.max() <= len(truth["spears"])
    ok = (depth > 0) & (true > 0)
    assert np.median(np.abs(depth[ok] * 1e-3 - true[ok] * truth["depth_true_scale"])) < 0.003
    intr = json.loads((a / "intrinsics.json").read_text())
    assert sorted(intr) == sorted(["width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs", "depth_scale"])


def test_yolo_polygons_cover_the_masks_and_match_coco(rendered):
    a, _ = rendered
    coco = json.loads((a / "coco.json").read_text())
    assert len(coco["images"]) == 4
    n_lines = 0
    for img in coco["images"]:
        stem = img["file_name"].split("/")[1].split(".")[0]
        lines = (a / "yolo" / "labels" / f"{stem}.txt").read_text().splitlines()
        anns = [x for x in coco["annotations"] if x["image_id"] == img["id"]]
        assert len(lines) == len(anns)
        n_lines += len(lines)
        labels = cv2.imread(str(a / "frames" / f"{stem}.labels.png"), cv2.IMREAD_UNCHANGED)
        for line, ann in zip(lines, anns):
            vals = line.split()
            assert vals[0] == "0" and len(vals) % 2 == 1
            xy = np.array(vals[1:], float).reshape(-1, 2)
            assert (xy >= 0).all() and (xy <= 1).all()
            poly = np.round(xy * [img["width"], img["height"]]).astype(np.int32)
            canvas = np.zeros(labels.shape, np.uint8)
            cv2.fillPoly(canvas, [poly], 1)
            mask = labels == ann["spear_id"]
            iou = (canvas.astype(bool) & mask).sum() / (canvas.astype(bool) | mask).sum()
            assert iou > 0.6, iou
    assert n_lines == len(coco["annotations"]) > 0
    assert (a / "yolo" / "images" / "000000.png").exists()


def test_merge_polygons_bridges_pieces():
    p1 = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    p2 = np.array([[10, 0], [14, 0], [14, 4], [10, 4]], float)
    merged = merge_polygons([p1, p2])
    assert len(merged) == len(p1) + len(p2) + 2
    canvas = np.zeros((10, 20), np.uint8)
    cv2.fillPoly(canvas, [merged.astype(np.int32)], 1)
    assert canvas[2, 2] and canvas[2, 12] and not canvas[2, 7]


def test_output_folder_is_protected(rendered, tmp_path, capsys):
    a, _ = rendered
    assert main(["sim", "render", "--count", "1", "--out", str(a)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    other = tmp_path / "notours"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    assert main(["sim", "render", "--count", "1", "--out", str(other), "--overwrite"]) == 2
    assert (other / "precious.txt").read_text() == "keep me"


BAD_ARGS = [
    ["sim", "render", "--count", "0", "--out", "x"],
    ["sim", "render", "--count", "three", "--out", "x"],
    ["sim", "render", "--out", "x"],
    ["sim", "render", "--count", "2", "--out", "x", "--weather", "foggy"],
    ["sim", "render", "--count", "2", "--out", "x", "--resolution", "800x600"],
    ["sim", "render", "--count", "2", "--out", "x", "--seed", "-1"],
    ["sim", "render", "--count", "2", "--out", "x", "--workers", "999"],
    ["sim", "render", "--count", "2", "--out", "x", "--augment", "snow"],
    ["sim", "render", "--count", "2", "--out", "x", "--cut-height", "1.0"],
    ["sim", "render", "--count", "2", "--out", "x", "--config", "/nonexistent.toml"],
    ["sim", "preview", "--out", "sheet.jpg"],
    ["sim", "explode"],
    ["config", "check", "/nonexistent.toml"],
    ["frobnicate"],
]


@pytest.mark.parametrize("argv", BAD_ARGS, ids=[" ".join(a) for a in BAD_ARGS])
def test_bad_arguments_give_one_line_and_status_2(argv, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ys3am_edge", *argv], capture_output=True, text=True,
                          cwd=tmp_path, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x").exists()
