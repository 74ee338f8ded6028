"""Copy-paste augmentation: real spears, cut out of a real dataset along their polygons, pasted
onto rendered simulator frames, written as a YOLO-seg dataset.

Each pasted spear stands on the ridge top of the frame: its base goes on a soil pixel whose 3D
point (from the frame's noise-free depth) lies on the ridge top, its length in pixels is that of
an 8-32 cm spear at that depth, and it is turned to stand along the image of the vertical there
(the camera's gravity), give or take 15 degrees. It is treated as a flat card at the depth of its
base: anything of the frame nearer than that (a clod in front of the base, a plant, a leg) stays in
front of it. Its brightness is matched to the soil around the base. The simulated spears it covers
lose those pixels; one that falls under the label policy (too little of it left visible) is
dropped from the labels, as is a pasted spear hidden by a later one. Mother stalks and all other
simulated things stay background.

Layout of the output (every file a pure function of the arguments):

    images/NNNNNN.png     the composited frame
    labels/NNNNNN.txt     `0 x1 y1 ...` polygons normalised to [0, 1]: simulated and pasted spears
    data.yaml             for YOLO tools
    manifest.json         what was pasted where, from which real image, and which labels changed
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from ys3am_edge import __version__
from ys3am_edge.data import read_any
from ys3am_edge.errors import UserError
from ys3am_edge.sim.dataset import LabelPolicy, claim_output, mask_polygons, merge_polygons

GENERATOR = "ys3am-edge sim paste"
MIN_REAL_AREA = 0.0008  # normalised polygon area: smaller real instances are not worth cutting out


def _polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _prepare(out: Path, overwrite: bool) -> None:
    claim_output(out, overwrite, GENERATOR, "paste", ("images", "labels"), ("manifest.json", "data.yaml"))
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)


def _read(path: Path, flags=cv2.IMREAD_UNCHANGED) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise UserError(f"{path}: cannot read the image")
    return img


class _RealSpears:
    """The real instances worth cutting out, with a small cache of decoded images."""

    def __init__(self, spec: str):
        ds = read_any(spec)
        self.items = [(s.image, inst.polygon) for s in ds.samples for inst in s.instances
                      if inst.class_id == 0 and len(inst.polygon) >= 3 and _polygon_area(inst.polygon) >= MIN_REAL_AREA]
        if not self.items:
            raise UserError(f"--real {spec}: no spear polygons large enough to cut out")
        self._cache: dict[Path, np.ndarray] = {}

    def cutout(self, k: int) -> tuple[np.ndarray, np.ndarray, str]:
        """BGR crop and its float mask (0..1) of real instance k, turned so that the spear stands
        upright, its narrower end (the tip) up."""
        path, poly = self.items[k]
        if path not in self._cache:
            if len(self._cache) > 16:
                self._cache.clear()
            self._cache[path] = _read(path, cv2.IMREAD_COLOR)
        img = self._cache[path]
        h, w = img.shape[:2]
        pts = poly * np.array([w, h], float)
        # Upright: rotate the polygon's principal axis to vertical.
        c = pts.mean(axis=0)
        cov = np.cov((pts - c).T) if len(pts) > 2 else np.eye(2)
        evals, evecs = np.linalg.eigh(cov)
        axis = evecs[:, int(np.argmax(evals))]
        ang = np.degrees(np.arctan2(axis[1], axis[0])) - 90.0  # rotate the axis onto +y (down)
        rot = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), ang, 1.0)
        rp = pts @ rot[:, :2].T + rot[:, 2]
        x0, y0 = np.floor(rp.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(rp.max(axis=0)).astype(int) + 3
        rot[:, 2] -= [x0, y0]
        cw, ch = int(x1 - x0), int(y1 - y0)
        crop = cv2.warpAffine(img, rot, (cw, ch), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = np.zeros((ch, cw), np.uint8)
        cv2.fillPoly(mask, [np.round((rp - [x0, y0]) * 4).astype(np.int32)], 255, cv2.LINE_AA, shift=2)
        m = mask.astype(np.float32) / 255.0
        rows = np.flatnonzero(m.max(axis=1) > 0.5)
        if len(rows) >= 4:
            width = (m[rows] > 0.5).sum(axis=1)
            n = max(len(rows) // 6, 1)
            if width[:n].mean() > width[-n:].mean():  # the wider end is up: the tip must be
                crop, m = crop[::-1].copy(), m[::-1].copy()
        return crop, m, str(path)


def _soil_bases(truth: dict, labels: np.ndarray, negatives: np.ndarray, depth_true: np.ndarray) -> np.ndarray:
    """Pixels (v, u) where a spear could stand: soil on the ridge top, within 2 m."""
    intr = truth["intrinsics"]
    h, w = labels.shape
    z = depth_true.astype(np.float32) * np.float32(truth["depth_true_scale"])
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = (uu - intr["ppx"]) / intr["fx"] * z
    y = (vv - intr["ppy"]) / intr["fy"] * z
    a, b, c, d = truth["soil_plane"]
    dist = a * x + b * y + c * z + d
    ok = (labels == 0) & (negatives == 0) & (z > 0.2) & (z < 2.0) & (np.abs(dist) < 0.03)
    ok[: h // 8] = False  # leave room above for the spear
    return np.argwhere(ok)


def paste_dataset(real: str, sim: Path, out: Path, count: int, seed: int = 0, per_image: int = 3,
                  overwrite: bool = False, policy: LabelPolicy = LabelPolicy()) -> dict:
    """Write `count` images: rendered frames of `sim` with 1..per_image real spears of `real` pasted."""
    sim, out = Path(sim), Path(out)
    frames = sorted((sim / "frames").glob("*.json")) if (sim / "frames").is_dir() else []
    if not frames:
        raise UserError(f"--sim {sim}: no frames/*.json (give a `ys3am-edge sim render` output folder)")
    spears = _RealSpears(real)
    _prepare(out, overwrite)
    order = np.random.default_rng(np.random.SeedSequence([seed, 0x5A57])).permutation(len(frames))
    records = []
    n_pasted = n_labels = 0
    for i in range(count):
        rng = np.random.default_rng(np.random.SeedSequence([seed, i, 0x9A57E]))
        fpath = frames[int(order[i % len(frames)])]
        truth = json.loads(fpath.read_text())
        files = truth["files"]
        color = _read(sim / files["color"], cv2.IMREAD_COLOR)
        labels = _read(sim / files["labels"])
        neg_file = files.get("negatives")
        negatives = _read(sim / neg_file) if neg_file and (sim / neg_file).exists() else np.zeros_like(labels)
        depth_true = _read(sim / files["depth_true"])
        h, w = labels.shape
        intr = truth["intrinsics"]
        zbuf = np.where(depth_true > 0, depth_true.astype(np.float32) * np.float32(truth["depth_true_scale"]),
                        np.float32(np.inf))
        bases = _soil_bases(truth, labels, negatives, depth_true)
        g = np.array(truth["gravity"], float)
        img = color.astype(np.float32)
        pasted: list[dict] = []
        masks: list[np.ndarray] = []
        full: list[int] = []
        n_here = int(rng.integers(1, per_image + 1))
        for _ in range(n_here if len(bases) else 0):
            k = int(rng.integers(len(spears.items)))
            crop, m, src = spears.cutout(k)
            v_b, u_b = bases[int(rng.integers(len(bases)))]
            z_b = float(zbuf[v_b, u_b])
            length_m = float(rng.uniform(0.08, 0.32))
            length_px = float(np.clip(length_m * intr["fy"] / z_b * rng.uniform(0.75, 1.0), 18, 0.85 * h))
            scale = length_px / max(crop.shape[0], 1)
            aspect = float(rng.uniform(0.85, 1.2))  # the real set was stretched to squares
            # Which way is up in the picture at the base: the image of the world vertical.
            p_b = np.array([(u_b - intr["ppx"]) / intr["fx"] * z_b, (v_b - intr["ppy"]) / intr["fy"] * z_b, z_b])
            p_t = p_b - 0.1 * g
            up = np.array([p_t[0] / p_t[2] * intr["fx"] + intr["ppx"] - u_b,
                           p_t[1] / p_t[2] * intr["fy"] + intr["ppy"] - v_b])
            ang = np.arctan2(up[0], -up[1]) + np.deg2rad(rng.uniform(-15, 15))  # from image-up, clockwise
            flip = rng.random() < 0.5
            ch, cw = crop.shape[:2]
            # Crop (x, y) -> frame: scale, turn, put the bottom centre (the base) on (u_b, v_b).
            ca, sa = np.cos(ang), np.sin(ang)
            sx, sy = scale * aspect * (-1 if flip else 1), scale
            A = np.array([[ca * sx, -sa * sy], [sa * sx, ca * sy]])
            b = np.array([u_b, v_b], float) - A @ np.array([cw / 2.0, ch - 1.0])
            M = np.hstack([A, b[:, None]]).astype(np.float64)
            warped = cv2.warpAffine(crop, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            alpha = cv2.warpAffine(m, M, (w, h), flags=cv2.INTER_LINEAR, borderValue=0.0)
            alpha = cv2.GaussianBlur(alpha, (0, 0), 0.6)
            whole = int((alpha > 0.5).sum())
            # Anything of the frame nearer than the card (by 1 cm) stays in front of it.
            alpha *= (zbuf >= np.float32(z_b - 0.01)).astype(np.float32)
            shown = alpha > 0.5
            if not shown.any():
                continue
            # Brightness matched to the soil round the base, a little blur and noise like the render.
            y0, y1 = max(v_b - 40, 0), min(v_b + 40, h)
            x0, x1 = max(u_b - 40, 0), min(u_b + 40, w)
            local = float(color[y0:y1, x0:x1].astype(np.float32).mean())
            own = float(warped[shown].astype(np.float32).mean())
            gain = float(np.clip((1.15 * local / max(own, 1.0)) ** 0.6, 0.4, 1.4) * rng.uniform(0.9, 1.1))
            tint = 1.0 + rng.uniform(-0.06, 0.06, 3)
            patch = cv2.GaussianBlur(warped.astype(np.float32), (0, 0), 0.5) * np.float32(gain)
            patch *= tint.astype(np.float32)
            patch += rng.normal(0, 2.0, patch.shape).astype(np.float32)
            img = img * (1 - alpha[..., None]) + patch * alpha[..., None]
            zbuf = np.where(shown, np.float32(z_b), zbuf)
            for prev in masks:
                prev &= ~shown
            masks.append(shown.copy())
            full.append(max(whole, 1))
            pasted.append({"real_image": src, "real_instance": k, "base_px": [int(u_b), int(v_b)],
                           "depth_m": round(z_b, 4), "length_px": round(length_px, 1), "gain": round(gain, 3)})
        union = np.zeros((h, w), bool)
        for mk in masks:
            union |= mk
        lines, kept, dropped = [], [], []
        for s in truth["spears"]:
            if s["visible_fraction"] < policy.min_visible_fraction or s["visible_pixels"] < policy.min_visible_pixels:
                continue
            vis = (labels == s["id"]) & ~union
            n = int(vis.sum())
            hidden = s["amodal_pixels"] and n / s["amodal_pixels"] < policy.min_visible_fraction
            if n < policy.min_visible_pixels or hidden:
                dropped.append(s["id"])
                continue
            kept.append(s["id"])
            lines.append(_yolo_line(vis, w, h))
        for rec, mk, n_full in zip(pasted, masks, full):
            n = int(mk.sum())
            rec["visible_pixels"] = n
            rec["labelled"] = bool(n >= policy.min_visible_pixels and n / n_full >= policy.min_visible_fraction)
            if rec["labelled"]:
                lines.append(_yolo_line(mk, w, h))
        lines = [ln for ln in lines if ln]
        stem = f"{i:06d}"
        out_img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        ok, buf = cv2.imencode(".png", out_img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise OSError(f"cannot encode image {stem}")
        (out / "images" / f"{stem}.png").write_bytes(buf.tobytes())
        tmp = out / "labels" / f"{stem}.txt.tmp"
        tmp.write_text("".join(ln + "\n" for ln in lines))
        os.replace(tmp, out / "labels" / f"{stem}.txt")
        n_pasted += sum(1 for r in pasted if r["labelled"])
        n_labels += len(lines)
        records.append({"image": f"images/{stem}.png", "sim_frame": truth["files"]["color"], "pasted": pasted,
                        "sim_spears_kept": kept, "sim_spears_dropped": dropped})
    (out / "data.yaml").write_text(
        "# YOLO-seg dataset written by ys3am-edge sim paste (real spears on simulated frames).\n"
        f"path: {out.resolve()}\ntrain: images\nval: images\nnames:\n  0: asparagus_spear\n")
    manifest = {"generator": GENERATOR, "version": __version__, "seed": seed, "count": count,
                "per_image": per_image, "real": real, "sim": str(sim), "label_policy": asdict(policy),
                "real_instances_available": len(spears.items), "pasted_labelled": n_pasted,
                "labels": n_labels, "images": records}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return {"out": str(out), "images": count, "labels": n_labels, "pasted": n_pasted}


def _yolo_line(mask: np.ndarray, w: int, h: int) -> str:
    polys = mask_polygons(mask)
    if not polys:
        return ""
    norm = merge_polygons(polys) / np.array([w, h], float)
    return "0 " + " ".join(f"{v:.6f}" for v in norm.reshape(-1))
