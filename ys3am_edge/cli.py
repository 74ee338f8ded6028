"""`ys3am-edge` command line. Every bad argument or input is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

from ys3am_edge import __version__
from ys3am_edge.config import AUGMENTATIONS, RESOLUTIONS, WEATHERS, Config, load_config, render_toml
from ys3am_edge.errors import UserError


class _Parser(argparse.ArgumentParser):
    """argparse, but an error is one line (no usage dump) and exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _number_in(kind: type, lo: float, hi: float):
    """argparse type: a `kind` (int or float) within [lo, hi], else a one-line error."""
    noun = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if not lo <= v <= hi:
            rng = f"{lo}..{hi}" if kind is int else f"{lo:g}..{hi:g}"
            raise argparse.ArgumentTypeError(f"{v} is out of range {rng}")
        return v
    return parse


def _int_in(lo: int, hi: int):
    return _number_in(int, lo, hi)


def _height_arg(text: str):
    """`export detector --height`: a number of pixels or "fit"."""
    if text == "fit":
        return text
    try:
        return _int_in(64, 1280)(text)
    except argparse.ArgumentTypeError as err:
        raise argparse.ArgumentTypeError(f"{err} (or 'fit': the height follows each frame)") from None


def _float_in(lo: float, hi: float):
    return _number_in(float, lo, hi)


