"""Dataset readers: YOLO-seg and COCO, malformed lines reported and skipped, block splits."""

import json
from pathlib import Path

import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.data import read_any, read_coco, read_yolo, split_by_blocks
from ys3am_edge.errors import UserError

REAL = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "asparagus-rgb"


def _make_yolo(root: Path, lines_per_file: dict[str, str]):
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for name, text in lines_per_file.items():
        (root / "images" / f"{name}.jpg").write_bytes(b"")
        if text is not None:
            (root / "labels" / f"{name}.txt").write_text(text)


def test_yolo_reader_reports_and_skips_bad_lines(tmp_path):
    _make_yolo(tmp_path, {
        "frame-1": "0 0.1 0.1 0.2 0.1 0.2 0.3\n0 0.5 0.5 0.1 0.4\n",  # good polygon, then a 4-number line
        "frame-2": "",  # empty: no labelled spear
        "frame-3": None,  # no label file
        "frame-4": "0 0.1 0.1 0.2\n1 0.1 0.2 0.3 0.4 0.5 0.6 0.7\nx y z\n0 0.1 0.1 0.2 0.1 1.5 0.3\n\n",
    })
    ds = read_yolo(tmp_path)
    assert len(ds.samples) == 4 and ds.n_instances == 1
    assert ds.summary()["empty_label_files"] == 2 and ds.summary()["missing_label_files"] == 1
    reasons = "\n".join(ds.problems)
    assert len(ds.problems) == 5
    assert "frame-1.txt:2" in reasons and "frame-4.txt:3: skipped: not numbers" in reasons
    assert "outside [0, 1]" in reasons and "7 coordinates" in reasons


def test_coco_reader_and_read_any(tmp_path, capsys):
    coco = {"images": [{"id": 1, "file_name": "a.png", "width": 100, "height": 50}],
            "categories": [{"id": 7, "name": "spear"}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 7, "segmentation": [[10, 10, 20, 10, 20, 40]]},
                            {"id": 2, "image_id": 9, "category_id": 7, "segmentation": [[1, 1, 2, 2, 3, 3]]},
                            {"id": 3, "image_id": 1, "category_id": 7, "segmentation": {"counts": "x"}}]}
    f = tmp_path / "c.json"
    f.write_text(json.dumps(coco))
    ds = read_coco(f)
    assert ds.n_instances == 1 and len(ds.problems) == 2
    assert np.allclose(ds.samples[0].instances[0].polygon[1], [0.2, 0.2])
    assert read_any(str(f)).n_instances == 1
    with pytest.raises(UserError):
        read_any(str(tmp_path / "nothing"))
    assert main(["data", "check", str(f)]) == 0
    assert "2 label lines skipped" in capsys.readouterr().out


def test_block_split_keeps_neighbours_together():
    from ys3am_edge.data import Sample

    samples = [Sample(Path(f"aspargus-{n}.jpg")) for n in range(1000, 1400)]
    train, val = split_by_blocks(samples, val_fraction=0.25, block=50, seed=3)
    assert len(train) + len(val) == 400 and len(val) == 100
    blocks_val = {int(s.image.stem.split("-")[1]) // 50 for s in val}
    blocks_train = {int(s.image.stem.split("-")[1]) // 50 for s in train}
    assert not blocks_val & blocks_train


@pytest.mark.skipif(not REAL.exists(), reason=f"real dataset not present at {REAL}")
def test_real_dataset_matches_its_readme():
    train, valid = read_yolo(REAL / "train"), read_yolo(REAL / "valid")
    assert len(train.samples) == 1022 and len(valid.samples) == 120
    assert train.summary()["empty_label_files"] == 126 and valid.summary()["empty_label_files"] == 16
    assert len(train.problems) == 7 and train.n_instances + 7 == 1476
    assert valid.n_instances == 167


def test_sim_output_reads_back(tmp_path):
    assert main(["sim", "render", "--count", "2", "--seed", "3", "--out", str(tmp_path / "s")]) == 0
    y = read_any(str(tmp_path / "s" / "yolo"))
    c = read_any(str(tmp_path / "s" / "coco.json"))
    assert y.n_instances == c.n_instances > 0 and not y.problems and not c.problems
