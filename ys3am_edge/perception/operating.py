"""Which confidence the runtime cuts at, and where that value came from.

`models.confidence` (the detector's score floor) and `harvest.min_confidence` (the least score a
spear needs to become a cut target) are optional in the config. Set there, the config wins. Not
set, both take the detector model card's `operating_threshold.conf` (written by
`ys3am-edge models threshold --write`); a card without one leaves the built-in fallbacks
(0.3 and 0.4, `ys3am_edge.config`). `models.detector_view_width_px` works the same way with the
card's `view_width_px`, the view the detector was trained for (`train detector --view-width`); a
card without one means the model's input width, one letterboxed pass.
"""

from __future__ import annotations

import math

from ys3am_edge.config import CONFIDENCE_FALLBACK, MIN_CONFIDENCE_FALLBACK
from ys3am_edge.errors import UserError


def card_conf(card: dict | None, where: str = "detector model card") -> float | None:
    """`operating_threshold.conf` of a card, checked; None when the card (or the key) is absent."""
    if not card or "operating_threshold" not in card:
        return None
    ot = card["operating_threshold"]
    c = ot.get("conf") if isinstance(ot, dict) else None
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) or not 0.01 <= c <= 0.99:
        raise UserError(f"{where}: operating_threshold.conf = {c!r} is not a number in [0.01, 0.99]")
    return float(c)


def _card_source(card: dict, where: str) -> str:
    ot = card["operating_threshold"]
    how = ", ".join(str(ot[k]) for k in ("rule", "chosen_on") if ot.get(k))
    return f"{where} operating_threshold" + (f" ({how})" if how else "")


def resolve(value: float | None, card: dict | None, fallback: float, where: str = "detector model card"
            ) -> tuple[float, str]:
    """(effective value, where it came from) for one optional config key."""
    if value is not None:
        return float(value), "config"
    c = card_conf(card, where)
    if c is not None:
        return c, _card_source(card, where)
    return fallback, "built-in default (the detector card has no operating_threshold)" if card is not None \
        else "built-in default (no detector card)"


def resolve_view_width(value: int | None, card: dict | None, model_width: int,
                       where: str = "detector model card") -> tuple[int, str]:
    """(the detector's view width, where it came from): the config's, else the card's
    `view_width_px`, else the model's input width (one letterboxed pass)."""
    if value is not None:
        return int(value), "config"
    v = (card or {}).get("view_width_px")
    if v is None:
        return int(model_width), "model's input width (one letterboxed pass; the card has no view_width_px)"
    if isinstance(v, bool) or not isinstance(v, int) or not 32 <= v <= 4096:
        raise UserError(f"{where}: view_width_px = {v!r} is not an integer in [32, 4096]")
    return v, f"{where} view_width_px (the view it was trained for)"


def effective_thresholds(models_cfg, harvest_cfg, card: dict | None, where: str = "detector model card"
                         ) -> dict[str, dict]:
    """{"models.confidence": {"value", "source"}, "harvest.min_confidence": {...},
    "models.detector_view_width_px": {...}}: the config keys a detector card gives defaults to."""
    out = {}
    for key, value, fallback in (("models.confidence", models_cfg.confidence, CONFIDENCE_FALLBACK),
                                 ("harvest.min_confidence", harvest_cfg.min_confidence, MIN_CONFIDENCE_FALLBACK)):
        v, src = resolve(value, card, fallback, where)
        out[key] = {"value": v, "source": src}
    v, src = resolve_view_width(models_cfg.detector_view_width_px, card, int((card or {}).get("input_size", 320)),
                                where)
    out["models.detector_view_width_px"] = {"value": v, "source": src}
    return out