def _augment_list(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if names == ("all",):
        return AUGMENTATIONS
    bad = [n for n in names if n not in AUGMENTATIONS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'all' or a comma list of {', '.join(AUGMENTATIONS)}")
    return names


def _png_path(text: str) -> Path:
    p = Path(text)
    if p.suffix.lower() != ".png":
        raise argparse.ArgumentTypeError(f"{text!r} must end in .png")
    return p


def _add_sim_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=_int_in(0, 2**31 - 1), help="base seed (default: config sim.seed)")
    p.add_argument("--weather", choices=WEATHERS + ("mixed",), help="lighting (default: config sim.weather)")
    p.add_argument("--resolution", choices=RESOLUTIONS, help="color/depth resolution (default: config)")
    p.add_argument("--augment", type=_augment_list, help="paper augmentations: 'all' or e.g. gamma,fog")
    p.add_argument("--augment-prob", type=_float_in(0.0, 1.0), help="probability of each augmentation")
    p.add_argument("--cut-height", type=_float_in(-0.05, 0.15), metavar="M",
                   help="true cut point height above the soil, metres (default: config harvest.cut_height_m)")
    p.add_argument("--low-views", type=_float_in(0.0, 1.0), default=0.4, metavar="P",
                   help="share of frames from the harvester's low camera (0.2-0.5 m over the ridge, "
                        "10-40 deg down, sky in view; default 0.4); the rest are steep arm-camera views")
    p.add_argument("--greenhouse", type=_float_in(0.0, 1.0), default=0.65, metavar="P",
                   help="share of frames inside a film greenhouse (default 0.65; else open field)")
    p.add_argument("--thin-spears", type=_float_in(0.0, 1.0), default=0.0, metavar="P",
                   help="chance that a spear is thin (base radius 4-6.5 mm, the detector's weakest) on top of "
                        "the usual 4-10 mm draw; for training sets (default 0: scenes as always)")
    p.add_argument("--config", type=Path, help="TOML config file (defaults fill the rest)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ys3am-edge", description="Perception-and-targeting runtime of a selective "
                     "green-asparagus harvester (YS3AM on a CPU).")
    parser.add_argument("--version", action="version", version=f"ys3am-edge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    run = sub.add_parser("run", help="the main job; with no config, the embedded default (simulated camera, "
                         "shipped models, controller simulator on a virtual CAN bus)")
    run.add_argument("--config", type=Path, help="TOML config file")
    run.add_argument("--duration", type=_float_in(0.0, 1e7), metavar="S",
                     help="stop after S seconds (default: config run.duration_s; 0 = until stopped)")
    run.add_argument("--summary-json", type=Path, metavar="PATH", help="write the run summary here")
    run.add_argument("--out", type=Path, help="output folder (default: config run.output_dir)")

    mdl = sub.add_parser("models", help="model files: write a model card for an external ONNX export, choose "
                         "the operating threshold")
    msub = mdl.add_subparsers(dest="models_command", metavar="ACTION")
    msub.required = True
    mcard = msub.add_parser("card", help="write NAME.json (sha256, input, outputs) beside an external ONNX model "
                            "so the runtime accepts it")
    mcard.add_argument("model", type=Path)
    mcard.add_argument("--note", default="external export", help="what it is and where it came from")
    mcard_mode = mcard.add_mutually_exclusive_group()
    mcard_mode.add_argument("--update", action="store_true", help="the model has a card: refresh its sha256, bytes "
                            "and date (the model file was replaced), keep everything else")
    mcard_mode.add_argument("--force", action="store_true", help="replace an existing card with a new bare one")
    mthr = msub.add_parser("threshold", help="choose the detector's operating threshold on labelled images and "
                           "(with --write) put it into the model card, where the runtime takes its default "
                           "models.confidence and harvest.min_confidence from")
    mthr.add_argument("--model", type=Path, required=True, help="detector .onnx (its card beside it)")
    mthr.add_argument("--data", required=True, help="DIR[,DIR...] or COCO JSON with labels (e.g. a valid split)")
    mthr.add_argument("--rule", default="best-f1", help="best-f1 (default), 'precision>=P' or 'recall>=R'")
    mthr.add_argument("--iou", type=_float_in(0.05, 0.95), default=0.5, help="IoU for a match")
    mthr.add_argument("--write", action="store_true", help="write operating_threshold into the model card")
    mthr.add_argument("--json", action="store_true", help="print the operating_threshold object as JSON")
    mthr.add_argument("--view-width", type=_int_in(32, 4096), help="the detector's view, as `eval detect`'s "
                      "(default: the card's view_width_px, the view the runtime runs; 320: one pass); the "
                      "card records it as operating_threshold.view_width")

    mreq = msub.add_parser("requantize", help="an int8 model with its weights narrowed to 7 bits (same calibration): "
                           "exact on CPUs without VNNI, where 8-bit weights saturate (needs the onnx package)")
    mreq.add_argument("model", type=Path, help="int8 QDQ .onnx (its card beside it)")
    mreq.add_argument("--out", type=Path, required=True, help="the new .onnx (its card is written beside it)")
    mreq.add_argument("--weight-bits", type=_int_in(4, 7), default=7, help="bits per weight (default 7)")
    mdeq = msub.add_parser("dequantize", help="the float model an int8 QDQ model stands for (weights dequantized, "
                           "activations clipped to their int8 ranges): the fp32 reference when its export is gone")
    mdeq.add_argument("model", type=Path, help="int8 QDQ .onnx (its card beside it)")
    mdeq.add_argument("--out", type=Path, required=True, help="the new .onnx (its card is written beside it)")

    doc = sub.add_parser("doctor", help="check camera, controller link, models, disk and config; one line each")
    doc.add_argument("--config", type=Path, help="TOML config file (default: the embedded default)")

    cfg = sub.add_parser("config", help="check or show the configuration")
    csub = cfg.add_subparsers(dest="config_command", metavar="ACTION")
    csub.required = True
    check = csub.add_parser("check", help="validate a config file")
    check.add_argument("file", type=Path)
    show = csub.add_parser("show", help="print the effective config (defaults filled in)")
    show.add_argument("file", type=Path, nargs="?")
    show.add_argument("--no-comments", action="store_true", help="values only")

    sim = sub.add_parser("sim", help="simulated D435i frames with exact ground truth")
    ssub = sim.add_subparsers(dest="sim_command", metavar="ACTION")
    ssub.required = True
    render = ssub.add_parser("render", help="render a dataset folder (frames, YOLO-seg, COCO)")
    render.add_argument("--count", type=_int_in(1, 1_000_000), required=True, help="number of frames")
    render.add_argument("--out", type=Path, required=True, help="output folder")
    render.add_argument("--workers", type=_int_in(0, 64), help="processes (0: one per core; default config)")
    render.add_argument("--overwrite", action="store_true", help="replace a previous simulator output in --out")
    render.add_argument("--sequence", action="store_true",
                        help="driving sequences: one scene per sequence, the harvester's camera moving along the "
                             "ridge (--count frames each, at 30 fps), truth with each spear's id across frames, "
                             "the camera and vehicle pose per frame, and the odometry apart from the truth")
    render.add_argument("--speed", type=_float_in(0.0, 0.5), default=0.2, metavar="V",
                        help="with --sequence: driving speed, m/s (default 0.2)")
    render.add_argument("--sequences", type=_int_in(1, 100_000), default=1, metavar="S",
                        help="with --sequence: how many sequences (default 1)")
    render.add_argument("--every", type=_int_in(1, 10_000), default=1, metavar="K",
                        help="with --sequence: write only frames 0, K, 2K, ... of each sequence (a training set "
                             "from the harvester's camera: neighbouring frames at 30 fps are near copies)")
    _add_sim_options(render)
    preview = ssub.add_parser("preview", help="contact sheet of 12 frames (color, depth, truth overlay)")
    preview.add_argument("--out", type=_png_path, required=True, help="PNG file to write")
    _add_sim_options(preview)
    paste = ssub.add_parser("paste", help="copy-paste augmentation: real spears (cut out with their polygons) "
                            "pasted onto rendered frames, as a YOLO-seg dataset")
    paste.add_argument("--real", required=True, help="real YOLO-seg/COCO dataset(s) to cut spears from")
    paste.add_argument("--sim", type=Path, required=True, help="a `sim render` output folder (the backgrounds)")
    paste.add_argument("--out", type=Path, required=True, help="output folder (images/, labels/, data.yaml)")
    paste.add_argument("--count", type=_int_in(1, 1_000_000), required=True, help="number of images")
    paste.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=0, help="seed (default 0)")
    paste.add_argument("--per-image", type=_int_in(1, 20), default=3, metavar="N",
                       help="at most N real spears pasted per image (default 3)")
    paste.add_argument("--overwrite", action="store_true", help="replace a previous paste output in --out")
    rec = ssub.add_parser("record", help="a RealSense recording (.db3) of simulated frames, for replay tests")
    rec.add_argument("--count", type=_int_in(1, 100_000), required=True, help="number of frames")
    rec.add_argument("--out", type=Path, required=True, help="the .db3 (or .bag) file to write")
    rec.add_argument("--workers", type=_int_in(0, 64), help="processes (0: one per core; default config)")
    _add_sim_options(rec)

    proc = sub.add_parser("process", help="one RGB-D capture to stem models and cut points")
    proc.add_argument("--color", type=Path, required=True, help="color PNG/JPEG")
    proc.add_argument("--depth", type=Path, required=True, help="16-bit depth PNG aligned to color")
    proc.add_argument("--intrinsics", type=Path, required=True, help="intrinsics JSON (RealSense fields)")
    proc.add_argument("--labels", type=Path, help="instance-label PNG (0 background, k = spear k); without it "
                      "the configured detector and segmenter find the spears")
    proc.add_argument("--json", action="store_true", help="print one JSON object")
    proc.add_argument("--overlay", type=_png_path, help="write the sections drawn on the image to this PNG")
    proc.add_argument("--config", type=Path, help="TOML config file")

    ev = sub.add_parser("eval", help="accuracy evaluations")
    esub = ev.add_subparsers(dest="eval_command", metavar="WHAT")
    esub.required = True
    eg = esub.add_parser("geometry", help="stem geometry vs simulator truth (ours and the paper's method)")
    eg.add_argument("--frames", type=_int_in(1, 5000), default=100)
    eg.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=2024)
    eg.add_argument("--out", type=Path, help="also write the report (Markdown) here")
    eg.add_argument("--json", action="store_true", help="print the raw results as JSON")
    ed = esub.add_parser("detect", help="detection metrics of an ONNX detector on a YOLO-seg/COCO dataset")
    ed.add_argument("--data", required=True, help="DIR[,DIR...] or COCO JSON")
    ed.add_argument("--model", type=Path, default=Path("models/ys3am-lite0-320-int8.onnx"))
    ed.add_argument("--iou", type=_float_in(0.05, 0.95), default=0.5, help="IoU for precision/recall")
    ed.add_argument("--conf", type=_float_in(0.0, 1.0), help="confidence for precision/recall (default: the "
                    "model card's operating_threshold, else 0.5)")
    ed.add_argument("--segmenter", type=Path, help="also score masks (mask_miou) with this segmenter")
    ed.add_argument("--json", action="store_true")
    ed.add_argument("--report", type=Path, metavar="DIR", help="also write pr.png, worst-misses.png, "
                    "worst-false-positives.png, per-image.csv and report.md into DIR")
    ed.add_argument("--corrections", type=Path, help="reviewed false positives (JSON, see "
                    "docs/label-corrections/): adds the label-corrected precision")
    ed.add_argument("--worst", type=_int_in(1, 100), default=12, help="images per overlay sheet of --report")
    ed.add_argument("--view-width", type=_int_in(32, 4096), help="scale each image to this width and run the "
                    "detector on overlapping tiles of its input size (config models.detector_view_width_px); "
                    "default: the model card's view_width_px, as the runtime, else one letterboxed pass "
                    "(320: one pass)")
    es = esub.add_parser("segment", help="the segmenter alone: labelled boxes as prompts, mask IoU against "
                         "the polygons (--data), or on the harvester's simulated drives what the loop reads "
                         "from each mask, base, tip and width, and how much it jumps between frames (--sequences)")
    which_set = es.add_mutually_exclusive_group(required=True)
    which_set.add_argument("--data", help="DIR[,DIR...] or COCO JSON")
    which_set.add_argument("--sequences", metavar="SEED[:N],...", help="simulated drives (N sequences of each "
                           "seed, default 1), each spear's true box as the prompt, e.g. 5050:4,6060:4")
    es.add_argument("--frames", type=_int_in(1, 1000), default=40, help="frames per sequence (default 40)")
    es.add_argument("--detected-boxes", action="store_true", help="with --sequences: the configured detector's "
                    "boxes (its card's threshold and view) as the prompts, each read against the spear it matches "
                    "at IoU 0.5, instead of the true boxes")
    es.add_argument("--model", type=Path, default=Path("models/ys3am-seg5-lite0-64-int8.onnx"))
    es.add_argument("--config", help="config TOML (the simulator's settings for --sequences)")
    es.add_argument("--json", action="store_true")
    erv = esub.add_parser("review", help="contact sheets of the false positives in a false-positives.json, "
                          "numbered, to set their verdicts by eye")
    erv.add_argument("--fps", type=Path, required=True, help="false-positives.json from eval detect --report")
    erv.add_argument("--data", required=True, help="the dataset the list was made on")
    erv.add_argument("--out", type=Path, required=True, help="folder for review-NN.png")
    ec = esub.add_parser("completion", help="depth completion: ours vs IP_BASIC vs librealsense hole filling")
    ec.add_argument("--frames", type=_int_in(1, 5000), default=20)
    ec.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=7)
    ec.add_argument("--out", type=Path, help="also write the report (Markdown) here")
    eh = esub.add_parser("harvest", help="the whole harvest loop (models, geometry, tracking, selection, the "
                         "controller simulator on a virtual bus) over simulated driving sequences, scored "
                         "against the truth")
    eh.add_argument("--seed", type=_int_in(0, 2**31 - 1), help="base seed (default 2026)")
    eh.add_argument("--sequences", type=_int_in(1, 1000), default=3, help="driving sequences (default 3)")
    eh.add_argument("--seeds", metavar="SEED[:N],...", help="several seeds, N sequences each (default --sequences), "
                    "summed as one run (every target and spear counted once; per_seed gives each), e.g. the "
                    "tuning set 78:4,77:4,5050:12,8080:8,4040:6,6060:12,9090:8")
    eh.add_argument("--frames", type=_int_in(1, 1000), default=40, help="frames per sequence (default 40)")
    eh.add_argument("--speed", type=_float_in(0.0, 0.5), default=0.2, metavar="V", help="m/s (default 0.2)")
    eh.add_argument("--grade", choices=("processing", "domestic", "winter", "custom"),
                    help="harvest grade (default: the config's)")
    eh.add_argument("--true-masks", action="store_true", help="the truth's masks instead of the detector and "
                    "segmenter (separates perception from the rest of the loop)")
    eh.add_argument("--true-boxes", action="store_true", help="the truth's boxes instead of the detector, masks "
                    "from the segmenter (separates the two models)")
    eh.add_argument("--out", type=Path, metavar="REPORT.md", help="also write the report, a cut-error histogram "
                    "and overlay frames of false targets (PNGs beside it)")
    eh.add_argument("--json", action="store_true", help="print one JSON object")
    eh.add_argument("--config", type=Path, help="TOML config file")

    tr = sub.add_parser("train", help="train models (needs the `train` extra: torch)")
    tsub = tr.add_subparsers(dest="train_command", metavar="MODEL")
    tsub.required = True
    td = tsub.add_parser("detector", help="the YS3AM-lite detector")
    td.add_argument("--data", required=True, help="DIR[,DIR...]: YOLO-seg folders or COCO JSON")
    td.add_argument("--epochs", type=_int_in(1, 10000), required=True)
    td.add_argument("--out", type=Path, required=True, help="checkpoints, train.log, report.json")
    td.add_argument("--size", type=_int_in(64, 1280), default=320, help="input size (multiple of 32)")
    td.add_argument("--batch", type=_int_in(1, 512), default=16)
    td.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=0)
    td.add_argument("--max-steps", type=_int_in(0, 10**9), default=0, help="stop early (smoke tests)")
    td.add_argument("--no-resume", action="store_true", help="start over even if --out has a checkpoint")
    td.add_argument("--lr", type=_float_in(1e-6, 1.0), default=2e-3, help="peak learning rate (one-cycle)")
    td.add_argument("--init", type=Path, help="start from this checkpoint's weights (fine-tune), new schedule")
    td.add_argument("--act", choices=("hardswish", "relu6"), default="hardswish",
                    help="activation: the paper's HardSwish, or ReLU6 (int8-friendly)")
    td.add_argument("--arch", choices=("lite0", "lite"), default="lite0",
                    help="lite0: pretrained EfficientNet-Lite0 backbone (default); lite: YS3AM-lite from scratch")
    td.add_argument("--freeze-blocks", type=_int_in(0, 16), default=3,
                    help="lite0: keep the stem and this many first backbone blocks frozen (CPU time)")
    td.add_argument("--mosaic", type=_float_in(0.0, 1.0), default=0.3, help="probability of a 2x2 mosaic")
    td.add_argument("--view-width", type=_int_in(0, 4096), default=0,
                    help="train also for this `models.detector_view_width_px` (tiles): --view-prob of the "
                    "samples are crops at that view's scale, only mildly zoomed; equal to --size: the single pass at "
                    "its own scale (default 0: the single pass, zoomed 0.6-1.4)")
    td.add_argument("--view-prob", type=_float_in(0.0, 1.0), default=0.5,
                    help="share of the non-mosaic samples at the --view-width scale (default 0.5)")
    td.add_argument("--mask-assign", action="store_true",
                    help="a label's positive cells are only those its polygon touches (the box rule's others get "
                    "no loss): in a cluster a cell on one spear is not trained to report its neighbour")
    td.add_argument("--ignore", type=Path, help="a teacher's labels (JSON from `train ignore-regions`): no "
                    "loss in its ignore regions, its pseudo labels trained as spears")
    td.add_argument("--negatives", type=Path, help="explicit negatives (JSON from `train negatives`): the "
                    "simulator's mother stalks, their background loss weighted by --negative-weight")
    td.add_argument("--negative-weight", type=_float_in(1.0, 100.0), default=4.0,
                    help="background loss on a negative's cells, times (default 4; needs --negatives)")
    td.add_argument("--stalk-class", action="store_true",
                    help="a second head class, mother_stalk, learnt from --negatives (the head says what it "
                    "sees; the runtime drops those boxes and cuts spears only)")

    tn = tsub.add_parser("negatives", help="the simulator's mother stalks of --data as boxes for `train "
                         "detector --negatives` (no torch needed)")
    tn.add_argument("--data", required=True, help="DIR[,DIR...]: the training data, as given to `train detector`")
    tn.add_argument("--out", type=Path, required=True, help="JSON file to write")
    tn.add_argument("--strip", type=_int_in(4, 256), default=16, help="rows per box along a stalk (pixels)")

    ti = tsub.add_parser("ignore-regions", help="a teacher's confident detections no label explains -> ignore "
                         "regions for `train detector --ignore` (no torch needed)")
    ti.add_argument("--teacher", type=Path, required=True, help="the teacher detector (ONNX)")
    ti.add_argument("--data", required=True, help="DIR[,DIR...]: the training data")
    ti.add_argument("--out", type=Path, required=True, help="JSON file to write")
    ti.add_argument("--conf", type=_float_in(0.05, 0.99), default=0.5, help="teacher score at least this")
    ti.add_argument("--iou", type=_float_in(0.0, 1.0), default=0.3, help="explained by a label at this IoU")
    ti.add_argument("--pseudo-conf", type=_float_in(0.05, 0.99), default=None,
                    help="unexplained detections scored at least this become pseudo labels (trained as "
                    "spears) instead of ignore regions; default: none")

    tf = tsub.add_parser("from-model", help="a training checkpoint rebuilt from an exported detector or lite0 "
                         "segmenter (fp32 or int8 ONNX with its card), for `train detector --init` or `train "
                         "segmenter --init` when the original checkpoint is gone")
    tf.add_argument("--model", type=Path, required=True, help="detector or segmenter .onnx (its card carries the "
                    "training config)")
    tf.add_argument("--calib", required=True, help="DIR[,DIR...]: images for the BatchNorm statistics (for a "
                    "segmenter labelled ones: crops around their spears)")
    tf.add_argument("--calib-images", type=_int_in(1, 10000), default=64,
                    help="how many of them (a segmenter: four times as many crops)")
    tf.add_argument("--out", type=Path, required=True, help="the checkpoint (.pt) to write")

    tp = tsub.add_parser("prompts", help="the configured detector's boxes over --data, each with its target, for "
                         "`train segmenter --prompts` (no torch needed)")
    tp.add_argument("--data", required=True, help="DIR[,DIR...]: the training data, as given to `train segmenter`")
    tp.add_argument("--out", type=Path, required=True, help="JSON file to write")
    tp.add_argument("--config", type=Path, help="TOML config: [models] picks the detector, its confidence and view "
                    "(default: the shipped models, as the runtime runs them)")
    tp.add_argument("--match-iou", type=_float_in(0.05, 0.95), default=0.5,
                    help="a box on a label at this IoU is trained towards that spear's polygon (default 0.5)")
    tp.add_argument("--stalk-sections", type=_int_in(0, 20), default=0,
                    help="also this many spear-sized boxes per mother stalk of each simulated frame, cut from the "
                    "truth, trained as boxes on no spear (the detector boxes few on its own training frames)")
    tp.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=0, help="for the stalk sections")

    ts = tsub.add_parser("segmenter", help="the box-prompted segmenter")
    ts.add_argument("--data", required=True, help="DIR[,DIR...]: YOLO-seg folders or COCO JSON")
    ts.add_argument("--epochs", type=_int_in(1, 10000), required=True)
    ts.add_argument("--out", type=Path, required=True)
    ts.add_argument("--batch", type=_int_in(1, 4096), default=64)
    ts.add_argument("--crop", type=_int_in(16, 256), default=48, help="crop side in pixels (multiple of 4)")
    ts.add_argument("--channels", type=_int_in(4, 128), default=10, help="width of the U-Net's first level")
    ts.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=0)
    ts.add_argument("--max-steps", type=_int_in(0, 10**9), default=0)
    ts.add_argument("--no-resume", action="store_true")
    ts.add_argument("--context", action="store_true", help="a fifth input channel with the frame's other boxes "
                    "(separates touching spears)")
    ts.add_argument("--lr", dest="seg_lr", type=_float_in(1e-5, 1.0), default=3e-3, help="learning rate")
    ts.add_argument("--arch", dest="seg_arch", choices=("unet", "lite0"), default="unet",
                    help="unet: from scratch; lite0: ImageNet-pretrained Lite0 encoder (crop: multiple of 8)")
    ts.add_argument("--jitter", dest="box_jitter", type=_float_in(0.0, 0.5), default=0.1,
                    help="each box edge moved by up to this fraction of its side (a detector's box error)")
    ts.add_argument("--margin", dest="crop_margin", type=_float_in(0.0, 1.0), default=0.15,
                    help="grow each box by this fraction of its side before cropping (written to the card)")
    ts.add_argument("--base-cut", type=_float_in(0.0, 0.5), default=0.0,
                    help="also raise each box's bottom edge by up to this fraction of its height, so the mask "
                    "learns to follow the spear past a box that stops above the base (the detector's boxes do)")
    ts.add_argument("--context-drop", type=_float_in(0.0, 1.0), default=0.0,
                    help="with --context, leave each other box out of the fifth channel with this probability, "
                    "as the detector misses neighbours: the mask learns to stop at a spear with no box")
    ts.add_argument("--prompts", dest="seg_prompts", type=Path, help="the detector's boxes (JSON from `train "
                    "prompts`): crops around them too, the target the matched spear or nothing for a box on no "
                    "spear, so the masks fit the boxes the runtime gives")
    ts.add_argument("--prompt-jitter", type=_float_in(0.0, 0.5), default=0.03,
                    help="each detector box's edges moved by up to this fraction of its side (default 0.03)")
    ts.add_argument("--color-jitter", type=_float_in(0.0, 0.5), default=0.0,
                    help="RGB gain and brightness jitter of each crop, +- this fraction")
    ts.add_argument("--init", dest="seg_init", type=Path, help="start from this checkpoint's weights (fine-tune)")

    ex = sub.add_parser("export", help="export a trained model to ONNX (fp32 and int8) with model cards")
    xsub = ex.add_subparsers(dest="export_command", metavar="MODEL")
    xsub.required = True
    xd = xsub.add_parser("detector")
    xd.add_argument("--checkpoint", type=Path, required=True)
    xd.add_argument("--out", type=Path, required=True, help="file stem, e.g. models/ys3am-lite0-320")
    xd.add_argument("--calib", required=True, help="DIR[,DIR...] of training images for int8 calibration")
    xd.add_argument("--calib-images", type=_int_in(1, 5000), default=200)
    xd.add_argument("--data-note", default=None, help="training data, for the model card")
    xd.add_argument("--size", type=_int_in(64, 1280), help="export at this input size instead of the training "
                    "size (the network is fully convolutional; multiple of 32); the width with --height")
    xd.add_argument("--height", type=_height_arg, help="input height, if not square (multiple of 32), or "
                    "'fit': a free axis, each frame letterboxed into the least multiple of 32 that holds it "
                    "(320 x 256 holds a 4:3 frame at the scale of 320 x 320 with a fifth fewer pixels; a square "
                    "photo still gets 320 x 320)")
    xd.add_argument("--free-width", action="store_true", help="with --height fit: the input width a free axis "
                    "too, so the runtime runs the whole view (the card's view_width_px, e.g. 480) in one pass "
                    "instead of overlapping tiles of --size (fewer pixels, no box cut by a tile edge)")
    xs = xsub.add_parser("segmenter")
    xs.add_argument("--checkpoint", type=Path, required=True)
    xs.add_argument("--out", type=Path, required=True, help="file stem, e.g. models/ys3am-seg5-lite0-64")
    xs.add_argument("--calib", required=True, help="DIR[,DIR...] with labelled instances for int8 calibration")
    xs.add_argument("--calib-crops", type=_int_in(1, 5000), default=256)
    xs.add_argument("--data-note", default=None)

    data = sub.add_parser("data", help="inspect training/evaluation datasets (YOLO-seg folders, COCO JSON)")
    dsub = data.add_subparsers(dest="data_command", metavar="ACTION")
    dsub.required = True
    dcheck = dsub.add_parser("check", help="count images and instances, list every skipped label line")
    dcheck.add_argument("data", help="DIR[,DIR...]: YOLO folders, COCO JSON files, or folders with coco.json")
    dcheck.add_argument("--json", action="store_true")

    from ys3am_edge import bench_cli

    bench_cli.register(sub)
    from ys3am_edge import cli_bridge

    cli_bridge.add_parser(sub)
    from ys3am_edge import logs

    logs.register(sub)
    from ys3am_edge.runtime import replay

    replay.register(sub)
    return parser


