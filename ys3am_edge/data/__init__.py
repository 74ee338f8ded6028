"""Instance-segmentation datasets on disk: YOLO-seg folders and COCO JSON, read into one form.

No torch here: training (extra `train`) and evaluation both read datasets through this module, so a
grower's own field images in either format work the same way. Bad input is reported, not fatal:
a malformed label line is skipped and listed (file:line and why), an empty label file is an image
with no labelled spear (in this project's real data that does not mean no spear: see
../shared/datasets/asparagus-rgb/README.md).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ys3am_edge.errors import UserError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


@dataclass
class Instance:
    class_id: int
    polygon: np.ndarray  # (K,2) normalised to [0, 1] (x, y)

    @property
    def box(self) -> tuple[float, float, float, float]:
        """Normalised [x0, y0, x1, y1]."""
        return (float(self.polygon[:, 0].min()), float(self.polygon[:, 1].min()),
                float(self.polygon[:, 0].max()), float(self.polygon[:, 1].max()))


@dataclass
class Sample:
    image: Path
    instances: list[Instance] = field(default_factory=list)
    label_file: Path | None = None  # None: no label file at all (YOLO: background image)


@dataclass
class Dataset:
    samples: list[Sample]
    problems: list[str]  # one line each: where, and why it was skipped
    source: str

    @property
    def n_instances(self) -> int:
        return sum(len(s.instances) for s in self.samples)

    def summary(self) -> dict:
        return {"source": self.source, "images": len(self.samples), "instances": self.n_instances,
                "empty_label_files": sum(1 for s in self.samples if s.label_file and not s.instances),
                "missing_label_files": sum(1 for s in self.samples if s.label_file is None),
                "problems": len(self.problems)}


def _parse_yolo_line(text: str) -> tuple[Instance | None, str | None]:
    parts = text.split()
    if not parts:
        return None, None  # blank line: nothing to say
    try:
        cls = int(parts[0])
        vals = [float(x) for x in parts[1:]]
    except ValueError:
        return None, "not numbers"
    if cls < 0:
        return None, f"negative class {cls}"
    if len(vals) % 2 or len(vals) < 6:
        # Four numbers would be a YOLO detection box; in a segmentation set it is a malformed line
        # (the real set here has 7 such), reported and skipped rather than guessed at.
        return None, f"{len(vals)} coordinates (a polygon needs an even number, at least 6)"
    poly = np.array(vals).reshape(-1, 2)
    if not np.all(np.isfinite(poly)):
        return None, "non-finite coordinate"
    if (poly < -0.01).any() or (poly > 1.01).any():
        return None, "coordinates outside [0, 1]"
    return Instance(cls, np.clip(poly, 0.0, 1.0)), None


def read_yolo(root: Path) -> Dataset:
    """A YOLO(-seg) folder: `images/` and `labels/` side by side (or splits below, each with both)."""
    root = Path(root)
    image_dirs = [p for p in [root / "images"] if p.is_dir()] or sorted(p / "images" for p in root.iterdir()
                                                                           if (p / "images").is_dir())
    if not image_dirs:
        raise UserError(f"{root}: no images/ folder (YOLO layout: images/ and labels/ side by side)")
    samples, problems = [], []
    for img_dir in image_dirs:
        lab_dir = img_dir.parent / "labels"
        for img in sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            lab = lab_dir / (img.stem + ".txt")
            if not lab.exists():
                samples.append(Sample(img, [], None))
                continue
            inst = []
            for n, line in enumerate(lab.read_text(errors="replace").splitlines(), 1):
                got, why = _parse_yolo_line(line)
                if why:
                    problems.append(f"{lab}:{n}: skipped: {why}")
                elif got is not None:
                    inst.append(got)
            samples.append(Sample(img, inst, lab))
    return Dataset(samples, problems, f"yolo:{root}")


def read_coco(path: Path, image_root: Path | None = None) -> Dataset:
    """COCO instance-segmentation JSON; polygons are normalised by each image's size. Category ids
    are mapped to 0.. in the order of `categories`."""
    path = Path(path)
    try:
        coco = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not a readable COCO JSON ({err})") from None
    root = Path(image_root) if image_root else path.parent
    cats = {c["id"]: i for i, c in enumerate(coco.get("categories", []))}
    images = {im["id"]: im for im in coco.get("images", [])}
    by_image: dict[int, list[Instance]] = {i: [] for i in images}
    problems = []
    for ann in coco.get("annotations", []):
        im = images.get(ann.get("image_id"))
        where = f"{path}: annotation {ann.get('id')}"
        if im is None:
            problems.append(f"{where}: skipped: unknown image_id {ann.get('image_id')}")
            continue
        seg = ann.get("segmentation")
        if not isinstance(seg, list) or not seg:
            problems.append(f"{where}: skipped: no polygon segmentation (RLE is not read)")
            continue
        w, h = float(im["width"]), float(im["height"])
        polys = [np.array(p, float).reshape(-1, 2) / [w, h] for p in seg if len(p) >= 6 and len(p) % 2 == 0]
        if not polys:
            problems.append(f"{where}: skipped: polygons too short or odd")
            continue
        biggest = max(polys, key=len)
        by_image[im["id"]].append(Instance(cats.get(ann.get("category_id"), 0), np.clip(biggest, 0, 1)))
    samples = [Sample(root / images[i]["file_name"], by_image[i], path) for i in sorted(images)]
    return Dataset(samples, problems, f"coco:{path}")


def read_any(spec: str) -> Dataset:
    """One dataset or several, comma-separated: YOLO folders, COCO JSON files, or folders holding a
    `coco.json` without a YOLO layout."""
    parts = [p for p in spec.split(",") if p.strip()]
    if not parts:
        raise UserError("--data: give at least one dataset folder or COCO JSON file")
    merged = Dataset([], [], spec)
    for part in parts:
        p = Path(part.strip())
        if not p.exists():
            raise UserError(f"--data {p}: no such file or folder")
        if p.is_file():
            d = read_coco(p)
        elif (p / "images").is_dir() or any((c / "images").is_dir() for c in p.iterdir()):
            d = read_yolo(p)
        elif (p / "coco.json").exists():
            d = read_coco(p / "coco.json")
        else:
            raise UserError(f"--data {p}: neither a YOLO folder (images/, labels/) nor COCO JSON")
        merged.samples += d.samples
        merged.problems += d.problems
    return merged


_NUM = re.compile(r"(\d+)(?!.*\d)")


def frame_number(path: Path) -> int | None:
    """The last number in a file name (frames cut from a video are numbered)."""
    m = _NUM.search(path.stem)
    return int(m.group(1)) if m else None


def split_by_blocks(samples: list[Sample], val_fraction: float = 0.1, block: int = 50, seed: int = 0
                    ) -> tuple[list[Sample], list[Sample]]:
    """Train/validation split by blocks of consecutive frame numbers, so near-duplicate neighbours
    never straddle the split. Files without a number form their own blocks by name."""
    rng = np.random.default_rng(seed)
    keys = []
    for s in samples:
        n = frame_number(s.image)
        keys.append(("n", n // block) if n is not None else ("s", s.image.stem))
    uniq = sorted(set(keys), key=str)
    n_val = max(1, int(round(val_fraction * len(uniq)))) if len(uniq) > 1 else 0
    val_keys = {uniq[i] for i in rng.choice(len(uniq), n_val, replace=False)} if n_val else set()
    train = [s for s, k in zip(samples, keys) if k not in val_keys]
    val = [s for s, k in zip(samples, keys) if k in val_keys]
    return train, val
