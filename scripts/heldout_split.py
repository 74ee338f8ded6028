"""Materialise the real images a detector training held out (its block split, never trained on) as a
YOLO folder of symlinks, to choose the operating threshold on images that are neither trained on
nor the reported valid split.

    .venv/bin/python scripts/heldout_split.py --data D1,D2,... --real ../shared/datasets/asparagus-rgb/train --out DIR

`--data` exactly as given to `train detector` (the split depends on the whole list, seed 0, 10 %).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ys3am_edge.data import read_any, split_by_blocks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--real", required=True, help="the real dataset whose held-out images to keep")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    _, val = split_by_blocks(read_any(a.data).samples, a.val_fraction, seed=a.seed)
    real = Path(a.real).resolve()
    (a.out / "images").mkdir(parents=True, exist_ok=True)
    (a.out / "labels").mkdir(exist_ok=True)
    seen = set()
    for s in val:
        p = Path(s.image).resolve()
        if real in p.parents and p not in seen:
            seen.add(p)
            (a.out / "images" / p.name).symlink_to(p)
            label = real / "labels" / (p.stem + ".txt")
            if label.exists():
                (a.out / "labels" / label.name).symlink_to(label)
    print(f"{a.out}: {len(seen)} held-out real images")


if __name__ == "__main__":
    main()
