"""The simulator's ground truth is true: geometry, depth, masks and bookkeeping agree exactly."""

import numpy as np
import pytest

from tests.conftest import capsule_signed_distance
from ys3am_edge.sim.camera import pixel_rays, project
from ys3am_edge.types import Intrinsics


def test_every_weather_renders_spears(frames):
    assert {f.weather for f in frames} == {"sunny", "cloudy", "low-light"}
    for f in frames:
        assert f.color.dtype == np.uint8 and f.color.shape == (480, 640, 3)
        assert f.depth.dtype == np.uint16 and f.depth.shape == (480, 640)
        assert f.labels.dtype == np.uint16
        assert 1 <= len(f.truth["spears"]) <= 18
        assert set(np.unique(f.labels)) <= set(range(len(f.truth["spears"]) + 1))


def test_noise_free_depth_lies_on_the_true_spear_surface(frames):
    """Deprojected noise-free depth of every spear pixel is on the surface the truth describes
    (axis polyline + radius profile), to well under a millimetre."""
    checked = 0
    for f in frames:
        rays = pixel_rays(f.intrinsics)
        for spear in f.truth["spears"]:
            vv, uu = np.nonzero(f.labels == spear["id"])
            if len(vv) == 0:
                continue
            pts = rays[vv, uu].astype(np.float64) * f.depth_true[vv, uu][:, None].astype(np.float64)
            sd = capsule_signed_distance(pts, spear["axis_m"], spear["radius_m"])
            assert np.max(np.abs(sd)) < 2e-4, (f.index, spear["id"], float(np.max(np.abs(sd))))
            checked += len(vv)
    assert checked > 5000


def test_projected_axis_is_in_the_mask_wherever_the_spear_is_visible(frames):
    """Every axis point projects into its spear's mask, unless something nearer hides it there."""
    inside = total = 0
    for f in frames:
        intr = f.intrinsics
        for spear in f.truth["spears"]:
            axis = np.array(spear["axis_m"])
            seg = np.linalg.norm(np.diff(axis, axis=0), axis=1)
            s = np.concatenate([[0], np.cumsum(seg)])
            samples = np.linspace(0.01, s[-1] - 0.008, 40)
            pts = np.stack([np.interp(samples, s, axis[:, k]) for k in range(3)], axis=1)
            uv = np.round(project(pts, intr)).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
            for (u, v), p in zip(uv[ok], pts[ok]):
                total += 1
                if f.labels[v, u] == spear["id"]:
                    inside += 1
                else:
                    # Not in the mask: a nearer surface must be in the way.
                    assert f.depth_true[v, u] < p[2], (f.index, spear["id"], u, v)
    assert total > 500 and inside / total > 0.3


def test_lengths_tips_bases_and_cut_points(frames):
    for f in frames:
        plane = np.array(f.truth["soil_plane"])
        assert abs(np.linalg.norm(plane[:3]) - 1) < 1e-5
        for spear in f.truth["spears"]:
            axis = np.array(spear["axis_m"])
            length = np.linalg.norm(np.diff(axis, axis=0), axis=1).sum()
            assert spear["length_m"] == pytest.approx(length, abs=2e-6)
            assert 0.05 - 1e-6 <= spear["length_m"] <= 0.40 + 1e-6
            assert spear["base_m"] == axis[0].tolist() and spear["tip_m"] == axis[-1].tolist()
            assert 0.004 - 1e-6 <= spear["radius_m"][0] <= 0.010 + 1e-6
            # The base sits on the soil (the ridge top plane plus its lumps and roughness).
            assert abs(plane[:3] @ axis[0] + plane[3]) < 0.02
            # The cut point is on the axis, cut_height above the base along the soil normal.
            cut = np.array(spear["cut_point_m"])
            assert (cut - axis[0]) @ plane[:3] == pytest.approx(spear["cut_height_m"], abs=1e-5)
            d = [np.linalg.norm(np.cross(cut - a, b - a)) / np.linalg.norm(b - a)
                 for a, b in zip(axis[:-1], axis[1:])]
            assert min(d) < 1e-5


def test_boxes_fractions_and_gravity(frames):
    for f in frames:
        g = np.array(f.truth["gravity"])
        n = np.array(f.truth["soil_plane"][:3])
        assert g @ n == pytest.approx(-1.0, abs=5e-6)  # level ridge top (values rounded to 1e-6)
        for spear in f.truth["spears"]:
            vis = f.labels == spear["id"]
            assert spear["visible_pixels"] == int(vis.sum())
            assert 0.0 <= spear["visible_fraction"] <= 1.0
            if spear["visible_pixels"]:
                x0, y0, x1, y1 = spear["visible_box"]
                ax0, ay0, ax1, ay1 = spear["amodal_box"]
                assert ax0 <= x0 and ay0 <= y0 and ax1 >= x1 and ay1 >= y1
                ys, xs = np.nonzero(vis)
                assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == (x0, y0, x1, y1)


def test_intrinsics_in_truth_are_the_realsense_fields(frames):
    intr = Intrinsics.from_dict(frames[0].truth["intrinsics"])
    assert intr == frames[0].intrinsics
    assert intr.model == "inverse_brown_conrady" and intr.depth_scale == 0.001


def test_depth_is_d435i_like(frames):
    """Depth close to truth where valid (within a few sigma of the D435i model), and some of each
    kind of invalid pixel."""
    from ys3am_edge.config import DepthSensorConfig
    from ys3am_edge.sim.depth_model import noise_sigma

    cfg = DepthSensorConfig()
    for f in frames:
        d = f.depth.astype(np.float64) * 0.001
        valid = (f.depth > 0) & np.isfinite(f.depth_true)
        err = d[valid] - f.depth_true[valid]
        sigma = noise_sigma(f.depth_true[valid].astype(np.float64), cfg)
        # Flying pixels are allowed to be far off; the rest is noise plus 1 mm quantisation.
        normal = np.abs(err) < 6 * sigma + 0.001
        assert normal.mean() > 0.97
        assert (f.depth == 0).mean() > 0.005
        assert (d[valid] >= cfg.min_z_m).all()