def _sim_settings(args, cfg: Config):
    from ys3am_edge.sim.render import RenderSettings

    sim = cfg.sim
    return RenderSettings(
        weather=args.weather or sim.weather, resolution=args.resolution or sim.resolution,
        cut_height_m=cfg.harvest.cut_height_m if args.cut_height is None else args.cut_height,
        augment=tuple(args.augment if args.augment is not None else sim.augment),
        augment_prob=sim.augment_prob if args.augment_prob is None else args.augment_prob, depth=sim.depth,
        low_view_fraction=getattr(args, "low_views", 0.0), greenhouse_prob=getattr(args, "greenhouse", 0.65),
        thin_spear_share=getattr(args, "thin_spears", 0.0))


def _cmd_config(args) -> int:
    if args.config_command == "check":
        load_config(args.file)
        print(f"{args.file}: ok")
        return 0
    cfg = load_config(args.file)
    sys.stdout.write(render_toml(cfg, comments=not args.no_comments, effective=_effective_thresholds(cfg)))
    return 0


def _effective_thresholds(cfg: Config) -> dict:
    """The confidences in use and where they come from (the detector card may set them), for `config show`;
    a detector that cannot be found or checked is said so, not fatal here (`doctor` checks models)."""
    from ys3am_edge.perception.operating import effective_thresholds
    from ys3am_edge.perception.session import load_card
    from ys3am_edge.runtime.perception import resolve_model

    try:
        path = resolve_model(cfg.models.detector)
        card = load_card(path, require=False)
        where = f"detector model card {path.with_suffix('.json').name}"
        return effective_thresholds(cfg.models, cfg.harvest, card, where)
    except UserError as err:
        return {k: {"value": v["value"], "source": f"{v['source']}; detector card not read: {err}"}
                for k, v in effective_thresholds(cfg.models, cfg.harvest, None).items()}


