"""`sim render --thin-spears P`: more spears of the radii the detector finds worst, and at 0 the
scenes of every seed stay exactly as they were."""

import json

import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.sim.scene import THIN_RADIUS_M, generate_scene


def _base_radii(seed: int, share: float) -> np.ndarray:
    scene = generate_scene(np.random.default_rng(seed), 0.02, thin_share=share)
    return np.array([float(s.radius[0]) for s in scene.spears])


def test_a_thin_share_of_one_makes_every_spear_thin_and_zero_changes_nothing():
    usual = np.concatenate([_base_radii(s, 0.0) for s in range(6)])
    thin = np.concatenate([_base_radii(s, 1.0) for s in range(6)])
    assert (usual > THIN_RADIUS_M[1] + 1e-9).mean() > 0.3  # the usual draw: many thicker spears
    assert len(thin) and (thin >= THIN_RADIUS_M[0] - 1e-9).all() and (thin <= THIN_RADIUS_M[1] + 1e-9).all()
    a = generate_scene(np.random.default_rng(3), 0.02)
    b = generate_scene(np.random.default_rng(3), 0.02, thin_share=0.0)
    assert len(a.spears) == len(b.spears) and all(np.array_equal(x.axis, y.axis) and np.array_equal(x.radius, y.radius)
                                                  for x, y in zip(a.spears, b.spears))


def test_the_cli_option_reaches_the_rendered_truth(tmp_path, capsys):
    assert main(["sim", "render", "--count", "2", "--seed", "4", "--thin-spears", "1", "--workers", "1",
                 "--out", str(tmp_path / "t")]) == 0
    for f in (tmp_path / "t" / "frames").glob("*.json"):
        spears = json.loads(f.read_text())["spears"]
        assert spears and all(np.max(s["radius_m"]) <= THIN_RADIUS_M[1] + 1e-4 for s in spears)
    with pytest.raises(SystemExit) as bad:
        main(["sim", "render", "--count", "1", "--thin-spears", "1.5", "--out", str(tmp_path / "bad")])
    assert bad.value.code == 2 and "--thin-spears: 1.5 is out of range" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()  # refused before anything is written
