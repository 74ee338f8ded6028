"""Config validation, the shipped example, core types, progress output, augmentations."""

import io
import json
from pathlib import Path

import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.config import Config, load_config, parse_config, render_toml
from ys3am_edge.errors import UserError
from ys3am_edge.progress import Progress
from ys3am_edge.sim.augment import AUGMENTATIONS, augment
from ys3am_edge.types import Frame, Intrinsics

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("text, needle", [
    ("[sim]\nweathr = 'sunny'\n", "sim.weathr"),
    ("[sim]\nweather = 'foggy'\n", "sim.weather"),
    ("[sim]\nseed = 'one'\n", "sim.seed"),
    ("[sim]\nseed = true\n", "sim.seed"),
    ("[sim.depth]\nbaseline_m = 5.0\n", "sim.depth.baseline_m"),
    ("[harvest]\ncut_height_m = -1\n", "harvest.cut_height_m"),
    ("[sim]\naugment = ['gamma', 'snow']\n", "sim.augment"),
    ("[kamera]\nfps = 30\n", "kamera"),
    ("[camera]\nfps = 31\n", "camera.fps = 31"),
    ("[camera]\nsim_mode = 'drive'\n", "camera.sim_mode"),
    ("[camera]\nsim_speed_mps = 0.9\n", "camera.sim_speed_mps"),
    ("[geometry]\ntip_out_of_view = 'yes'\n", "geometry.tip_out_of_view"),
    ("[bridge]\ndry_run = 1\n", "bridge.dry_run"),
    ("[models]\ndetector_view_width_px = 10\n", "models.detector_view_width_px"),
    ("[models]\ndetector_view_width_px = 480.5\n", "models.detector_view_width_px"),
    ("sim = 3\n", "sim"),
    ("[sim\n", "not valid TOML"),
])
def test_bad_config_is_one_line_naming_the_key(tmp_path, capsys, text, needle):
    f = tmp_path / "c.toml"
    f.write_text(text)
    assert main(["config", "check", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_error_names_value_and_what_is_allowed():
    with pytest.raises(UserError) as e:
        parse_config({"sim": {"depth": {"baseline_m": 5.0}}})
    assert "5.0" in str(e.value) and "[0.01, 0.2]" in str(e.value)


def test_defaults_and_show_round_trip(tmp_path):
    cfg = load_config(None)
    assert cfg == Config()
    for comments in (True, False):
        f = tmp_path / "shown.toml"
        f.write_text(render_toml(cfg, comments=comments))
        assert load_config(f) == cfg
    partial = tmp_path / "partial.toml"
    partial.write_text("[harvest]\ncut_height_m = 0.03\n[sim.depth]\nmin_z_m = 0.3\n")
    c = load_config(partial)
    assert c.harvest.cut_height_m == 0.03 and c.sim.depth.min_z_m == 0.3 and c.sim.weather == "mixed"


def test_shipped_example_is_the_generated_one():
    example = ROOT / "systemd" / "ys3am-edge.toml"
    assert example.read_text() == render_toml(Config(), comments=True)
    assert load_config(example) == Config()


def test_intrinsics_json_has_exactly_the_realsense_keys(tmp_path):
    intr = Intrinsics(640, 480, 615.9, 616.1, 320.5, 243.1, "brown_conrady", (0.1, -0.2, 0.0, 0.0, 0.05))
    f = tmp_path / "i.json"
    intr.save_json(f)
    assert set(json.loads(f.read_text())) == {"width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs",
                                               "depth_scale"}
    assert Intrinsics.load_json(f) == intr
    d = intr.to_dict()
    for broken, needle in [({k: v for k, v in d.items() if k != "fx"}, "missing fx"),
                           ({**d, "skew": 0}, "unknown skew"), ({**d, "model": "fisheye"}, "model"),
                           ({**d, "coeffs": [0, 0]}, "coeffs"), ({**d, "fx": -1}, "fx")]:
        f.write_text(json.dumps(broken))
        with pytest.raises(UserError, match=needle):
            Intrinsics.load_json(f)
    f.write_text("{not json")
    with pytest.raises(UserError, match="not valid JSON"):
        Intrinsics.load_json(f)


def test_frame_checks_its_arrays():
    intr = Intrinsics(4, 3, 1.0, 1.0, 2.0, 1.5)
    Frame(np.zeros((3, 4, 3), np.uint8), np.zeros((3, 4), np.uint16), intr, 0.0, 1)
    with pytest.raises(ValueError, match="depth"):
        Frame(np.zeros((3, 4, 3), np.uint8), np.zeros((3, 4), np.float32), intr, 0.0, 1)
    with pytest.raises(ValueError, match="color"):
        Frame(np.zeros((4, 3, 3), np.uint8), np.zeros((3, 4), np.uint16), intr, 0.0, 1)


def test_progress_prints_deciles_when_not_a_terminal():
    s = io.StringIO()
    p = Progress(20, "rendering", "frames", stream=s)
    for _ in range(20):
        p.update()
    lines = s.getvalue().splitlines()
    assert 10 <= len(lines) <= 12 and lines[-1].startswith("rendering 20/20 frames")


def test_progress_past_an_estimated_total_never_shows_a_negative_eta():
    s = io.StringIO()
    p = Progress(5, "training", "steps", stream=s)
    for _ in range(8):
        p.update()
    assert "ETA -" not in s.getvalue() and s.getvalue().splitlines()[-1].endswith("ETA 0s")


def test_each_augmentation_changes_the_image_and_is_recorded():
    rng = np.random.default_rng(0)
    img = (rng.random((60, 80, 3)) * 200 + 20).astype(np.uint8)
    z = np.full((60, 80), 0.5, np.float32)
    for name in AUGMENTATIONS:
        out, applied = augment(img, z, [name], 1.0, np.random.default_rng(1))
        assert out.shape == img.shape and out.dtype == np.uint8
        assert applied[0]["name"] == name and not np.array_equal(out, img)
        again, _ = augment(img, z, [name], 1.0, np.random.default_rng(1))
        assert np.array_equal(out, again)
    out, applied = augment(img, z, list(AUGMENTATIONS), 0.0, rng)
    assert applied == [] and np.array_equal(out, img)