def _cmd_sim(args) -> int:
    from ys3am_edge.sim.batch import render_dataset
    from ys3am_edge.sim.dataset import LabelPolicy
    from ys3am_edge.sim.preview import render_preview

    if args.sim_command == "paste":
        from ys3am_edge.sim.paste import paste_dataset

        print(json.dumps(paste_dataset(args.real, args.sim, args.out, args.count, args.seed, args.per_image,
                                       args.overwrite)))
        return 0
    cfg = load_config(args.config)
    settings = _sim_settings(args, cfg)
    seed = cfg.sim.seed if args.seed is None else args.seed
    if args.sim_command == "record":
        from ys3am_edge.camera.record import record_frames
        from ys3am_edge.camera.simulated import render_pool
        from ys3am_edge.types import Frame

        cfg = replace(cfg, sim=replace(cfg.sim, seed=seed, weather=settings.weather),
                      camera=replace(cfg.camera, resolution=settings.resolution),
                      run=replace(cfg.run, workers=cfg.run.workers if args.workers is None else args.workers))
        pool = render_pool(cfg, args.count, cfg.run.workers)
        n = record_frames((Frame(c, d, i, 0.0, k, g) for k, (c, d, i, g, _) in enumerate(pool)), args.out,
                          cfg.camera.fps)
        print(f"{args.out}: {n} frames recorded (play it with camera.source = 'recording')")
        return 0
    if args.sim_command == "render":
        policy = LabelPolicy(cfg.sim.min_visible_fraction, cfg.sim.min_visible_pixels)
        workers = cfg.run.workers if args.workers is None else args.workers
        sequence = None
        if args.sequence:
            from ys3am_edge.sim.sequence import SequenceSettings

            sequence = SequenceSettings(count=args.count, speed_mps=args.speed)
        elif args.every != 1:
            raise UserError("sim render: --every needs --sequence")
        summary = render_dataset(args.out, seed, args.count, settings, policy, workers, args.overwrite,
                                 sequence=sequence, sequences=args.sequences, every=args.every)
        print(json.dumps(summary))
        return 0
    path = render_preview(args.out, seed, settings)
    print(f"contact sheet: {path}")
    return 0


