"""The field-like simulator: the harvester's low views with sky and greenhouse, mother stalks as
explicit negatives (never spears), exact truth and determinism kept, and copy-paste augmentation
of real spears onto rendered frames."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import capsule_signed_distance
from ys3am_edge.cli import main
from ys3am_edge.sim.camera import pixel_rays
from ys3am_edge.sim.render import RenderSettings, render_frame

REAL_SET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "asparagus-rgb" / "train"


@pytest.fixture(scope="module")
def low_frames():
    """Six frames of the harvester's low camera (all weathers), rendered once."""
    settings = RenderSettings(low_view_fraction=1.0)
    return [render_frame(555, i, settings) for i in range(6)]


def test_low_views_are_low_near_horizontal_and_see_the_sky(low_frames):
    for f in low_frames:
        pose = f.truth["camera_pose"]
        assert f.view == f.truth["view"] == "low"
        assert 0.2 - 1e-6 <= pose["height_m"] <= 0.5 + 1e-6
        assert 10 - 1e-3 <= pose["pitch_deg"] <= 40 + 1e-3
    # The sky (or the greenhouse film) comes into view in some of them.
    assert sum(f.truth["sky_pixels"] + f.truth["film_pixels"] for f in low_frames) > 20000


def test_sky_has_no_depth_and_no_label(low_frames):
    seen = 0
    for f in low_frames:
        sky = ~np.isfinite(f.depth_true)
        assert int(sky.sum()) == f.truth["sky_pixels"]
        assert (f.depth[sky] == 0).all()  # no depth from the sky, as a D435i gives
        assert (f.labels[sky] == 0).all() and (f.negatives[sky] == 0).all()
        seen += int(sky.sum())
    assert seen > 1000


def test_spear_depth_lies_on_the_true_surface_in_low_views(low_frames):
    checked = 0
    for f in low_frames:
        rays = pixel_rays(f.intrinsics)
        for spear in f.truth["spears"]:
            vv, uu = np.nonzero(f.labels == spear["id"])
            if len(vv) == 0:
                continue
            pts = rays[vv, uu].astype(np.float64) * f.depth_true[vv, uu][:, None].astype(np.float64)
            sd = capsule_signed_distance(pts, spear["axis_m"], spear["radius_m"])
            assert np.max(np.abs(sd)) < 2e-4, (f.index, spear["id"], float(np.max(np.abs(sd))))
            checked += len(vv)
    assert checked > 1000


def test_mother_stalks_are_explicit_negatives_never_spears(low_frames, frames):
    with_stalks = 0
    for f in [*low_frames, *frames]:
        negs = f.truth["negatives"]
        assert f.negatives is not None and f.negatives.dtype == np.uint16
        assert not ((f.negatives > 0) & (f.labels > 0)).any()  # a pixel is one or the other
        assert int(f.negatives.max()) <= len(negs)
        for k, ng in enumerate(negs, 1):
            assert ng["id"] == k and ng["kind"] == "mother_stalk"
            assert ng["visible_pixels"] == int((f.negatives == k).sum())
            assert ng["stem_visible_pixels"] <= ng["visible_pixels"]
            assert 0.5 - 1e-6 <= ng["height_m"] <= 1.9 + 1e-6
        with_stalks += any(ng["visible_pixels"] > 100 for ng in negs)
    assert with_stalks >= len(low_frames)  # frequent: most frames show one


def test_truth_describes_soil_and_environment(low_frames, frames):
    kinds = {f.truth["soil"]["kind"] for f in [*low_frames, *frames]}
    assert kinds <= {"dry", "moist"} and len(kinds) == 2
    for f in low_frames:
        env = f.truth["environment"]
        assert isinstance(env["greenhouse"], bool)
        if not env["greenhouse"]:
            assert f.truth["film_pixels"] == 0


def test_low_views_are_deterministic(low_frames):
    again = render_frame(555, 3, RenderSettings(low_view_fraction=1.0))
    f = low_frames[3]
    for a, b in ((f.color, again.color), (f.depth, again.depth), (f.labels, again.labels),
                 (f.negatives, again.negatives)):
        assert np.array_equal(a, b)
    assert json.dumps(f.truth, sort_keys=True) == json.dumps(again.truth, sort_keys=True)


def _digests(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in ("data.yaml", "manifest.json")}


@pytest.fixture(scope="module")
def low_render(tmp_path_factory):
    base = tmp_path_factory.mktemp("simlow")
    a, b = base / "a", base / "b"
    argv = ["sim", "render", "--count", "3", "--seed", "31", "--low-views", "1"]
    assert main([*argv, "--out", str(a), "--workers", "2"]) == 0
    assert main([*argv, "--out", str(b), "--workers", "1"]) == 0
    return a, b


