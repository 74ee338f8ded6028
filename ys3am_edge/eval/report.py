"""`eval detect --report DIR`: what the detection numbers look like, drawn with OpenCV only.

Writes into DIR:
- `pr.png`: precision-recall curves at the evaluation IoU and at IoU 0.2, AP in the legend, the
  operating point (the chosen confidence) marked on each;
- `worst-misses.png` / `worst-false-positives.png`: contact sheets of the images with the most
  missed labels / unmatched detections at the chosen confidence. Detections are amber boxes with
  their score, labelled ground truth is magenta; matched ones are thin solid lines, unmatched ones
  (false positives, misses) thick, dashed and tagged. With a segmenter, its masks of the detections
  are outlined in green. The file name is on each tile;
- `per-image.csv`: per image n_gt, n_det, tp, fp, fn at the chosen confidence (their sums are the
  counts behind the printed precision and recall), for checking false positives by eye;
- `report.md`: the numbers, with links to the pictures.

Only the per-image boxes and scores are kept during the evaluation; the few images on the sheets
are read again from disk when the sheets are drawn.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.eval.detect import DetectRun, match_pairs, pooled, pr_curve, prf_at

FONT = cv2.FONT_HERSHEY_SIMPLEX
# BGR
DET = (0, 170, 255)  # amber: detections
GT = (200, 0, 200)  # magenta: labelled ground truth
MASK = (60, 220, 60)  # green: segmenter mask outlines
CURVES = ((190, 100, 20), (20, 120, 240))  # evaluation IoU (blue), IoU 0.2 (orange)
PR_SIZE = (960, 720)  # width, height of pr.png
TILE = (384, 288)  # image area of one contact-sheet tile
CAPTION = 22  # caption strip above each tile
HEADER = 62  # title and legend strip of a sheet
COLUMNS = 4


def check_writable(folder: Path) -> None:
    """Create `folder` and prove a file can be written there, before minutes of evaluation."""
    folder = Path(folder)
    probe = folder / ".ys3am-write-test"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise UserError(f"--report {folder}: cannot write there ({err.strerror or err})") from None


def _write_png(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise UserError(f"{path}: cannot write")


def _fit_text(text: str, width: int, scale: float, thick: int = 1) -> str:
    """`text` shortened (from the left, as paths are) until it fits `width` pixels."""
    if cv2.getTextSize(text, FONT, scale, thick)[0][0] <= width:
        return text
    while len(text) > 4 and cv2.getTextSize("..." + text, FONT, scale, thick)[0][0] > width:
        text = text[1:]
    return "..." + text


def _label(img: np.ndarray, text: str, org: tuple[int, int], color, scale: float = 0.4,
           bg=(255, 255, 255)) -> None:
    """Text on a filled box, `org` its lower-left corner (kept inside the image)."""
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    x = int(min(max(org[0], 0), img.shape[1] - tw - 2))
    y = int(min(max(org[1], th + 2), img.shape[0] - base))
    cv2.rectangle(img, (x - 1, y - th - 2), (x + tw + 1, y + base), bg, -1)
    cv2.putText(img, text, (x, y), FONT, scale, color, 1, cv2.LINE_AA)


def _dashed_rect(img: np.ndarray, p0, p1, color, thick: int, dash: int = 6) -> None:
    x0, y0 = p0
    x1, y1 = p1
    for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
        length = math.hypot(b[0] - a[0], b[1] - a[1])
        n = max(int(length // dash), 1)
        for k in range(0, n, 2):
            t0, t1 = k / n, min((k + 1) / n, 1.0)
            q0 = (int(round(a[0] + (b[0] - a[0]) * t0)), int(round(a[1] + (b[1] - a[1]) * t0)))
            q1 = (int(round(a[0] + (b[0] - a[0]) * t1)), int(round(a[1] + (b[1] - a[1]) * t1)))
            cv2.line(img, q0, q1, color, thick, cv2.LINE_AA)


# --- precision-recall plot ---------------------------------------------------------------------
def draw_pr(curves: list[dict], title: str, note: str = "") -> np.ndarray:
    """A PR plot (BGR, PR_SIZE). Each curve: {label, recall, precision, color, op: (recall, precision),
    op_label}."""
    w, h = PR_SIZE
    img = np.full((h, w, 3), 255, np.uint8)
    x0, x1, y0, y1 = 90, w - 30, 64, h - 78  # plot area (y0 top)

    def px(r, p):
        return int(round(x0 + r * (x1 - x0))), int(round(y1 - p * (y1 - y0)))

    for k in range(11):
        v = k / 10
        gx, _ = px(v, 0)
        _, gy = px(0, v)
        grey = (200, 200, 200) if k % 5 else (160, 160, 160)
        cv2.line(img, (gx, y0), (gx, y1), grey, 1)
        cv2.line(img, (x0, gy), (x1, gy), grey, 1)
        t = f"{v:.1f}"
        (tw, th), _ = cv2.getTextSize(t, FONT, 0.5, 1)
        cv2.putText(img, t, (gx - tw // 2, y1 + th + 8), FONT, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
        cv2.putText(img, t, (x0 - tw - 8, gy + th // 2), FONT, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    (tw, th), _ = cv2.getTextSize("recall", FONT, 0.65, 1)
    cv2.putText(img, "recall", ((x0 + x1 - tw) // 2, h - 22), FONT, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    (tw, th), base = cv2.getTextSize("precision", FONT, 0.65, 1)
    strip = np.full((th + base + 4, tw + 4, 3), 255, np.uint8)
    cv2.putText(strip, "precision", (2, th + 2), FONT, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    sy = (y0 + y1 - strip.shape[0]) // 2
    img[sy:sy + strip.shape[0], 14:14 + strip.shape[1]] = strip
    cv2.putText(img, _fit_text(title, w - 40, 0.6), (20, 28), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    if note:
        cv2.putText(img, _fit_text(note, w - 40, 0.45), (20, 50), FONT, 0.45, (70, 70, 70), 1, cv2.LINE_AA)

    for c in curves:
        r, p = np.asarray(c["recall"], float), np.asarray(c["precision"], float)
        if len(r):
            pts = np.array([px(a, b) for a, b in zip(np.r_[0.0, r], np.r_[p[0], p])], np.int32)
            cv2.polylines(img, [pts], False, c["color"], 2, cv2.LINE_AA)
    for k, c in enumerate(curves):
        if c.get("op") is not None:
            ox, oy = px(*c["op"])
            cv2.circle(img, (ox, oy), 8, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.circle(img, (ox, oy), 6, c["color"], -1, cv2.LINE_AA)
            # the first curve's label below the point, the second's above: they do not cover each other
            _label(img, c["op_label"], (ox + 12, oy + 24 if k == 0 else oy - 10), c["color"], 0.5)
    # legend, lower left of the plot area
    rows = [(c["color"], c["label"]) for c in curves] + [(None, "operating point: the chosen confidence")]
    lh, lw = 26, 16 + max(cv2.getTextSize(t, FONT, 0.55, 1)[0][0] for _, t in rows) + 50
    lx, ly = x0 + 14, y1 - 14 - lh * len(rows)
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh * len(rows) + 6), (255, 255, 255), -1)
    cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh * len(rows) + 6), (90, 90, 90), 1)
    for k, (color, text) in enumerate(rows):
        cy = ly + 18 + k * lh
        if color is None:
            cv2.circle(img, (lx + 26, cy - 5), 6, (0, 0, 0), -1, cv2.LINE_AA)
        else:
            cv2.line(img, (lx + 10, cy - 5), (lx + 42, cy - 5), color, 3, cv2.LINE_AA)
        cv2.putText(img, text, (lx + 52, cy), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return img


# --- overlay tiles and contact sheets -----------------------------------------------------------
def draw_tile(bgr: np.ndarray, name: str, boxes: np.ndarray, scores: np.ndarray, det_hit: np.ndarray,
              gt: np.ndarray, gt_hit: np.ndarray, masks: np.ndarray | None, counts: dict) -> np.ndarray:
    """One tile (CAPTION + TILE[1]) x TILE[0]: the image scaled to fit, overlays drawn at tile scale."""
    tw, th = TILE
    h, w = bgr.shape[:2]
    s = min(tw / w, th / h)
    nw, nh = max(int(round(w * s)), 1), max(int(round(h * s)), 1)
    ox, oy = (tw - nw) // 2, (th - nh) // 2
    area = np.full((th, tw, 3), 60, np.uint8)
    area[oy:oy + nh, ox:ox + nw] = cv2.resize(bgr, (nw, nh), interpolation=cv2.INTER_AREA)

    def to_tile(b):
        return (int(round(b[0] * s + ox)), int(round(b[1] * s + oy))), (int(round(b[2] * s + ox)),
                                                                         int(round(b[3] * s + oy)))

    if masks is not None:
        for m in masks:
            contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            scaled = [np.round(c.astype(float) * s + [ox, oy]).astype(np.int32) for c in contours]
            cv2.polylines(area, scaled, True, MASK, 1, cv2.LINE_AA)
    for b, ok in zip(gt, gt_hit):
        p0, p1 = to_tile(b)
        if ok:
            cv2.rectangle(area, p0, p1, GT, 1, cv2.LINE_AA)
        else:
            _dashed_rect(area, p0, p1, GT, 2)
            _label(area, "miss", (p0[0], p1[1] + 12), (255, 255, 255), 0.35, bg=GT)
    for b, sc, ok in sorted(zip(boxes, scores, det_hit), key=lambda t: t[1]):  # most confident on top
        p0, p1 = to_tile(b)
        if ok:
            cv2.rectangle(area, p0, p1, DET, 1, cv2.LINE_AA)
            _label(area, f"{sc:.2f}", (p0[0], p0[1] - 2), (0, 0, 0), 0.35, bg=DET)
        else:
            _dashed_rect(area, p0, p1, DET, 2)
            _label(area, f"FP {sc:.2f}", (p0[0], p0[1] - 2), (0, 0, 0), 0.35, bg=DET)
    cap = np.full((CAPTION, tw, 3), 235, np.uint8)
    stats = f"gt {counts['n_gt']} det {counts['n_det']} fp {counts['fp']} fn {counts['fn']}"
    sw = cv2.getTextSize(stats, FONT, 0.38, 1)[0][0]
    cv2.putText(cap, _fit_text(name, tw - sw - 14, 0.38), (4, 15), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(cap, stats, (tw - sw - 4, 15), FONT, 0.38, (0, 0, 110), 1, cv2.LINE_AA)
    tile = np.vstack([cap, area])
    cv2.rectangle(tile, (0, 0), (tw - 1, tile.shape[0] - 1), (255, 255, 255), 1)
    return tile


def contact_sheet(tiles: list[np.ndarray], title: str, empty_note: str) -> np.ndarray:
    """Tiles in rows of COLUMNS under a title and a colour legend; width COLUMNS * TILE[0]."""
    tw, th = TILE[0], TILE[1] + CAPTION
    width = COLUMNS * tw
    rows = max(math.ceil(len(tiles) / COLUMNS), 1)
    sheet = np.full((HEADER + rows * th, width, 3), 40, np.uint8)
    sheet[:HEADER] = 255
    cv2.putText(sheet, _fit_text(title, width - 20, 0.55), (10, 22), FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    x = 10
    for color, text, dashed in ((DET, "detection (score), matched", False), (DET, "false positive", True),
                                (GT, "label, matched", False), (GT, "label missed", True),
                                (MASK, "segmenter mask", False)):
        if dashed:
            _dashed_rect(sheet, (x, 38), (x + 26, 52), color, 2, 4)
        else:
            cv2.rectangle(sheet, (x, 38), (x + 26, 52), color, 1 if color != MASK else 2, cv2.LINE_AA)
        cv2.putText(sheet, text, (x + 32, 50), FONT, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        x += 32 + cv2.getTextSize(text, FONT, 0.42, 1)[0][0] + 22
    if not tiles:
        cv2.putText(sheet, empty_note, (20, HEADER + th // 2), FONT, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    for k, t in enumerate(tiles):
        r, c = divmod(k, COLUMNS)
        sheet[HEADER + r * th:HEADER + (r + 1) * th, c * tw:(c + 1) * tw] = t
    return sheet


# --- the report -------------------------------------------------------------------------------
def per_image_counts(run: DetectRun, iou: float, conf: float) -> list[dict]:
    """Per readable image: counts at `conf`, and the match flags the sheets draw."""
    out = []
    for r in run.images:
        sel = r.scores >= conf
        det_hit, gt_hit = match_pairs(r.boxes[sel], r.scores[sel], r.gt, iou)
        tp = int(det_hit.sum())
        out.append({"image": str(run.dataset.samples[r.sample].image), "n_gt": len(r.gt), "n_det": int(sel.sum()),
                    "tp": tp, "fp": int(sel.sum()) - tp, "fn": len(r.gt) - tp, "result": r, "sel": sel,
                    "det_hit": det_hit, "gt_hit": gt_hit})
    return out


def _sheet(rows: list[dict], run: DetectRun, title: str, empty_note: str) -> np.ndarray:
    tiles = []
    for row in rows:
        r = row["result"]
        bgr = cv2.imread(row["image"], cv2.IMREAD_COLOR)
        if bgr is None:  # gone since the evaluation read it
            bgr = np.zeros((r.height, r.width, 3), np.uint8)
        boxes, scores = r.boxes[row["sel"]], r.scores[row["sel"]]
        masks = None
        if run.segmenter is not None and len(boxes):
            masks = run.segmenter(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), boxes)
        tiles.append(draw_tile(bgr, Path(row["image"]).name, boxes, scores, row["det_hit"], r.gt, row["gt_hit"],
                               masks, row))
    return contact_sheet(tiles, title, empty_note)


def write_report(out_dir: Path, run: DetectRun, res: dict, *, model: Path, data: str, conf_source: str,
                 worst: int = 12) -> dict[str, Path]:
    """Write the pictures, the per-image table and report.md into `out_dir` (see the module doc)."""
    out_dir = Path(out_dir)
    check_writable(out_dir)
    iou, conf = res["iou"], res["conf"]
    files = {k: out_dir / n for k, n in (("pr", "pr.png"), ("misses", "worst-misses.png"),
                                         ("fps", "worst-false-positives.png"), ("csv", "per-image.csv"),
                                         ("md", "report.md"), ("fp_list", "false-positives.json"))}
    # PR curves
    curves = []
    for k, (t, ap_key) in enumerate(((iou, "map50"), (0.2, "map20"))):
        scores, hits, n_gt = pooled(run.per_image(), t)
        rec, prec, _ = pr_curve(scores, hits, n_gt)
        at = prf_at(scores, hits, n_gt, conf)
        ap = res[ap_key]
        curves.append({"label": f"IoU {t:g}: AP {ap:.3f}" if ap is not None else f"IoU {t:g}: AP n/a",
                       "recall": rec if n_gt else [], "precision": prec if n_gt else [], "color": CURVES[k],
                       "op": (at["recall"], at["precision"]) if n_gt else None,
                       "op_label": f"conf {conf:g}: P {at['precision']:.3f} R {at['recall']:.3f}"})
    title = f"{Path(model).name} on {data}"
    note = (f"{res['images']} images, {res['instances']} labelled instances; operating point at conf {conf:g} "
            f"({conf_source})")
    _write_png(files["pr"], draw_pr(curves, title, note))

    rows = per_image_counts(run, iou, conf)
    with open(files["csv"], "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["image", "n_gt", "n_det", "tp", "fp", "fn"])
        for row in rows:
            wr.writerow([row["image"], row["n_gt"], row["n_det"], row["tp"], row["fp"], row["fn"]])

    def fp_max(row):
        miss = ~row["det_hit"]
        return float(row["result"].scores[row["sel"]][miss].max()) if miss.any() else 0.0

    misses = sorted((r for r in rows if r["fn"]), key=lambda r: (-r["fn"], -r["fn"] / max(r["n_gt"], 1), r["image"]))
    fps = sorted((r for r in rows if r["fp"]), key=lambda r: (-r["fp"], -fp_max(r), r["image"]))
    at = f"at conf {conf:g}, IoU {iou:g}"
    _write_png(files["misses"], _sheet(misses[:worst], run, f"Most missed labels {at}: {min(len(misses), worst)} of "
                                       f"{len(misses)} images with misses, most misses first", "no missed label"))
    _write_png(files["fps"], _sheet(fps[:worst], run, f"Most false positives {at}: {min(len(fps), worst)} of "
                                    f"{len(fps)} images with false positives, most first", "no false positive"))
    from ys3am_edge.eval.corrections import false_positive_list

    files["fp_list"].write_text(json.dumps({
        "model": str(model), "data": data, "iou": iou, "conf": conf,
        "how": "set each verdict to \"spear\" (a real spear the labels miss) or \"not_spear\"; then "
               "eval detect --corrections THIS_FILE (see ys3am_edge/eval/corrections.py)",
        "false_positives": false_positive_list(run, iou, conf)}, indent=1) + "\n")
    files["md"].write_text(_markdown(res, rows, misses[:worst], fps[:worst], run, model, data, conf_source, files))
    return files


def _f4(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def _markdown(res, rows, misses, fps, run, model, data, conf_source, files) -> str:
    iou, conf = res["iou"], res["conf"]
    lines = [f"# Detection report: `{Path(model).name}`", "",
             f"Data `{data}`: {res['images']} images read, {res['instances']} labelled instances"
             + (f", {res['unreadable_images']} images unreadable" if res.get("unreadable_images") else "")
             + (f", {res['skipped_label_lines']} label lines skipped" if res.get("skipped_label_lines") else "")
             + ".", f"Matching at IoU {iou:g}; operating point conf {conf:g} ({conf_source}).", "",
             f"| P | R | F1 | TP | FP | FN | AP (IoU {iou:g}) | AP (IoU 0.2) | mask mIoU |",
             "|---|---|---|---|---|---|---|---|---|",
             f"| {res['precision']:.4f} | {res['recall']:.4f} | {res['f1']:.4f} | {res['tp']} | {res['fp']} | "
             f"{res['fn']} | {_f4(res['map50'])} | {_f4(res['map20'])} | "
             + (f"{res['mask_miou']:.4f} ({res['mask_instances']} spears)" if res.get("mask_miou") is not None
                else "n/a") + " |", "",
             "| conf | P | R | F1 |", "|---|---|---|---|"]
    lines += [f"| {r['conf']:.1f} | {r['precision']:.4f} | {r['recall']:.4f} | {r['f1']:.4f} |"
              for r in res["per_conf"]]
    lines += ["", f"![precision-recall]({files['pr'].name})", "",
              f"- [{files['misses'].name}]({files['misses'].name}): the images with the most missed labels",
              f"- [{files['fps'].name}]({files['fps'].name}): the images with the most false positives "
              "(with incomplete labels, many are unlabelled spears: look before counting them)",
              f"- [{files['csv'].name}]({files['csv'].name}): n_gt, n_det, tp, fp, fn of every image at conf "
              f"{conf:g}", "",
              "On the sheets: amber boxes are detections with their score, magenta boxes are labels; thin solid "
              "lines are matched, thick dashed ones are unmatched (FP, miss); green outlines are the "
              "segmenter's masks" + ("" if run.segmenter is not None else " (none here: no --segmenter given)") + ".",
              ""]
    for head, sel in (("Most missed labels", misses), ("Most false positives", fps)):
        lines += [f"## {head}", ""]
        if not sel:
            lines += ["None.", ""]
            continue
        lines += ["| image | n_gt | n_det | tp | fp | fn |", "|---|---|---|---|---|---|"]
        lines += [f"| `{r['image']}` | {r['n_gt']} | {r['n_det']} | {r['tp']} | {r['fp']} | {r['fn']} |" for r in sel]
        lines.append("")
    if run.unreadable:
        lines += ["## Unreadable images", ""] + [f"- `{p}`" for p in run.unreadable[:50]]
        if len(run.unreadable) > 50:
            lines.append(f"- ... and {len(run.unreadable) - 50} more")
        lines.append("")
    return "\n".join(lines)