def _cmd_run(args) -> int:
    """Main job: the harvest loop (embedded default: everything simulated)."""
    from ys3am_edge.runtime.main import run

    cfg = load_config(args.config)
    if args.out is not None:
        cfg = replace(cfg, run=replace(cfg.run, output_dir=str(args.out)))
    return run(cfg, args.duration, args.summary_json)


def _cmd_process(args) -> int:
    from ys3am_edge.geometry.process import draw_overlay, load_capture, process_capture
    from ys3am_edge.geometry.stem import params_from_config
    from ys3am_edge.harvest.inspect import single_frame_verdicts
    from ys3am_edge.harvest.instance import attach_stems, instances_from_labels
    from ys3am_edge.harvest.select import SelectionRules

    cfg = load_config(args.config)
    color, depth, intr, labels = load_capture(args.color, args.depth, args.intrinsics, args.labels)
    card, others, name = None, [], None  # name: a detection -> its class name (with the detector)
    if labels is None:
        from ys3am_edge.runtime.perception import Perception

        perception = Perception.from_config(cfg.models)
        spears, others = perception.detect_classes(color)
        labels, instances = perception.segment_instances(color, spears)
        card, name = perception.card, perception.detector.class_name
    else:
        instances = instances_from_labels(labels)  # no detections: no score, never a target
    geo = process_capture(color, depth, intr, labels, params_from_config(cfg))
    verdicts = single_frame_verdicts(attach_stems(instances, geo.stems), geo.soil_plane, None,
                                     SelectionRules.from_config(cfg.harvest, card))
    if args.overlay:
        try:
            args.overlay.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise UserError(f"--overlay {args.overlay}: cannot create its folder ({err.strerror or err})") from None
        cv2_write(args.overlay, draw_overlay(color, geo, intr, verdicts, [(d, name(d)) for d in others]),
                  "--overlay")
    if args.json:
        print(json.dumps({**geo.to_json(), "instances": [v.to_json() for v in verdicts],
                          "not_spears": [{"class": name(d), "score": round(d.score, 4),
                                          "box": [round(x, 1) for x in d.box_xyxy]} for d in others]}))
    else:
        for v in verdicts:
            if v.instance.detection is not None:
                d = v.instance.detection
                print(f"detection {v.instance.label}: score {d.score:.2f}, box "
                      f"({', '.join(f'{x:.0f}' for x in d.box_xyxy)}), mask {v.instance.mask.pixels} px: "
                      f"{'harvestable' if v.reason is None else v.reason.value}{' (over-ripe)' if v.over_ripe else ''}")
        for d in others:
            print(f"not a spear: {name(d)}, score {d.score:.2f}, box ({', '.join(f'{x:.0f}' for x in d.box_xyxy)})")
        plane = "none found" if geo.soil_plane is None else ", ".join(f"{x:.4f}" for x in geo.soil_plane)
        print(f"soil plane: {plane}")
        for st in geo.stems:
            if st.ok:
                c = ", ".join(f"{x:.3f}" for x in st.cut_point_m)
                print(f"stem {st.stem_id}: length {st.length_m * 100:.1f} cm, cut at ({c}) m, radius "
                      f"{st.cut_radius_m * 1000:.1f} mm, base {'seen' if st.base_seen else 'inferred'}, "
                      f"{st.n_sections} sections")
            else:
                print(f"stem {st.stem_id}: rejected ({st.status})")
    return 0