def test_low_view_dataset_same_bytes_whatever_the_workers(low_render):
    a, b = low_render
    assert _digests(a) == _digests(b)
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["low_view_frames"] == 3 and manifest["settings"]["low_view_fraction"] == 1.0


def test_yolo_labels_hold_spears_only(low_render):
    a, _ = low_render
    for truth_path in sorted((a / "frames").glob("*.json")):
        truth = json.loads(truth_path.read_text())
        stem = truth_path.stem
        negatives = cv2.imread(str(a / truth["files"]["negatives"]), cv2.IMREAD_UNCHANGED)
        labels = cv2.imread(str(a / truth["files"]["labels"]), cv2.IMREAD_UNCHANGED)
        assert negatives.dtype == np.uint16 and negatives.max() <= len(truth["negatives"])
        lines = (a / "yolo" / "labels" / f"{stem}.txt").read_text().splitlines()
        labelled = [s for s in truth["spears"] if s["visible_fraction"] >= 1 / 3 and s["visible_pixels"] >= 40]
        assert len(lines) <= len(labelled)
        for line in lines:
            vals = line.split()
            assert vals[0] == "0"
            poly = np.round(np.array(vals[1:], float).reshape(-1, 2) * [labels.shape[1], labels.shape[0]])
            canvas = np.zeros(labels.shape, np.uint8)
            cv2.fillPoly(canvas, [poly.astype(np.int32)], 1)
            inside = canvas.astype(bool)
            # A spear's polygon covers spear pixels, not a mother stalk (a few edge pixels at most).
            assert (inside & (labels > 0)).sum() > 0.6 * inside.sum()
            assert (inside & (negatives > 0)).sum() < 0.1 * inside.sum() + 5


def _tiny_real_set(root: Path) -> Path:
    """Three 96x96 'photos' of green spears on a white backdrop, with YOLO-seg polygons."""
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        img = np.full((96, 96, 3), 235, np.uint8)
        x = 30 + 15 * k
        poly = np.array([[x - 4, 88], [x + 4, 88], [x + 3, 20], [x, 12], [x - 3, 20]], np.int32)
        cv2.fillPoly(img, [poly], (60, 150, 80))
        img = np.clip(img.astype(np.int16) + rng.integers(-4, 5, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"r{k}.jpg"), img)
        norm = poly / 96.0
        (root / "labels" / f"r{k}.txt").write_text("0 " + " ".join(f"{v:.5f}" for v in norm.reshape(-1)) + "\n")
    return root


def test_paste_puts_real_spears_into_the_labels(low_render, tmp_path):
    sim, _ = low_render
    real = _tiny_real_set(tmp_path / "real")
    out, out2 = tmp_path / "pasted", tmp_path / "pasted2"
    argv = ["sim", "paste", "--real", str(real), "--sim", str(sim), "--count", "4", "--seed", "3"]
    assert main([*argv, "--out", str(out)]) == 0
    assert main([*argv, "--out", str(out2)]) == 0
    assert _digests(out) == _digests(out2)  # deterministic
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["generator"] == "ys3am-edge sim paste" and len(manifest["images"]) == 4
    n_pasted = 0
    for rec in manifest["images"]:
        stem = Path(rec["image"]).stem
        img = cv2.imread(str(out / rec["image"]))
        lines = (out / "labels" / f"{stem}.txt").read_text().splitlines()
        pasted = [p for p in rec["pasted"] if p["labelled"]]
        # Every kept simulated spear and every visible pasted one has a label line.
        assert len(lines) == len(rec["sim_spears_kept"]) + len(pasted)
        n_pasted += len(pasted)
        for p in pasted:
            u, v = p["base_px"]
            assert 0 <= u < img.shape[1] and 0 <= v < img.shape[0]
    assert n_pasted >= 2
    # The output folder is protected like a render's.
    assert main([*argv, "--out", str(out)]) == 2


@pytest.mark.skipif(not REAL_SET.is_dir(), reason="the real data set (../shared) is not here")
def test_paste_reads_the_real_set(low_render, tmp_path):
    sim, _ = low_render
    assert main(["sim", "paste", "--real", str(REAL_SET), "--sim", str(sim), "--count", "2", "--seed", "1",
                 "--out", str(tmp_path / "p")]) == 0
    assert json.loads((tmp_path / "p" / "manifest.json").read_text())["pasted_labelled"] >= 1


def test_preview_shows_both_views(tmp_path):
    out = tmp_path / "sheet.png"
    assert main(["sim", "preview", "--out", str(out), "--seed", "555", "--low-views", "0.5"]) == 0
    sheet = cv2.imread(str(out))
    assert sheet is not None and sheet.shape[0] >= 6 * 240 and sheet.shape[1] >= 6 * 320
