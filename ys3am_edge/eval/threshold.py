"""The operating threshold of a detector: the confidence the runtime cuts at, chosen on a labelled
dataset by a stated rule and written into the model card as `operating_threshold`.

Rules (`--rule`):
- `best-f1`: the confidence with the highest F1 at the IoU (ties: the higher confidence);
- `precision>=P`: the lowest confidence whose precision is at least P (the most recall at that precision);
- `recall>=R`: the highest confidence whose recall is at least R (the most precision at that recall).

The chosen score is shortened to the fewest decimals that keep the same detections (rounded down,
never past the next lower score) and the precision and recall stored are measured again at that
value, so the card states exactly what `eval detect --conf <card value>` prints. The card's other
keys are left as they were and this is checked after writing; the card's sha256 is that of the
.onnx file, so rewriting the card is safe.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import re
from pathlib import Path

import numpy as np

from ys3am_edge.errors import UserError
from ys3am_edge.eval.detect import pr_curve, prf_at

CONF_RANGE = (0.01, 0.99)  # what `models.confidence` accepts
_RULE = re.compile(r"^(precision|recall)\s*>=?\s*([0-9]*\.?[0-9]+)$")


def parse_rule(text: str) -> tuple[str, float | None]:
    """('best-f1', None), ('precision', P) or ('recall', R); else a one-line UserError."""
    t = text.strip().lower()
    if t in ("best-f1", "f1", "best_f1"):
        return "best-f1", None
    m = _RULE.match(t)
    if m:
        v = float(m.group(2))
        if 0.0 < v <= 1.0:
            return m.group(1), v
    raise UserError(f"--rule {text!r}: expected best-f1, precision>=P or recall>=R with P, R in (0, 1]")


def describe_rule(kind: str, value: float | None, iou: float) -> str:
    if kind == "best-f1":
        return f"best F1 at IoU {iou:g}"
    return f"lowest confidence with precision >= {value:g} at IoU {iou:g}" if kind == "precision" else \
        f"highest confidence with recall >= {value:g} at IoU {iou:g}"


def choose(scores: np.ndarray, hits: np.ndarray, n_gt: int, kind: str, value: float | None) -> float:
    """The confidence the rule picks (already rounded and clipped to CONF_RANGE)."""
    if n_gt == 0:
        raise UserError("the dataset has no labelled instances: no threshold can be chosen on it")
    rec, prec, thr = pr_curve(scores, hits, n_gt)
    ok = (thr >= CONF_RANGE[0]) & (thr <= 1.0)
    rec, prec, thr = rec[ok], prec[ok], thr[ok]
    if len(thr) == 0:
        raise UserError(f"no detection scored at least {CONF_RANGE[0]}: no threshold can be chosen")
    if kind == "best-f1":
        f1 = np.where(prec + rec > 0, 2 * prec * rec / np.maximum(prec + rec, 1e-12), 0.0)
        i = int(np.argmax(f1))  # thresholds are in descending order: the first maximum is the highest conf
    elif kind == "precision":
        good = np.nonzero(prec >= value - 1e-12)[0]
        if len(good) == 0:
            raise UserError(f"no confidence reaches precision {value:g} on this data (best {prec.max():.3f})")
        i = int(good[-1])
    else:
        good = np.nonzero(rec >= value - 1e-12)[0]
        if len(good) == 0:
            raise UserError(f"no confidence reaches recall {value:g} on this data (best {rec.max():.3f})")
        i = int(good[0])
    return _short_value(float(thr[i]), float(thr[i + 1]) if i + 1 < len(thr) else 0.0)


def _short_value(score: float, below: float) -> float:
    """The value with the fewest decimals in (below, score]: cutting there keeps exactly the same
    detections as cutting at `score`. Clipped to CONF_RANGE."""
    conf = score
    for d in range(2, 7):
        c = math.floor(score * 10**d) / 10**d
        if c > below:
            conf = c
            break
    return float(min(max(conf, CONF_RANGE[0]), CONF_RANGE[1]))


def operating_threshold(scores: np.ndarray, hits: np.ndarray, n_gt: int, rule: str, iou: float,
                        chosen_on: str, images: int, view_width: int) -> dict:
    """The card's `operating_threshold` object for `rule` on the pooled detections of a dataset.
    `view_width`: the frame width the detector saw (the tiled view, or its input width for one
    pass): scores differ between views, so the card says which one the threshold was chosen at."""
    kind, value = parse_rule(rule)
    conf = choose(scores, hits, n_gt, kind, value)
    at = prf_at(scores, hits, n_gt, conf)
    return {"conf": conf, "rule": describe_rule(kind, value, iou), "iou": iou,
            "chosen_on": f"{chosen_on} ({images} images, {n_gt} labelled instances)",
            "precision": round(at["precision"], 4), "recall": round(at["recall"], 4), "f1": round(at["f1"], 4),
            "tp": at["tp"], "fp": at["fp"], "fn": at["fn"], "date": dt.date.today().isoformat(),
            "view_width": int(view_width)}


def write_into_card(model: Path, threshold: dict) -> Path:
    """Put `threshold` into the model card as `operating_threshold` (the model file is checked against
    the card's sha256 first); every other key must read back unchanged."""
    from ys3am_edge.perception.session import card_path, load_card

    card = load_card(model, require=True)
    before = {k: v for k, v in card.items() if k != "operating_threshold"}
    card["operating_threshold"] = threshold
    path = card_path(model)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(card, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise UserError(f"model card {path}: cannot write ({err})") from None
    after = json.loads(path.read_text())
    if {k: v for k, v in after.items() if k != "operating_threshold"} != before or \
            after.get("operating_threshold") != threshold:
        raise UserError(f"model card {path}: read back differently after writing the threshold")
    return path