def cv2_write(path: Path, img, what: str = "") -> None:
    import cv2

    try:
        ok = cv2.imwrite(str(path), img)
    except cv2.error as err:  # e.g. no encoder for the file's extension
        raise UserError(f"{what + ' ' if what else ''}{path}: cannot write ({str(err).strip().splitlines()[-1]})") \
            from None
    if not ok:
        raise UserError(f"{what + ' ' if what else ''}{path}: cannot write")


def _cmd_train(args) -> int:
    if args.train_command == "ignore-regions":
        from ys3am_edge.train.teacher import ignore_regions

        if not args.teacher.is_file():
            raise UserError(f"--teacher {args.teacher}: no such file")
        print(json.dumps(ignore_regions(args.data, args.teacher, args.out, args.conf, args.iou,
                                        pseudo_conf=args.pseudo_conf)))
        return 0
    if args.train_command == "prompts":
        from ys3am_edge.train.prompts import detector_prompts

        print(json.dumps(detector_prompts(args.data, args.out, load_config(args.config), args.match_iou,
                                          args.stalk_sections, args.seed)))
        return 0
    if args.train_command == "negatives":
        from ys3am_edge.train.negatives import collect_negatives

        print(json.dumps(collect_negatives(args.data, args.out, args.strip)))
        return 0
    try:
        from ys3am_edge.train.detector import TrainConfig, train_detector
        from ys3am_edge.train.segmenter import SegConfig, train_segmenter
    except ImportError as err:
        raise UserError(f"train: needs the `train` extra ({err}); pip install torch==2.13.0") from None
    if args.train_command == "from-model":
        from ys3am_edge.train.export import calibration_images
        from ys3am_edge.train.from_onnx import checkpoint_from_model, model_channels, segmenter_checkpoint_from_model

        if not args.model.is_file():
            raise UserError(f"--model {args.model}: no such file")
        if model_channels(args.model) != 3:  # a box-prompted segmenter: crops around labelled spears calibrate it
            cfg = segmenter_checkpoint_from_model(args.model, args.out, args.calib, args.calib_images * 4)
            print(json.dumps({"checkpoint": str(args.out), "arch": cfg.get("arch"), "init": cfg["init"]}))
            return 0
        imgs = calibration_images(args.calib, args.calib_images)
        cfg = checkpoint_from_model(args.model, args.out, imgs)
        print(json.dumps({"checkpoint": str(args.out), "calib_images": len(imgs), "arch": cfg.get("arch"),
                          "init": cfg["init"]}))
        return 0
    if args.train_command == "segmenter":
        scfg = SegConfig(epochs=args.epochs, batch=args.batch, seed=args.seed, max_steps=args.max_steps,
                         crop=args.crop, channels=args.channels, context=args.context, lr=args.seg_lr,
                         init=str(args.seg_init or ""), arch=args.seg_arch, color_jitter=args.color_jitter,
                         jitter=args.box_jitter, margin=args.crop_margin, base_cut=args.base_cut,
                         context_drop=args.context_drop, prompts=str(args.seg_prompts or ""),
                         prompt_jitter=args.prompt_jitter)
        print(json.dumps(train_segmenter(args.data, args.out, scfg, resume=not args.no_resume)))
        return 0
    cfg = TrainConfig(size=args.size, epochs=args.epochs, batch=args.batch, seed=args.seed, max_steps=args.max_steps,
                      lr=args.lr, init=str(args.init) if args.init else "", act=args.act, arch=args.arch,
                      freeze_blocks=args.freeze_blocks, mosaic=args.mosaic, ignore=str(args.ignore or ""),
                      negatives=str(args.negatives or ""), negative_weight=args.negative_weight,
                      stalk_class=args.stalk_class, view_width=args.view_width, view_prob=args.view_prob,
                      mask_assign=args.mask_assign)
    if args.size % 32:
        raise UserError(f"train: --size {args.size} must be a multiple of 32")
    if 0 < args.view_width < args.size:
        raise UserError(f"train: --view-width {args.view_width} is narrower than --size {args.size}: the runtime "
                        "would letterbox such a view, never tile it (use 0, --size, or a wider view)")
    report = train_detector(args.data, args.out, cfg, resume=not args.no_resume)
    print(json.dumps(report))
    return 0


def _cmd_export(args) -> int:
    try:
        from ys3am_edge.train.export import export_detector_models, export_segmenter_models
    except ImportError as err:
        raise UserError(f"export: needs the `train` extra ({err}); pip install torch==2.13.0") from None
    if not args.checkpoint.exists():
        raise UserError(f"--checkpoint {args.checkpoint}: no such file")
    if args.export_command == "segmenter":
        fp32, int8 = export_segmenter_models(args.checkpoint, args.out, args.calib, args.calib_crops, args.data_note)
    else:
        fp32, int8 = export_detector_models(args.checkpoint, args.out, args.calib, args.calib_images, args.size,
                                            args.data_note, height=args.height, free_width=args.free_width)
    print(f"wrote {fp32} and {int8} with their model cards")
    return 0


