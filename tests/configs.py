"""Config files for tests that run the real `ys3am-edge run`: the embedded default with a small
simulated pool, its own output folder and its own virtual bus; each table can take more keys."""

from __future__ import annotations

import uuid
from pathlib import Path

# Scenes the simulated camera of a test run serves in a loop: enough spears that some become targets
# whichever detector is shipped (3 once gave none: the 2026-12-22 detector on frames 0-2 of the seed).
POOL_FRAMES = 8


def small_config(tmp_path: Path, extra: str = "", *, camera: str = "", run: str = "", bridge: str = "",
                 simulator: str = "", name: str = "c.toml", pool_frames: int = POOL_FRAMES) -> Path:
    """`extra`: whole tables appended; `camera`, `run`, `bridge`, `simulator`: more lines for those tables;
    `pool_frames`: scenes the simulated camera serves in a loop (more: more spears to target)."""
    cfg = tmp_path / name
    cfg.write_text(f"""
[camera]
sim_pool_frames = {pool_frames}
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
