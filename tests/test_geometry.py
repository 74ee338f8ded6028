"""Stem geometry: accuracy on simulated frames, the process command, and bad input never raising."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ys3am_edge.geometry.completion import complete_depth, ip_basic_fill_in_fast
from ys3am_edge.geometry.frame import model_frame
from ys3am_edge.geometry.soil import fit_soil_plane
from ys3am_edge.geometry.stem import GeometryParams, model_stem
from ys3am_edge.harvest.gates import Reason
from ys3am_edge.types import Intrinsics

INTR = Intrinsics(640, 480, 615.9, 616.1, 320.5, 243.1, "inverse_brown_conrady")


def test_models_simulated_spears_close_to_truth(frames):
    """On the session's simulated frames, visible spears come out within a few mm of the truth."""
    errs = []
    for f in frames:
        geo = model_frame(f.labels, f.depth.astype(np.float32) * 1e-3, f.intrinsics)
        by = {s.stem_id: s for s in geo.stems}
        for sp in f.truth["spears"]:
            if sp["visible_fraction"] < 0.6 or sp["visible_pixels"] < 200 or not by[sp["id"]].ok:
                continue
            s = by[sp["id"]]
            errs.append((s.length_m - sp["length_m"], s.bottom_m[2] - sp["base_m"][2],
                         np.linalg.norm(np.array(s.cut_point_m) - sp["cut_point_m"])))
    e = np.abs(np.array(errs))
    assert len(e) >= 15
    assert np.median(e[:, 0]) < 0.006 and np.median(e[:, 1]) < 0.005 and np.median(e[:, 2]) < 0.008


def test_soil_plane_recovered(frames):
    from ys3am_edge.geometry.frame import near_spears, soil_points

    for f in frames[:3]:
        d = f.depth.astype(np.float32) * 1e-3
        plane, rms = fit_soil_plane(near_spears(soil_points(d, f.labels > 0, f.intrinsics), f.labels, d,
                                                f.intrinsics))
        true = np.array(f.truth["soil_plane"])
        assert np.degrees(np.arccos(min(1.0, abs(plane[:3] @ true[:3])))) < 3.0
        assert abs(plane[3] - true[3]) < 0.015 and rms < 0.01


def test_completion_fills_holes_inside_the_mask_only():
    depth = np.zeros((40, 40), np.float32)
    mask = np.zeros((40, 40), bool)
    mask[5:35, 15:25] = True
    depth[5:35, 15:25] = 0.5
    depth[12:20, 17:23] = 0  # a hole
    filled, n_seed = complete_depth(depth, mask)
    assert n_seed > 100
    assert np.allclose(filled[mask], 0.5) and (filled[~mask] == 0).all()
    ref = ip_basic_fill_in_fast(depth)
    assert (ref[12:20, 17:23] > 0).all()


def test_rejections_carry_reasons():
    depth = np.full((480, 640), 0.5, np.float32)
    plane = np.array([0.0, -0.5, -0.866, 0.5])
    empty = np.zeros((480, 640), bool)
    assert model_stem(1, empty, depth, INTR, plane).status == "empty_mask"
    border = empty.copy()
    border[380:480, 300:310] = True  # on the bottom edge: the base end (the soil's up is the image's up)
    assert model_stem(2, border, depth, INTR, plane).status == "touches_border"
    tip_out = empty.copy()
    tip_out[0:100, 300:310] = True  # on the top edge: only the tip is out of view
    assert model_stem(2, tip_out, depth, INTR, plane).status != "touches_border"
    assert model_stem(2, tip_out, depth, INTR, plane,
                      GeometryParams(tip_out_of_view=False)).status == "touches_border"
    ok_mask = empty.copy()
    ok_mask[100:300, 300:310] = True
    assert model_stem(3, ok_mask, np.zeros_like(depth), INTR, plane).status == "too_few_depth"
    assert model_stem(4, ok_mask, depth, INTR, None).status == "no_soil_plane"
    tiny = empty.copy()
    tiny[200:203, 300:303] = True
    assert model_stem(5, tiny, depth, INTR, plane).status == "mask_too_small"
    s = model_stem(6, ok_mask, depth, INTR, plane)
    assert not s.ok or np.all(np.isfinite(s.cut_point_m))
    j = model_stem(1, empty, depth, INTR, plane).to_json()
    assert j["cut_point_m"] is None and j["status"] == "empty_mask"
    json.dumps(j, allow_nan=False)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_random_masks_and_depths_never_raise_or_invent(seed, fill, valid_frac):
    """Random blobs, strokes and depth noise: every stem is 'ok' with a finite cut point or rejected
    with a reason; the frame never raises."""
    rng = np.random.default_rng(seed)
    H, W = 120, 160
    intr = Intrinsics(W, H, 150.0, 150.0, 80.0, 60.0)
    labels = np.zeros((H, W), np.uint16)
    for k in range(1, int(rng.integers(1, 5))):
        p0 = rng.integers(0, [W, H])
        p1 = rng.integers(0, [W, H])
        cv2.line(labels, tuple(int(x) for x in p0), tuple(int(x) for x in p1), int(k), int(rng.integers(1, 9)))
    if fill > 0.7:
        labels[rng.random((H, W)) < 0.02] = 1
    depth = (rng.uniform(0.2, 2.5, (H, W)) * (rng.random((H, W)) < valid_frac)).astype(np.float32)
    if fill < 0.2:
        depth[:] = 0
    geo = model_frame(labels, depth, intr, GeometryParams())
    for s in geo.stems:
        assert isinstance(s.status, str) and s.status
        if s.ok:
            assert np.all(np.isfinite(s.cut_point_m)) and np.isfinite(s.length_m)
        json.dumps(s.to_json(), allow_nan=False)


