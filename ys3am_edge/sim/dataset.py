"""Write simulated frames to disk: per-frame files, a YOLO-seg dataset and COCO JSON.

Layout of an output folder (every file is a pure function of the arguments, so the same seed
gives the same bytes):

    manifest.json              what made it: generator, version, seed, count, settings
    intrinsics.json            the color intrinsics (RealSense fields), shared by all frames
    frames/NNNNNN.color.png    RGB (stored as PNG, 8-bit)
    frames/NNNNNN.depth.png    uint16, 1 mm units: what a D435i would deliver (0 = invalid)
    frames/NNNNNN.depth_true.png  uint16, 0.1 mm units: noise-free depth (0 = sky, or beyond 6.55 m)
    frames/NNNNNN.labels.png   uint16 instance labels: 0 background, k = spear k
    frames/NNNNNN.negatives.png  uint16 labels of the explicit negatives: k = truth["negatives"][k-1]
                               (mother stalks); never exported as spears
    frames/NNNNNN.json         ground truth (camera optical frame, metres; see README)
    yolo/images/NNNNNN.png     hard link to the color frame
    yolo/labels/NNNNNN.txt     `0 x1 y1 x2 y2 ...` polygons normalised to [0, 1]
    yolo/data.yaml             for YOLO tools
    coco.json                  COCO instance segmentation, file names relative to this folder
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge import __version__
from ys3am_edge.errors import UserError
from ys3am_edge.sim.render import DEPTH_TRUE_SCALE, RenderSettings, SimFrame

GENERATOR = "ys3am-edge sim"
CATEGORY = {"id": 1, "name": "asparagus_spear", "supercategory": "plant"}


@dataclass(frozen=True)
class LabelPolicy:
    """Which spears become YOLO/COCO labels (all stay in the per-frame truth)."""

    min_visible_fraction: float = 1 / 3
    min_visible_pixels: int = 40


def frame_stem(index: int) -> str:
    return f"{index:06d}"


def claim_output(out: Path, overwrite: bool, generator: str, what: str, folders: tuple, files: tuple) -> None:
    """Refuse to write into a folder holding anything but a previous output of `generator` (its
    manifest says so); with `overwrite`, clear that output's `folders` and `files` first."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        manifest = out / "manifest.json"
        ours = False
        if manifest.exists():
            try:
                ours = json.loads(manifest.read_text()).get("generator") == generator
            except (json.JSONDecodeError, OSError):
                ours = False
        if not ours:
            raise UserError(f"--out {out}: folder is not empty and is not a {what} output; choose another folder")
        if not overwrite:
            raise UserError(f"--out {out}: holds a previous {what} output; pass --overwrite to replace it")
        for name in folders:
            shutil.rmtree(out / name, ignore_errors=True)
        for name in files:
            (out / name).unlink(missing_ok=True)


def prepare_output(out: Path, overwrite: bool) -> None:
    """Refuse to write into a folder holding anything but a previous simulator output."""
    claim_output(out, overwrite, GENERATOR, "simulator", ("frames", "yolo"),
                 ("coco.json", "manifest.json", "intrinsics.json"))
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "yolo" / "images").mkdir(parents=True, exist_ok=True)
    (out / "yolo" / "labels").mkdir(parents=True, exist_ok=True)


def _write_png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise OSError(f"cannot encode {path}")
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(buf.tobytes())
    os.replace(tmp, path)


