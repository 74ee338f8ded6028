"""Retention across runs: the run folders under the log root together stay under `run.log_keep_gb`,
oldest first, never the run being written. Only folders named like a run (UTC stamp, as
`FieldLog` names them) are ever touched, so a log root shared with anything else is safe.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

RUN_NAME = re.compile(r"^\d{8}T\d{6}Z(-\d+)?$")


def folder_bytes(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(dirpath, f)).st_size
            except OSError:
                pass
    return total


def run_folders(root: Path) -> list[Path]:
    """Run folders under `root`, oldest first (the stamp sorts as time; `-N` suffixes after it)."""
    try:
        entries = [p for p in Path(root).iterdir() if p.is_dir() and not p.is_symlink() and RUN_NAME.match(p.name)]
    except OSError:
        return []

    def key(p: Path):
        stamp, _, n = p.name.partition("-")
        return stamp, int(n or 0)

    return sorted(entries, key=key)


def enforce(root: Path, keep_bytes: float, current: Path | None = None) -> list[tuple[str, int]]:
    """Remove the oldest run folders until all of them hold at most `keep_bytes`; `current` is
    counted but never removed. Returns (name, bytes) of each folder removed. keep_bytes <= 0: keep all."""
    if keep_bytes <= 0:
        return []
    runs = run_folders(root)
    sizes = {p: folder_bytes(p) for p in runs}
    total = sum(sizes.values())
    removed = []
    cur = Path(current).resolve() if current is not None else None
    for p in runs:
        if total <= keep_bytes:
            break
        if cur is not None and p.resolve() == cur:
            continue
        try:
            shutil.rmtree(p)
        except OSError:
            continue  # e.g. a file someone holds open on a filesystem that refuses: try next time
        total -= sizes[p]
        removed.append((p.name, sizes[p]))
    return removed
