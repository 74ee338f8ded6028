"""Checkpoints shared by the trainers: written atomically, resumed only with the same settings."""

from __future__ import annotations

from pathlib import Path

import torch

from ys3am_edge.errors import UserError


def save_atomic(obj: dict, path: Path) -> None:
    """torch.save to a temporary file, then rename: a power cut leaves the old checkpoint whole."""
    tmp = Path(str(path) + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def resume_state(path: Path, config: dict) -> dict | None:
    """The checkpoint at `path` if there is one, refusing one trained with other settings."""
    if not path.exists():
        return None
    ck = torch.load(path, weights_only=False)
    saved = ck.get("config") or {}
    # A setting added after the checkpoint was written counts as its default (the old behaviour).
    if set(saved) - set(config) or any(saved.get(k, v) != v for k, v in config.items()):
        raise UserError(f"{path}: was trained with other settings; use another --out or delete it")
    return ck
