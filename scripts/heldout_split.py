"""Materialise the real images a detector training held out (its block split, never trained on) as a
YOLO folder of symlinks, to choose the operating threshold on images that are neither trained on
nor the reported valid split.

    .venv/bin/python scripts/heldout_split.py --data D1,D2,... --real ../shared/datasets/asparagus-rgb/train --out DIR

`--data` exactly as given to `train detector` (the split depends on the whole list, seed 0, 10 %).
A simulator set that is gone may be given as `frames:N` (N numbered frames 000000..): the split
keys only on frame numbers, so that gives the same split (the shipped card's realheld, 2026-12-22:
`--data $REAL,$REAL,frames:600,frames:1200,frames:400,frames:600` -> 144 images, 301 instances).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ys3am_edge.data import Sample, read_any, split_by_blocks


def samples_of(data: str) -> list[Sample]:
    """The samples of a `--data` list, `frames:N` standing for N numbered frames of a set that is gone."""
    out: list[Sample] = []
    for k, part in enumerate(data.split(",")):
        if part.startswith("frames:"):
            out += [Sample(Path(f"/gone/{k}/images/{i:06d}.png")) for i in range(int(part[len("frames:"):]))]
        else:
            out += read_any(part).samples
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--real", required=True, help="the real dataset whose held-out images to keep")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    _, val = split_by_blocks(samples_of(a.data), a.val_fraction, seed=a.seed)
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
