"""Rules that span several config keys, checked on every load (`parse_config`), so `config check`,
`run`, `doctor` and every other command accept and refuse exactly the same files.

Each rule names the keys and values involved, in one line (`UserError`, exit status 2).
"""

from __future__ import annotations

from ys3am_edge.errors import UserError

# (section, low key, high key, strictly below?) for ranges given as two keys
ORDERED = (
    ("bridge.workspace", "x_min_m", "x_max_m", True),
    ("bridge.workspace", "y_min_m", "y_max_m", True),
    ("bridge.workspace", "z_min_m", "z_max_m", True),
    ("geometry", "min_sections", "max_sections", False),
    ("harvest.gates", "min_radius_m", "max_radius_m", True),
    ("camera", "reconnect_backoff_s", "reconnect_backoff_max_s", False),
)
CONTROLLER_STATUS_PERIOD_S = 0.1  # the controller's heartbeat (CTRL_STATUS) runs at 10 Hz


def _get(cfg, dotted: str):
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def problems(cfg) -> list[str]:
    """Every cross-field problem of `cfg`, one line each (empty: the config is consistent)."""
    out = []
    for section, lo_key, hi_key, strict in ORDERED:
        sec = _get(cfg, section)
        lo, hi = getattr(sec, lo_key), getattr(sec, hi_key)
        if lo > hi or (strict and lo == hi):
            out.append(f"{section}.{lo_key} = {lo!r} must be {'below' if strict else 'at most'} "
                       f"{section}.{hi_key} = {hi!r}")
    if cfg.camera.source == "recording" and not cfg.camera.recording_path.strip():
        out.append("camera.source = 'recording' needs camera.recording_path (the .bag/.db3 file to play)")
    if cfg.camera.source == "mcap" and not cfg.camera.recording_path.strip():
        out.append("camera.source = 'mcap' needs camera.recording_path (the field log to play: .mcap or run folder)")
    if cfg.bridge.link_timeout_s <= CONTROLLER_STATUS_PERIOD_S:
        out.append(f"bridge.link_timeout_s = {cfg.bridge.link_timeout_s!r} must be above the controller's status "
                   f"period ({CONTROLLER_STATUS_PERIOD_S:g} s), or the link would drop between two status frames")
    from ys3am_edge.runtime.interlock import static_refusal

    why = static_refusal(cfg)
    if why is not None:
        out.append(f"safety interlock: {why}")
    return out


def check(cfg) -> None:
    """`UserError` naming the first problem (and how many more there are)."""
    found = problems(cfg)
    if found:
        more = f" (and {len(found) - 1} more problem{'s' if len(found) > 2 else ''})" if len(found) > 1 else ""
        raise UserError(f"config: {found[0]}{more}")
