"""The model contract (issue 11 item 4): a model that does not fit its role is one line at load, in
`run` and in `doctor`; doctor loads and runs each model and refuses the placeholder hand-eye for a
real controller."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from ys3am_edge.cli import main
from ys3am_edge.errors import UserError
from ys3am_edge.perception.session import open_session, sha256_of

MODELS = Path(__file__).resolve().parents[1] / "models"
DET, SEG = MODELS / "ys3am-lite0-320-int8.onnx", MODELS / "ys3am-seg5-lite0-64-int8.onnx"


def _copy(model: Path, tmp_path: Path, **card_changes) -> Path:
    dst = tmp_path / model.name
    shutil.copy(model, dst)
    card = json.loads(model.with_suffix(".json").read_text())
    card.update(card_changes)
    dst.with_suffix(".json").write_text(json.dumps(card))
    return dst


def test_the_shipped_models_fit_their_roles():
    assert open_session(DET, role="detector").input_shape == (1, 3, 320, 320)  # warm-up: square
    assert open_session(SEG, role="segmenter").input_shape[1] == 5  # RGB, box prompt, the other boxes


@pytest.mark.parametrize("model, role, needle", [(SEG, "detector", "is not [N, 3, H, W]"),
                                                 (DET, "segmenter", "is not [N, 4 or 5, H, W]")])
def test_a_model_in_the_wrong_role_is_one_line(model, role, needle):
    with pytest.raises(UserError, match="not usable as the " + role) as err:
        open_session(model, role=role)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_the_card_role_and_input_size_are_checked_against_the_graph(tmp_path):
    with pytest.raises(UserError, match="its card says role 'segmenter'"):
        open_session(_copy(DET, tmp_path, role="segmenter"), role="detector")
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(UserError, match="does not match the card's input_size 640"):
        open_session(_copy(DET, other, input_size=640), role="detector")
    hw = tmp_path / "hw"
    hw.mkdir()
    with pytest.raises(UserError, match=r"does not match the card's input_hw \[256, 320\]"):
        open_session(_copy(DET, hw, input_hw=[256, 320]), role="detector")


def _cfg(tmp_path: Path, models: str, extra: str = "") -> Path:
    f = tmp_path / "c.toml"
    f.write_text(f'[camera]\nsim_pool_frames = 2\n[run]\noutput_dir = "{tmp_path / "out"}"\n'
                 f'[models]\n{models}\n{extra}')
    return f


def test_run_refuses_a_segmenter_configured_as_the_detector(tmp_path, capsys):
    cfg = _cfg(tmp_path, f'detector = "{SEG}"')
    assert main(["run", "--config", str(cfg), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "not usable as the detector" in err[-1] and "Traceback" not in "\n".join(err)


def test_doctor_loads_and_runs_each_model(tmp_path, capsys):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(os.urandom(4096))
    junk.with_suffix(".json").write_text(json.dumps({"sha256": sha256_of(junk)}))  # a card fixed up to match
    assert main(["doctor", "--config", str(_cfg(tmp_path, f'detector = "{SEG}"\nsegmenter = "{junk}"'))]) == 1
    out = capsys.readouterr().out.splitlines()
    assert any(ln.startswith("[FAIL] model detector") and "not usable as the detector" in ln for ln in out)
    assert any(ln.startswith("[FAIL] model segmenter") and "onnxruntime cannot load it" in ln for ln in out)


def test_doctor_warns_on_a_cpu_whose_int8_sums_saturate_only_for_8_bit_weights():
    from ys3am_edge.runtime.doctor import check_int8_cpu

    seven = {"det-int8.onnx": {"precision": "int8 static QDQ", "weight_bits": 7},
             "seg-fp32.onnx": {"precision": "fp32"}}
    eight = {"det-int8.onnx": {"precision": "int8 static QDQ"},
             "seg-int8.onnx": {"precision": "int8", "weight_bits": 7}}
    avx2, vnni = "flags\t\t: fpu sse2 avx2 fma\n", "flags\t\t: fpu avx2 avx512_vnni\n"
    warned = check_int8_cpu(eight, avx2)
    assert warned.ok and warned.warn and warned.line().startswith("[warn] int8 CPU: no VNNI (avx2)")
    assert "det-int8.onnx has 8-bit" in warned.line()
    assert "seg-int8" not in warned.line() and "models requantize" in warned.line()
    quiet = check_int8_cpu(seven, avx2)
    assert quiet.ok and not quiet.warn and "7-bit weights" in quiet.line()
    assert not check_int8_cpu(eight, vnni).warn
    # the shipped models, as doctor loads them
    from ys3am_edge.config import parse_config
    from ys3am_edge.runtime.doctor import check_models

    (model_checks) = check_models(parse_config({}))
    int8_line = next(c for c in model_checks if c.name == "int8 CPU")
    assert not int8_line.warn, int8_line.line()


def test_doctor_passes_a_calibrated_hand_eye_for_a_real_controller(tmp_path, capsys):
    cfg = tmp_path / "h.toml"
    cfg.write_text('[camera]\nsource = "realsense"\n[bridge]\nsimulate_controller = false\n'
                   '[hand_eye]\ntx_m = 0.12\ntz_m = 0.4\nroll_deg = 175.0\n')
    main(["doctor", "--config", str(cfg)])
    out = capsys.readouterr().out.splitlines()
    assert any(ln.startswith("[ok  ] hand-eye: t = [0.12, 0, 0.4] m") for ln in out), out


@pytest.mark.parametrize("card_bytes, needle", [(b"[1, 2]", "must be a JSON object"),
                                                (b"\xff\xfe{not utf-8", "not valid JSON")])
def test_a_card_that_is_a_list_or_not_utf8_is_one_line_in_run_and_doctor(tmp_path, capsys, card_bytes, needle):
    model = _copy(DET, tmp_path)
    model.with_suffix(".json").write_bytes(card_bytes)
    cfg = _cfg(tmp_path, f'detector = "{model}"')
    assert main(["run", "--config", str(cfg), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert needle in err[-1] and "Traceback" not in "\n".join(err)
    assert main(["doctor", "--config", str(cfg)]) == 1
    assert any(ln.startswith("[FAIL] model detector") and needle in ln for ln in capsys.readouterr().out.splitlines())


def test_the_segmenter_crops_with_the_margin_its_card_was_trained_with(tmp_path):
    """The crop window is the box grown by the card's `crop_margin` (0.15 for cards without one);
    a margin that is not a fraction is refused in one line naming the key."""
    from ys3am_edge.perception.segmenter import Segmenter

    rgb = np.zeros((200, 200, 3), np.uint8)
    box = np.array([[90.0, 40.0, 110.0, 160.0]])
    assert json.loads(SEG.with_suffix(".json").read_text())["crop_margin"] == 0.15
    shipped = Segmenter.open(SEG).windows(rgb, box)[0][0].tolist()
    legacy_card = json.loads(SEG.with_suffix(".json").read_text())
    legacy_card.pop("crop_margin")
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    shutil.copy(SEG, legacy / SEG.name)
    (legacy / SEG.with_suffix(".json").name).write_text(json.dumps(legacy_card))
    assert Segmenter.open(legacy / SEG.name).windows(rgb, box)[0][0].tolist() == shipped == [87, 22, 113, 178]
    wide = Segmenter.open(_copy(SEG, tmp_path, crop_margin=0.3)).windows(rgb, box)[0][0].tolist()
    assert wide == [84, 4, 116, 196]
    with pytest.raises(UserError, match="crop_margin 'wide' is not a fraction"):
        Segmenter.open(_copy(SEG, tmp_path, crop_margin="wide"))


def test_int8_dot_product_kind_is_read_from_the_cpu_flags():
    from ys3am_edge.perception.session import int8_dot_product

    assert int8_dot_product("flags\t\t: fpu sse2 avx2 avx512f avx512_vnni\n") == "vnni"
    assert int8_dot_product("flags\t\t: fpu sse2 avx2 avx_vnni\n") == "vnni"
    assert int8_dot_product("flags\t\t: fpu sse2 avx avx2 fma\n") == "avx2"
    assert int8_dot_product("Features\t: fp asimd asimddp\n") == "other"
    assert int8_dot_product() in ("vnni", "avx2", "other")


def test_the_shipped_detector_fits_a_4_3_frame_into_256_rows_and_finds_the_same_spears():
    """A free input height: a 640x480 camera frame runs at 320 x 256 (a fifth fewer pixels), a square
    photo at 320 x 320. On the same frames the smaller canvas finds as many of the simulator's spears
    with no more false boxes (within two over six frames), and most confident boxes of one canvas are
    the other's (the scores move a little: coordinate attention pools over the grey rows too, so in a
    dense cluster a box at 0.5 can merge two spears in one canvas and not in the other)."""
    from ys3am_edge.eval.detect import iou_matrix
    from ys3am_edge.perception.detector import Detector
    from ys3am_edge.sim.render import render_frame

    det = Detector.open(DET, conf=0.3)
    assert det.height is None and det.input_shape_for((480, 640)) == (1, 3, 256, 320)
    assert det.input_shape_for((640, 640)) == (1, 3, 320, 320)
    true_boxes, false_boxes = {"fit": 0, "square": 0}, {"fit": 0, "square": 0}
    same = confident = 0
    for seed in range(5, 11):
        frame = render_frame(seed, 0)
        spears = [np.nonzero(frame.labels == k) for k in range(1, int(frame.labels.max()) + 1)]
        truth = np.array([[x.min(), y.min(), x.max() + 1, y.max() + 1] for y, x in spears if len(x) > 30],
                         float).reshape(-1, 4)
        det.height = None
        fit = det(frame.color)
        det.height = 320  # the square canvas the model was trained with
        square = det(frame.color)
        for name, dets in (("fit", fit), ("square", square)):
            sure = np.array([d.box_xyxy for d in dets if d.score >= 0.5]).reshape(-1, 4)
            hit = iou_matrix(sure, truth).max(axis=1) >= 0.5 if len(sure) and len(truth) else np.zeros(len(sure), bool)
            true_boxes[name] += int(hit.sum())
            false_boxes[name] += int((~hit).sum())
        for a, b in ((fit, square), (square, fit)):
            sure = np.array([d.box_xyxy for d in a if d.score >= 0.5]).reshape(-1, 4)
            confident += len(sure)
            if len(sure):
                other = np.array([d.box_xyxy for d in b]).reshape(-1, 4)
                same += int((iou_matrix(sure, other).max(axis=1) >= 0.7).sum())
    # measured 2026-12-22 (the 7-bit student E, re-exported): true 16 / 17, false 10 / 9, 49 of 52 boxes the same
    assert true_boxes["square"] >= 12 and true_boxes["fit"] >= true_boxes["square"] - 2, true_boxes
    assert false_boxes["fit"] <= false_boxes["square"] + 2, false_boxes
    assert confident >= 20 and same >= 0.8 * confident, (same, confident)


def test_the_detector_benchmarks_run_the_shipped_free_height_model_at_its_frame_canvas():
    """`bench detect` (and its `--ops` profile) feed the shipped detector what the runtime feeds it:
    at the card's view (480) a 640x480 frame is two 320 x 384 tiles; the single pass puts it in a
    320 x 256 canvas (the profile once read the free height as a number)."""
    from ys3am_edge.bench import bench_detect, op_time_shares

    tiled = bench_detect(DET, runs=2)
    assert tiled["input"] == [1, 3, 384, 320] and tiled["tiles"] == 2 and tiled["view_width"] == 480
    assert bench_detect(DET, runs=2, view_width=320)["input"] == [1, 3, 256, 320]
    shares = op_time_shares(DET, runs=2)
    assert shares and abs(sum(shares.values()) - 100.0) < 1.0
