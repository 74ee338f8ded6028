"""Config files for tests that run the real `ys3am-edge run`: the embedded default with a small
simulated pool, its own output folder and its own virtual bus; each table can take more keys."""

from __future__ import annotations

import uuid
from pathlib import Path


def small_config(tmp_path: Path, extra: str = "", *, camera: str = "", run: str = "", bridge: str = "",
                 simulator: str = "", name: str = "c.toml") -> Path:
    """`extra`: whole tables appended; `camera`, `run`, `bridge`, `simulator`: more lines for those tables."""
    cfg = tmp_path / name
    cfg.write_text(f"""
[camera]
sim_pool_frames = 3
{camera}
[run]
output_dir = "{tmp_path / 'out'}"
status_interval_s = 0.2
{run}
[bridge]
can_channel = "test-{uuid.uuid4().hex}"
{bridge}
[bridge.simulator]
cycle_time_s = 0.05
{simulator}
{extra}
""")
    return cfg