def mask_polygons(mask: np.ndarray, epsilon_px: float = 0.7) -> list[np.ndarray]:
    """Outer contours of a binary mask as (K,2) float arrays, simplified, largest first."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    polys = []
    for c in sorted(contours, key=cv2.contourArea, reverse=True):
        c = cv2.approxPolyDP(c, epsilon_px, True).reshape(-1, 2)
        if len(c) >= 3:
            polys.append(c.astype(np.float64))
    return polys


def merge_polygons(polys: list[np.ndarray]) -> np.ndarray:
    """One polygon from several (a spear cut in two by an occluder): each further piece is joined
    to the growing outline by a zero-width bridge between their closest vertices, as YOLO-seg
    needs a single polygon per instance."""
    merged = polys[0]
    for p in polys[1:]:
        d = np.linalg.norm(merged[:, None, :] - p[None, :, :], axis=2)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        piece = np.vstack([p[j:], p[: j + 1]])
        merged = np.vstack([merged[: i + 1], piece, merged[i:]])
    return merged


def labelled_spears(frame: SimFrame, policy: LabelPolicy) -> list[dict]:
    return [s for s in frame.truth["spears"]
            if s["visible_fraction"] >= policy.min_visible_fraction
            and s["visible_pixels"] >= policy.min_visible_pixels]


def write_frame(out: Path, frame: SimFrame, policy: LabelPolicy) -> dict:
    """Write one frame's files; return its COCO image entry and annotations (ids filled later)."""
    stem = frame_stem(frame.index)
    fdir = out / "frames"
    color_path = fdir / f"{stem}.color.png"
    _write_png(color_path, cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
    _write_png(fdir / f"{stem}.depth.png", frame.depth)
    z = frame.depth_true
    units = np.round(np.where(np.isfinite(z), z, 0.0) / DEPTH_TRUE_SCALE)
    # Farther than the 16-bit range (far soil and film in low views) is written as 0, not clipped.
    true_units = np.where(np.isfinite(z) & (units <= 65535), units, 0)
    _write_png(fdir / f"{stem}.depth_true.png", true_units.astype(np.uint16))
    _write_png(fdir / f"{stem}.labels.png", frame.labels)
    negatives = frame.negatives if frame.negatives is not None else np.zeros_like(frame.labels)
    _write_png(fdir / f"{stem}.negatives.png", negatives)
    truth = dict(frame.truth)
    truth["files"] = {"color": f"frames/{stem}.color.png", "depth": f"frames/{stem}.depth.png",
                      "depth_true": f"frames/{stem}.depth_true.png", "labels": f"frames/{stem}.labels.png",
                      "negatives": f"frames/{stem}.negatives.png"}
    tmp = fdir / f"{stem}.json.tmp"
    tmp.write_text(json.dumps(truth, indent=1, sort_keys=True))
    os.replace(tmp, fdir / f"{stem}.json")

    h, w = frame.labels.shape
    img_link = out / "yolo" / "images" / f"{stem}.png"
    img_link.unlink(missing_ok=True)
    try:
        os.link(color_path, img_link)
    except OSError:
        shutil.copyfile(color_path, img_link)
    yolo_lines, annotations = [], []
    for spear in labelled_spears(frame, policy):
        polys = mask_polygons(frame.labels == spear["id"])
        if not polys:
            continue
        merged = merge_polygons(polys)
        norm = merged / np.array([w, h], float)
        yolo_lines.append("0 " + " ".join(f"{v:.6f}" for v in norm.reshape(-1)))
        x0, y0, x1, y1 = spear["visible_box"]
        annotations.append({
            "category_id": CATEGORY["id"], "iscrowd": 0, "area": spear["visible_pixels"],
            "bbox": [x0, y0, x1 - x0, y1 - y0],
            "segmentation": [[round(float(v), 2) for v in p.reshape(-1)] for p in polys],
            "spear_id": spear["id"], "visible_fraction": spear["visible_fraction"],
            "amodal_bbox": _xywh(spear["amodal_box"]),
        })
    tmp = out / "yolo" / "labels" / f"{stem}.txt.tmp"
    tmp.write_text("".join(line + "\n" for line in yolo_lines))
    os.replace(tmp, out / "yolo" / "labels" / f"{stem}.txt")
    image = {"id": frame.index + 1, "file_name": f"frames/{stem}.color.png", "width": w, "height": h,
             "weather": frame.weather, "view": frame.view}
    return {"image": image, "annotations": annotations, "spears": len(frame.truth["spears"]),
            "labelled": len(annotations), "negatives": len(frame.truth.get("negatives", [])),
            "low_view": frame.view == "low"}


def _xywh(box):
    return None if box is None else [box[0], box[1], box[2] - box[0], box[3] - box[1]]


def write_index(out: Path, seed: int, count: int, settings: RenderSettings, policy: LabelPolicy,
                per_frame: list[dict], intrinsics: dict, sequence: dict | None = None) -> None:
    """manifest.json, intrinsics.json, yolo/data.yaml and coco.json, once all frames exist."""
    per_frame = sorted(per_frame, key=lambda r: r["image"]["id"])
    images, annotations = [], []
    for r in per_frame:
        images.append(r["image"])
        for a in r["annotations"]:
            annotations.append({"id": len(annotations) + 1, "image_id": r["image"]["id"], **a})
    coco = {"info": {"description": "ys3am-edge simulated D435i asparagus bed", "version": __version__},
            "licenses": [], "categories": [CATEGORY], "images": images, "annotations": annotations}
    (out / "coco.json").write_text(json.dumps(coco, separators=(",", ":"), sort_keys=True))
    (out / "intrinsics.json").write_text(json.dumps(intrinsics, indent=2) + "\n")
    (out / "yolo" / "data.yaml").write_text(
        "# YOLO-seg dataset written by ys3am-edge sim; no separate validation split here.\n"
        f"path: {out.resolve() / 'yolo'}\ntrain: images\nval: images\nnames:\n  0: asparagus_spear\n")
    settings_d = asdict(settings)
    settings_d["augment"] = list(settings.augment)
    manifest = {"generator": GENERATOR, "version": __version__, "seed": seed, "count": count,
                "settings": settings_d, "label_policy": asdict(policy),
                "spears": sum(r["spears"] for r in per_frame),
                "labelled_instances": len(annotations),
                "negatives": sum(r.get("negatives", 0) for r in per_frame),
                "negatives_policy": "mother stalks are listed in each frame's truth (negatives) and "
                                    "frames/NNNNNN.negatives.png; YOLO and COCO hold spears only (class 0)",
                "low_view_frames": sum(1 for r in per_frame if r.get("low_view"))}
    if sequence is not None:
        manifest["sequence"] = sequence  # frames/NNNNNN: frame NNNNNN % count of sequence NNNNNN // count
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