def _cmd_data(args) -> int:
    from ys3am_edge.data import read_any

    ds = read_any(args.data)
    summ = ds.summary()
    if args.json:
        print(json.dumps({**summ, "problem_lines": ds.problems}))
        return 0
    print(f"{args.data}: {summ['images']} images, {summ['instances']} instances, {summ['empty_label_files']} empty "
          f"label files, {summ['missing_label_files']} images without a label file, "
          f"{summ['problems']} label lines skipped")
    for line in ds.problems:
        print("  " + line)
    return 0


def _eval_conf(model: Path, conf: float | None) -> tuple[float, str]:
    """`--conf` when given, else the model card's operating threshold, else 0.5; and where it came from."""
    from ys3am_edge.perception.operating import card_conf
    from ys3am_edge.perception.session import card_path, load_card

    if conf is not None:
        return conf, "--conf"
    card = load_card(model, require=False)
    c = card_conf(card, f"model card {card_path(model)}")
    if c is not None:
        return c, f"the model card's operating_threshold ({card['operating_threshold'].get('rule', 'no rule')})"
    return 0.5, "default: the model has no card operating_threshold"


def _cmd_eval(args) -> int:
    if args.eval_command == "review":
        from ys3am_edge.eval.corrections import review_sheets

        for p in review_sheets(args.fps, args.data, args.out):
            print(p)
        return 0
    if args.eval_command == "segment" and args.detected_boxes and args.sequences is None:
        raise UserError("eval segment: --detected-boxes needs --sequences (the simulator's truth)")
    if args.eval_command == "segment" and args.sequences is not None:
        from ys3am_edge.eval.harvest import parse_seeds
        from ys3am_edge.eval.segment_sequence import eval_segment_sequences
        from ys3am_edge.eval.segment_sequence import text_summary as segment_text

        try:
            seeds = parse_seeds(args.sequences, 1)
        except ValueError as err:
            raise UserError(f"eval segment --sequences: {err}") from None
        if not args.model.is_file():
            raise UserError(f"eval segment --model {args.model}: no such file")
        res = eval_segment_sequences(args.model, seeds, args.frames, cfg=load_config(args.config),
                                     detected_boxes=args.detected_boxes)
        print(json.dumps(res) if args.json else segment_text(res))
        return 0
    if args.eval_command == "segment":
        from ys3am_edge.eval.segment import eval_segment

        res = eval_segment(args.data, args.model)
        print(json.dumps(res) if args.json else
              f"{res['instances']} instances: mask mIoU {res['mask_miou']:.4f}, median {res['median']:.4f}, "
              f"p10 {res['p10']:.4f}, {100 * res['under_0_5']:.1f} % under 0.5")
        return 0
    if args.eval_command == "detect":
        from ys3am_edge.eval.detect import run_detector, summarise

        conf, conf_source = _eval_conf(args.model, args.conf)
        if args.report is not None:
            from ys3am_edge.eval.report import check_writable, write_report

            check_writable(args.report)
        run = run_detector(args.data, args.model, conf, segmenter=args.segmenter, view_width=args.view_width)
        res = summarise(run, args.iou, conf)
        res["conf_source"] = conf_source
        if args.corrections is not None:
            from ys3am_edge.eval.corrections import corrected_precision, read_corrections

            res.update(corrected_precision(run, read_corrections(args.corrections), args.iou, conf))
        if args.report is not None:
            files = write_report(args.report, run, res, model=args.model, data=args.data, conf_source=conf_source,
                                 worst=args.worst)
            res["report"] = {k: str(v) for k, v in files.items()}
        if args.json:
            print(json.dumps(res))
        else:
            def ap(v):
                return "n/a" if v is None else f"{v:.4f}"
            print(f"{res['images']} images, {res['instances']} instances: P {res['precision']:.4f} "
                  f"R {res['recall']:.4f} F1 {res['f1']:.4f} mAP50 {ap(res['map50'])} mAP20 {ap(res['map20'])} "
                  f"(IoU {res['iou']}, conf {res['conf']}: {conf_source}; TP {res['tp']} FP {res['fp']} "
                  f"FN {res['fn']})")
            if res["unreadable_images"]:
                print(f"  {res['unreadable_images']} images could not be read and were left out")
            if res.get("corrected_precision") is not None:
                print(f"  label-corrected P {res['corrected_precision']:.4f}: {res['fp_unlabelled_spears']} false "
                      f"positives are unlabelled spears ({args.corrections}), {res['fp_remaining']} remain "
                      f"({res['fp_in_unreviewed_images']} in images not reviewed)")
            if res.get("mask_miou") is not None:
                print(f"  mask mIoU {res['mask_miou']:.4f} over {res['mask_instances']} matched spears")
            for row in res["per_conf"]:
                print(f"  conf {row['conf']:.1f}: P {row['precision']:.4f} R {row['recall']:.4f} F1 {row['f1']:.4f}")
            if args.report is not None:
                print(f"  report: {files['md']} (pr.png, worst-misses.png, worst-false-positives.png, per-image.csv)")
        return 0
    if args.eval_command == "harvest":
        from ys3am_edge.eval import harvest

        cfg = load_config(args.config)
        if args.grade is not None:
            cfg = replace(cfg, harvest=replace(cfg.harvest, grade=args.grade))
        if args.true_masks and args.true_boxes:
            raise UserError("eval harvest: --true-masks and --true-boxes replace the same detector; choose one")
        if args.seeds is not None and args.seed is not None:
            raise UserError("eval harvest: --seed and --seeds both given; choose one")
        if args.seeds is not None:
            try:
                seeds = harvest.parse_seeds(args.seeds, args.sequences)
            except ValueError as err:
                raise UserError(f"eval harvest --seeds: {err}") from None
            which = [f"--seeds {','.join(f'{a}:{b}' for a, b in seeds)}"]
        else:
            seeds = [(2026 if args.seed is None else args.seed, args.sequences)]
            which = [f"--seed {seeds[0][0]}", f"--sequences {args.sequences}"]
        res, detail = harvest.run_many(cfg, seeds, args.frames, args.speed, args.true_masks,
                                       log=lambda m: sys.stderr.write(f"ys3am-edge: {m}\n"), true_boxes=args.true_boxes)
        if args.out is not None:
            cmd = " ".join(["ys3am-edge eval harvest", *which,
                            f"--frames {args.frames}", f"--speed {args.speed:g}"]
                           + ([f"--grade {args.grade}"] if args.grade else [])
                           + (["--true-masks"] if args.true_masks else [])
                           + (["--true-boxes"] if args.true_boxes else [])
                           + ([f"--config {args.config}"] if args.config else []) + [f"--out {args.out}"])
            try:
                files = harvest.write_report(args.out, res, detail, cmd)
            except OSError as err:
                raise UserError(f"--out {args.out}: cannot write the report ({err.strerror or err})") from None
            res["report"] = [str(p) for p in files]
        print(json.dumps(res) if args.json else harvest.text_summary(res))
        return 0
    if args.eval_command == "completion":
        from ys3am_edge.eval import completion

        res = completion.run(args.frames, args.seed)
        text = completion.report_markdown(res)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(f"# Depth completion\n\nProduced by `ys3am-edge eval completion --frames {args.frames} "
                                f"--seed {args.seed}`.\n\n" + text)
        print(text)
        return 0
    from ys3am_edge.eval.geometry import report_markdown, run_benchmark

    res = run_benchmark(frames=args.frames, seed=args.seed)
    text = report_markdown(res)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(f"# Geometry accuracy\n\nProduced by `ys3am-edge eval geometry --frames {args.frames} "
                            f"--seed {args.seed}`.\n\n" + text)
    print(json.dumps(res) if args.json else text)
    return 0