def _write_capture(tmp_path, frame):
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), frame.depth)
    cv2.imwrite(str(tmp_path / "l.png"), frame.labels)
    frame.intrinsics.save_json(tmp_path / "i.json")


def _run(tmp_path, *args):
    return subprocess.run([sys.executable, "-m", "ys3am_edge", "process", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)


def test_process_command_prints_the_json_contract(tmp_path, frames):
    _write_capture(tmp_path, frames[0])
    p = _run(tmp_path, "--color", "c.png", "--depth", "d.png", "--intrinsics", "i.json", "--labels", "l.png",
             "--json", "--overlay", "over.png")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert set(out) == {"stems", "soil_plane", "timing_ms", "instances", "not_spears"}
    assert out["not_spears"] == []  # a label image: no detector ran
    # a label image from outside carries no detector score: never a target
    ok_ids = {s["id"] for s in out["stems"] if s["status"] == "ok"}
    assert out["instances"] and all(i["score"] is None and i["verdict"] != "harvestable" for i in out["instances"])
    assert all(i["verdict"] == "no_detection" for i in out["instances"] if i["label"] in ok_ids)
    stem = next(s for s in out["stems"] if s["status"] == "ok")
    for key in ("id", "status", "length_m", "top_m", "bottom_m", "base_seen", "cut_point_m", "approach", "radius_m",
                "n_sections", "max_rmse_m", "sections"):
        assert key in stem
    assert {"center_m", "radius_m", "length_m"} <= set(stem["sections"][0])
    assert cv2.imread(str(tmp_path / "over.png")).shape == (480, 640, 3)


def test_process_without_labels_uses_the_shipped_models(tmp_path, frames):
    _write_capture(tmp_path, frames[2])  # a frame where the shipped detector finds spears above its threshold
    p = _run(tmp_path, "--color", "c.png", "--depth", "d.png", "--intrinsics", "i.json", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert len(out["stems"]) >= 1 and any(s["status"] == "ok" for s in out["stems"])
    assert out["soil_plane"] is not None
    inst = out["instances"]
    assert inst and all(len(i["box"]) == 4 and 0 < i["score"] <= 1 and i["mask"]["pixels"] > 0 for i in inst)
    assert {i["label"] for i in inst} >= {s["id"] for s in out["stems"]}  # one identity, detection to stem
    assert all(i["verdict"] == "harvestable" or i["verdict"] in {r.value for r in Reason} for i in inst)


@pytest.mark.parametrize("change, needle", [
    ("missing_depth", "no such file"), ("depth_8bit", "16-bit"), ("size", "intrinsics say"),
    ("nan_intrinsics", "fx"), ("missing_labels", "--labels"), ("garbage_png", "not a readable image"),
])
def test_process_bad_files_one_line_status_2(tmp_path, frames, change, needle):
    _write_capture(tmp_path, frames[0])
    args = ["--color", "c.png", "--depth", "d.png", "--intrinsics", "i.json", "--labels", "l.png"]
    if change == "missing_depth":
        (tmp_path / "d.png").unlink()
    elif change == "depth_8bit":
        cv2.imwrite(str(tmp_path / "d.png"), (frames[0].depth // 10).astype(np.uint8))
    elif change == "size":
        cv2.imwrite(str(tmp_path / "l.png"), frames[0].labels[:100])
    elif change == "nan_intrinsics":
        d = json.loads((tmp_path / "i.json").read_text())
        d["fx"] = -1.0
        (tmp_path / "i.json").write_text(json.dumps(d))
    elif change == "missing_labels":
        (tmp_path / "l.png").unlink()
    elif change == "garbage_png":
        (tmp_path / "c.png").write_bytes(b"not a png")
    p = _run(tmp_path, *args)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr


def test_a_spear_whose_tip_runs_out_of_the_image_is_modelled_from_its_visible_part():
    """Low harvester views cut the tallest (the ripe) spears at the top of the image: their base and
    cut point are in view, their length only as a lower bound."""
    from ys3am_edge.sim.render import RenderSettings
    from ys3am_edge.sim.sequence import SequenceSettings, render_sequence_frame

    f = render_sequence_frame(77, 1, 0, RenderSettings(), SequenceSettings(count=40))
    depth = f.depth.astype(np.float32) * np.float32(f.intrinsics.depth_scale)
    truth = {s["id"]: s for s in f.truth["spears"]}
    clipped = [s for s in model_frame(f.labels, depth, f.intrinsics, GeometryParams()).stems
               if s.ok and not s.tip_seen]
    assert len(clipped) >= 3
    errors = []
    for s in clipped:
        t = truth[s.stem_id]
        assert not t["tip_visible"]
        assert s.length_m < t["length_m"] + 0.01  # a lower bound
        errors.append(np.linalg.norm(np.subtract(s.cut_point_m, t["cut_point_m"])))
    assert np.median(errors) < 0.008
    off = model_frame(f.labels, depth, f.intrinsics, GeometryParams(tip_out_of_view=False)).stems
    assert {s.stem_id for s in off if s.status == "touches_border"} >= {s.stem_id for s in clipped}


def test_a_mask_that_stops_just_short_of_a_side_edge_counts_as_on_it():
    """The segmenter resolves a box's crop at 64 px, so a stalk running out of the image at the side
    can end a few pixels short of the edge: within the margin (2.5 % of the mask's longer side) it is
    on the border; the same mask further in, or with no margin, is not."""
    from ys3am_edge.geometry.stem import border_margin_px

    assert border_margin_px(0.025, 280, 90) == 7 and border_margin_px(0.025, 10, 40) == 2
    assert border_margin_px(0.0, 280, 90) == 0
    depth = np.full((480, 640), 0.5, np.float32)
    plane = np.array([0.0, -0.5, -0.866, 0.5])
    side = np.zeros((480, 640), bool)
    side[100:300, 628:636] = True  # 200 rows tall (margin 5 px), its last column 4 px from the right edge
    assert model_stem(1, side, depth, INTR, plane).status == "touches_border"
    assert model_stem(1, side, depth, INTR, plane, GeometryParams(border_margin=0.0)).status != "touches_border"
    inner = np.roll(side, -3, axis=1)  # 7 px from it
    assert model_stem(1, inner, depth, INTR, plane).status != "touches_border"
    near_top = np.zeros((480, 640), bool)
    near_top[3:200, 300:310] = True  # the tip 3 px below the top edge: treated as the tip out of view
    at_top = np.roll(near_top, -3, axis=0)
    assert model_stem(2, near_top, depth, INTR, plane).status == model_stem(2, at_top, depth, INTR, plane).status
    assert model_stem(2, near_top, depth, INTR, plane).status != "touches_border"
    near_top[470:475, 300:310] = True  # ... unless its other end is near the bottom edge too
    assert model_stem(2, near_top, depth, INTR, plane).status == "touches_border"


def test_a_seen_base_comes_from_the_soil_ray_only_where_it_agrees_with_the_axis_line(frames):
    """`base_ray_agreement_m` 0: the soil-ray base is never taken, so seen bases move and others stay."""
    moved = seen = 0
    for f in frames:
        depth = f.depth.astype(np.float32) * 1e-3
        by_default = {s.stem_id: s for s in model_frame(f.labels, depth, f.intrinsics, GeometryParams()).stems}
        line_only = model_frame(f.labels, depth, f.intrinsics, GeometryParams(base_ray_agreement_m=0.0)).stems
        for s in line_only:
            d = by_default[s.stem_id]
            if not (s.ok and d.ok):
                continue
            gap = float(np.linalg.norm(np.subtract(s.bottom_m, d.bottom_m)))
            if d.base_seen:
                seen += 1
                moved += gap > 1e-6
            else:
                assert gap < 1e-9  # an unseen base never took the ray's
    assert seen >= 5 and moved >= 1
