"""The segmenter on the harvester's drives: what the loop reads from each mask, and how steady it is.

Mask IoU did not predict the harvest loop (docs/perception-field.md §32): a segmenter 2 points
better by IoU made more false cuts and duplicates. The loop does not read a mask's overlap; it reads
its lowest rows (where the base is modelled, then checked against the soil), its top rows (the
length, then the grade) and its width (the section radii, then the radius gates), frame after
frame for each spear's track. This figure measures those three against the simulator's truth mask,
on sequence frames with each spear's true box as the prompt (the detector stays out of it), or
with the configured detector's boxes matched to the spears (`--detected-boxes`: how the segmenter
answers the boxes the loop gives it):

- `base_short_px`: true lowest row minus the mask's lowest row (> 0: the mask stops above the base);
- `tip_short_px`: the mask's top row minus the true top row (> 0: the mask starts below the tip);
- `width_ratio`: the mask's median row width over the true mask's, on the rows both cover;

each per spear-frame, and its change between consecutive frames of one spear (`*_jump`): a track
sees the jumps. Pixels, not millimetres: the figure compares segmenters on the same frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ys3am_edge.progress import Progress


@dataclass(frozen=True)
class MaskReading:
    """What the loop would read from one mask against the true one (pixels)."""

    iou: float
    base_short_px: float
    tip_short_px: float
    width_ratio: float


def read_mask(mask: np.ndarray, truth: np.ndarray) -> MaskReading | None:
    """`mask` and `truth` bool images of one spear. None when the truth is empty; an empty mask
    reads as missing the whole spear (IoU 0, both ends short by the true height, width 0)."""
    tv = np.nonzero(truth.any(axis=1))[0]
    if len(tv) == 0:
        return None
    height = float(tv[-1] - tv[0] + 1)
    mv = np.nonzero(mask.any(axis=1))[0]
    inter = float(np.logical_and(mask, truth).sum())
    union = float(np.logical_or(mask, truth).sum())
    if len(mv) == 0:
        return MaskReading(0.0, height, height, 0.0)
    both = np.intersect1d(tv, mv)
    if len(both):
        wm = float(np.median(mask[both].sum(axis=1)))
        wt = float(np.median(truth[both].sum(axis=1)))
        ratio = wm / wt if wt > 0 else float("nan")
    else:
        ratio = float("nan")
    return MaskReading(inter / union, float(tv[-1] - mv[-1]), float(mv[0] - tv[0]), ratio)


def summarise_readings(per_spear: dict[tuple, list[tuple[int, MaskReading]]]) -> dict:
    """`per_spear`: (sequence, spear id) -> [(frame, reading)]. Percentiles of each figure over the
    spear-frames, and of its jump between consecutive frames of one spear."""
    rows = [r for track in per_spear.values() for _, r in track]
    if not rows:
        return {"spear_frames": 0, "spears": 0}
    jumps: dict[str, list[float]] = {"base_short_px": [], "tip_short_px": [], "width_ratio": []}
    for track in per_spear.values():
        track = sorted(track, key=lambda t: t[0])
        for (k0, a), (k1, b) in zip(track, track[1:]):
            if k1 != k0 + 1:
                continue
            for key in jumps:
                d = abs(getattr(b, key) - getattr(a, key))
                if np.isfinite(d):
                    jumps[key].append(d)

    def pct(values, qs=(10, 50, 90)):
        v = np.asarray([x for x in values if np.isfinite(x)], float)
        return {f"p{q}": round(float(np.percentile(v, q)), 3) for q in qs} if len(v) else None

    base = [r.base_short_px for r in rows]
    return {
        "spear_frames": len(rows), "spears": len(per_spear),
        "mask_miou": round(float(np.mean([r.iou for r in rows])), 4),
        "base_short_px": pct(base), "base_short_over_5px": round(float(np.mean(np.asarray(base) > 5)), 4),
        "tip_short_px": pct([r.tip_short_px for r in rows]),
        "width_ratio": pct([r.width_ratio for r in rows]),
        "jumps": {k: pct(v, (50, 90)) for k, v in jumps.items()},
        "jump_pairs": len(jumps["base_short_px"]),
    }


def match_boxes(det_boxes: np.ndarray, scores: np.ndarray, true_boxes: np.ndarray, min_iou: float = 0.5
                ) -> dict[int, int]:
    """Detection index -> truth index, greedily by score, each truth at most once, box IoU at least
    `min_iou` (as `eval detect` counts a true positive)."""
    from ys3am_edge.eval.detect import iou_matrix

    if len(det_boxes) == 0 or len(true_boxes) == 0:
        return {}
    iou = iou_matrix(np.asarray(det_boxes, float), np.asarray(true_boxes, float))
    out: dict[int, int] = {}
    taken: set[int] = set()
    for i in np.argsort(-np.asarray(scores, float), kind="stable"):
        for j in np.argsort(-iou[i], kind="stable"):
            if iou[i, j] < min_iou:
                break
            if int(j) not in taken:
                out[int(i)] = int(j)
                taken.add(int(j))
                break
    return out


def text_summary(res: dict) -> str:
    """One line for a person; a figure that could not be taken (no spear-frame, no consecutive pair,
    no width both masks cover) reads n/a."""
    boxes = (f"detected boxes ({100 * res['boxes_matched']:.1f} % of the visible spear-frames matched)"
             if res.get("boxes") == "detected" else "true boxes")
    if not res.get("spear_frames"):
        return f"{boxes}: no spear-frames to read (no visible spear{' matched' if 'boxes_matched' in res else ''})"

    def q(fig, *keys):
        return "/".join("n/a" if fig is None else str(fig[f"p{k}"]) for k in keys)

    j = res["jumps"]
    return (f"{boxes}: {res['spear_frames']} spear-frames of {res['spears']} spears: mask mIoU "
            f"{res['mask_miou']:.4f}; base short p50/p90 {q(res['base_short_px'], 50, 90)} px "
            f"({100 * res['base_short_over_5px']:.1f} % over 5 px), tip short p50/p90 "
            f"{q(res['tip_short_px'], 50, 90)} px, width ratio p10/p50/p90 {q(res['width_ratio'], 10, 50, 90)}; "
            f"frame-to-frame jumps p50/p90 ({res['jump_pairs']} pairs): base {q(j['base_short_px'], 50, 90)} px, "
            f"tip {q(j['tip_short_px'], 50, 90)} px, width ratio {q(j['width_ratio'], 50, 90)}")


def eval_segment_sequences(model, seeds: list[tuple[int, int]], frames: int = 40, speed_mps: float = 0.2,
                           cfg=None, threads: int = 2, detected_boxes: bool = False) -> dict:
    """Render each drive (`seeds`: (seed, sequences)), segment every spear the labelling policy
    counts as visible from its true box (the frame's other true boxes its neighbours), read each
    mask against the truth. The harvest loop's frames: `eval harvest` renders the same ones.
    `detected_boxes`: the configured detector's boxes instead, at its operating threshold and view,
    all of them each other's neighbours as in the loop; each read against the spear it matches
    (IoU >= 0.5), and `boxes_matched` says what share of the visible spears had one."""
    from ys3am_edge.config import Config
    from ys3am_edge.eval.harvest import drive_settings, labelled
    from ys3am_edge.perception.segmenter import Segmenter
    from ys3am_edge.sim.sequence import render_sequence_frame

    cfg = cfg or Config()
    seg = Segmenter.open(model, threads=threads, require_card=False)
    perception = None
    if detected_boxes:
        from ys3am_edge.runtime.perception import Perception

        perception = Perception.from_config(cfg.models)
    visible = matched = 0
    seq, settings = drive_settings(cfg, frames, speed_mps)
    per_spear: dict[tuple, list[tuple[int, MaskReading]]] = {}
    progress = Progress(sum(n for _, n in seeds) * frames, "eval segment", "frames")
    for seed, n in seeds:
        for q in range(n):
            for k in range(frames):
                f = render_sequence_frame(seed, q, k, settings, seq)
                progress.update()
                ids = [s["id"] for s in f.truth["spears"] if labelled(s, cfg.sim)]
                truths, boxes = [], []
                for i in ids:
                    t = f.labels == i
                    vs, us = np.nonzero(t)
                    if len(vs) == 0:
                        continue
                    truths.append((i, t))
                    boxes.append((us.min(), vs.min(), us.max() + 1, vs.max() + 1))
                if not boxes:
                    continue
                visible += len(boxes)
                if perception is None:
                    pairs = list(zip(truths, seg(f.color, np.array(boxes, np.float32))))
                else:
                    dets = perception.detect(f.color)
                    det_boxes = np.array([d.box_xyxy for d in dets], np.float32).reshape(-1, 4)
                    hit = match_boxes(det_boxes, np.array([d.score for d in dets]), np.array(boxes, float))
                    masks = seg(f.color, det_boxes) if len(dets) else []
                    pairs = [(truths[j], masks[i]) for i, j in sorted(hit.items())]
                    matched += len(hit)
                for (i, t), m in pairs:
                    r = read_mask(m, t)
                    if r is not None:
                        per_spear.setdefault((seed, q, i), []).append((k, r))
    return {"model": str(model), "seeds": ",".join(f"{s}:{n}" for s, n in seeds), "frames_per_sequence": frames,
            "boxes": "detected" if detected_boxes else "true",
            **({"detector": str(cfg.models.detector), "boxes_matched": round(matched / max(visible, 1), 4)}
               if detected_boxes else {}),
            **summarise_readings(per_spear)}