def _cmd_models_threshold(args) -> int:
    from ys3am_edge.eval.detect import pooled, run_detector
    from ys3am_edge.eval.threshold import operating_threshold, parse_rule, write_into_card
    from ys3am_edge.perception.session import card_path, load_card

    parse_rule(args.rule)  # a bad rule fails before the detector runs
    if args.write:
        load_card(args.model, require=True)  # the card must exist and match the model before minutes of work
    run = run_detector(args.data, args.model, conf=0.5, view_width=args.view_width)
    scores, hits, n_gt = pooled(run.per_image(), args.iou)
    ot = operating_threshold(scores, hits, n_gt, args.rule, args.iou, args.data, len(run.images), run.view_width)
    if args.json:
        print(json.dumps(ot))
    else:
        print(f"operating threshold conf {ot['conf']:g}: P {ot['precision']:.4f} R {ot['recall']:.4f} "
              f"F1 {ot['f1']:.4f} (TP {ot['tp']} FP {ot['fp']} FN {ot['fn']}; {ot['rule']}; {ot['chosen_on']}; "
              f"view {run.view_width})")
    if args.write:
        write_into_card(args.model, ot)
        print(f"wrote operating_threshold into {card_path(args.model)}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _cmd_models_rewrite(args) -> int:
    """`models requantize` / `models dequantize`: a new model from an int8 one, its card derived from the
    source's (provenance, contract, threshold kept; precision, sha256 and the source named)."""
    import datetime as dt

    from ys3am_edge.perception.session import card_path, load_card, sha256_of

    src_card = load_card(args.model, require=True)
    if args.out.resolve() == args.model.resolve():
        raise UserError(f"--out {args.out}: must not be the source model")
    try:
        from ys3am_edge.train import qdq
    except ImportError as err:
        raise UserError(f"models {args.models_command}: needs the onnx package ({err}); pip install onnx") from None
    try:
        if args.models_command == "requantize":
            n = qdq.narrow_int8_weights(args.model, args.out, args.weight_bits)
            bits = qdq.weight_bits(args.out)
            what = (f"{src_card.get('precision', 'int8')}; weights narrowed to {bits} bits in the {n} matrix-product "
                    "convolutions, depthwise ones keep 8 (`ys3am-edge models requantize`: exact sums on CPUs "
                    "without VNNI)")
        else:
            n = qdq.float_from_qdq(args.model, args.out)
            what = (f"fp32 dequantized from {args.model.name} (`ys3am-edge models dequantize`): weights on its int8 "
                    f"grid, {n} activations clipped to their int8 ranges")
            bits = None  # a float model: no int8 weights
    except (ValueError, KeyError) as err:
        raise UserError(f"{args.model}: not an int8 QDQ model this can rewrite ({err})") from None
    card = {k: v for k, v in src_card.items() if k != "weight_bits"}
    card.update({"file": args.out.name, "sha256": sha256_of(args.out), "bytes": args.out.stat().st_size,
                 "date": dt.date.today().isoformat(), "precision": what,
                 "derived_from": {"file": args.model.name, "sha256": src_card["sha256"]}})
    if bits is not None:
        card["weight_bits"] = bits
    card_path(args.out).write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote {args.out} and {card_path(args.out).name}: {what}")
    return 0


def _cmd_models(args) -> int:
    import datetime as dt

    from ys3am_edge.perception.session import card_path, sha256_of

    if args.models_command == "threshold":
        return _cmd_models_threshold(args)
    if args.models_command in ("requantize", "dequantize"):
        return _cmd_models_rewrite(args)
    m = args.model
    if not m.is_file():
        raise UserError(f"{m}: no such file")
    try:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(m), providers=["CPUExecutionProvider"])
    except Exception as err:  # noqa: BLE001 - ORT's own exception types
        raise UserError(f"{m}: onnxruntime cannot load it ({str(err).splitlines()[0]})") from None
    inp = sess.get_inputs()[0]
    path = card_path(m)
    stamp = {"sha256": sha256_of(m), "bytes": m.stat().st_size, "date": dt.date.today().isoformat()}
    old = None
    if path.exists() and not args.force:
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise UserError(f"{path}: exists but cannot be read ({err}); --force replaces it") from None
        if not args.update:  # a shipped card holds metrics, provenance and the operating threshold
            raise UserError(f"{path} exists ({len(old)} fields: {', '.join(sorted(old))[:120]}); --update refreshes "
                            "its sha256, bytes and date and keeps the rest, --force replaces it")
    if old is not None:
        card = {**old, "file": m.name, **stamp}
    else:
        card = {"file": m.name, **stamp, "model": args.note,
                "input": {"name": inp.name, "shape": [str(d) for d in inp.shape]},
                "outputs": [{"name": o.name, "shape": [str(d) for d in o.shape]} for o in sess.get_outputs()]}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(card, indent=2) + "\n")
    os.replace(tmp, path)
    if old is not None:
        print(f"updated {path}: sha256 {stamp['sha256'][:12]}, {stamp['bytes']} bytes, the rest kept")
        return 0
    print(f"wrote {path} (input {card['input']['shape']}, outputs {[o['shape'] for o in card['outputs']]})")
    return 0


def _cmd_doctor(args) -> int:
    from ys3am_edge.runtime.doctor import run_doctor

    return run_doctor(args.config, sys.stdout)


def _cmd_bridge(args) -> int:
    from ys3am_edge import cli_bridge

    return cli_bridge.run(args)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {"config": _cmd_config, "sim": _cmd_sim, "run": _cmd_run, "bench": lambda a: a.bench_run(a),
                "process": _cmd_process, "eval": _cmd_eval, "data": _cmd_data, "train": _cmd_train,
                "export": _cmd_export, "bridge": _cmd_bridge,
                "doctor": _cmd_doctor, "models": _cmd_models, "logs": lambda a: a.logs_run(a),
                "replay": lambda a: a.func(a)}
    try:
        return handlers[args.command](args)
    except UserError as err:
        sys.stderr.write(f"ys3am-edge: error: {err}\n")
        return err.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("ys3am-edge: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
