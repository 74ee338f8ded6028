"""The D435i depth model: noise level, occlusion band, min-Z, thin-object dropouts."""

import numpy as np

from ys3am_edge.config import DepthSensorConfig
from ys3am_edge.sim.depth_model import apply_d435i, noise_sigma, occlusion_band


def test_noise_matches_the_stereo_formula():
    cfg = DepthSensorConfig(flying_pixel_prob=0.0)
    z = np.full((240, 320), 0.8, np.float32)
    zero = np.zeros_like(z)
    depth = apply_d435i(z, zero, np.full(z.shape, -1, np.int32), np.zeros(z.shape, bool), False, 615.9, cfg,
                        np.random.default_rng(3))
    err = depth.astype(np.float64) * 0.001 - 0.8
    expected = np.sqrt(noise_sigma(0.8, cfg) ** 2 + 0.001 ** 2 / 12)  # plus 1 mm quantisation
    assert abs(err.std() - expected) / expected < 0.15
    assert abs(noise_sigma(0.5, cfg) - 0.5 ** 2 * 0.08 / (446.8 * 0.05)) < 1e-12  # ~0.9 mm at 0.5 m


def test_occlusion_band_is_left_of_a_foreground_edge_with_the_stereo_width():
    z = np.full((10, 400), 0.6, np.float32)
    z[:, 200:260] = 0.3
    band = occlusion_band(z, 615.9, 0.05)
    width = 615.9 * 0.05 * (1 / 0.3 - 1 / 0.6)  # 51.3 px
    cols = np.nonzero(band[5])[0]
    assert cols.max() == 199 and abs(len(cols) - width) <= 1.5
    assert not band[:, 200:].any()


def test_min_z_and_thin_objects_lose_depth():
    cfg = DepthSensorConfig()
    z = np.full((100, 100), 0.5, np.float32)
    z[:, :20] = 0.15  # closer than min-Z
    radius = np.zeros_like(z)
    radius[40:60, 50:52] = 0.0005  # a 1 mm wire: ~1.8 depth pixels wide
    oid = np.full(z.shape, -1, np.int32)
    depth = apply_d435i(z, radius, oid, np.zeros(z.shape, bool), False, 615.9, cfg, np.random.default_rng(0))
    assert (depth[:, :20] == 0).all()
    assert (depth[40:60, 50:52] == 0).mean() > 0.4
    assert (depth[:, 60:] > 0).all()
