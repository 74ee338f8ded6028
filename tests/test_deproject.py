"""Deprojection agrees with librealsense itself."""

import numpy as np
import pytest

from ys3am_edge.geometry.deproject import deproject
from ys3am_edge.types import Intrinsics

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (needs libusb-1.0-0) is not importable here")

COEFFS = [(0.0, 0.0, 0.0, 0.0, 0.0), (0.12, -0.05, 0.001, 0.002, 0.01), (-0.06, 0.07, -0.0015, 0.0008, -0.02)]


@pytest.mark.parametrize("model", ["none", "brown_conrady", "inverse_brown_conrady"])
@pytest.mark.parametrize("coeffs", COEFFS)
def test_matches_rs2_deproject_pixel_to_point(model, coeffs):
    intr = Intrinsics(848, 480, 611.3, 610.9, 425.2, 239.7, model, coeffs)
    ri = rs.intrinsics()
    ri.width, ri.height, ri.fx, ri.fy, ri.ppx, ri.ppy = 848, 480, 611.3, 610.9, 425.2, 239.7
    ri.model = getattr(rs.distortion, model)
    ri.coeffs = list(coeffs)
    uu, vv = np.meshgrid(np.linspace(0, 847, 12), np.linspace(0, 479, 9))
    zz = np.linspace(0.2, 3.0, uu.size).reshape(uu.shape)
    ours = deproject(uu.ravel(), vv.ravel(), zz.ravel(), intr)
    theirs = np.array([rs.rs2_deproject_pixel_to_point(ri, [float(u), float(v)], float(z))
                       for u, v, z in zip(uu.ravel(), vv.ravel(), zz.ravel())])
    assert np.abs(ours - theirs).max() < 1e-6


def test_modified_brown_conrady_is_refused():
    intr = Intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, "modified_brown_conrady", (0.1, 0, 0, 0, 0))
    with pytest.raises(ValueError):
        deproject(np.array([1.0]), np.array([1.0]), np.array([1.0]), intr)
