"""The paper's image augmentations (§2.2: gamma, blur, Gaussian noise, fog, rain), on uint8 RGB.

Each takes the image, the true depth (for fog) and a generator, and returns a new image and the
parameters it drew, so a frame's truth records exactly what was done to it.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np


def gamma(img, z, rng):
    g = float(rng.uniform(0.6, 1.6))
    lut = (np.power(np.arange(256) / 255.0, g) * 255.0 + 0.5).astype(np.uint8)
    return cv2.LUT(img, lut), {"gamma": round(g, 4)}


def blur(img, z, rng):
    if rng.random() < 0.5:
        s = float(rng.uniform(0.8, 2.0))
        return cv2.GaussianBlur(img, (0, 0), s), {"kind": "gaussian", "sigma_px": round(s, 3)}
    n = int(rng.integers(5, 13))
    ang = float(rng.uniform(0, 180))
    k = np.zeros((n, n), np.float32)
    k[n // 2, :] = 1.0
    rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), ang, 1.0)
    k = cv2.warpAffine(k, rot, (n, n))
    k /= max(float(k.sum()), 1e-6)
    return cv2.filter2D(img, -1, k), {"kind": "motion", "length_px": n, "angle_deg": round(ang, 2)}


def noise(img, z, rng):
    s = float(rng.uniform(3.0, 12.0))
    out = img.astype(np.float32) + rng.normal(0.0, s, img.shape).astype(np.float32)
    return np.clip(out, 0, 255).astype(np.uint8), {"sigma": round(s, 3)}


def fog(img, z, rng):
    beta = float(rng.uniform(0.4, 2.0))  # extinction per metre
    airlight = float(rng.uniform(190, 235))
    zz = np.where(np.isfinite(z), z, 50.0).astype(np.float32)
    t = np.exp(-beta * zz)[..., None]
    out = img.astype(np.float32) * t + airlight * (1 - t)
    return np.clip(out, 0, 255).astype(np.uint8), {"beta_per_m": round(beta, 4), "airlight": round(airlight, 1)}


def rain(img, z, rng):
    h, w = img.shape[:2]
    layer = np.zeros((h, w), np.float32)
    n = int(rng.integers(150, 600))
    ang = np.deg2rad(rng.uniform(-20, 20))
    ln = rng.uniform(8, 25, n)
    x0 = rng.uniform(0, w, n)
    y0 = rng.uniform(0, h, n)
    for x, y, l in zip(x0, y0, ln):
        p1 = (int(x + l * np.sin(ang)), int(y + l * np.cos(ang)))
        cv2.line(layer, (int(x), int(y)), p1, 1.0, 1, cv2.LINE_AA)
    layer = cv2.GaussianBlur(layer, (0, 0), 0.8)
    strength = float(rng.uniform(0.25, 0.6))
    out = img.astype(np.float32) * (1 - 0.12 * strength) + layer[..., None] * 255 * strength
    return np.clip(out, 0, 255).astype(np.uint8), {"streaks": n, "strength": round(strength, 3)}


AUGMENTATIONS: dict[str, Callable] = {"gamma": gamma, "blur": blur, "noise": noise, "fog": fog, "rain": rain}


def augment(img: np.ndarray, z: np.ndarray, names: list[str], prob: float, rng: np.random.Generator
            ) -> tuple[np.ndarray, list[dict]]:
    """Apply each of `names` with probability `prob`, in the order given."""
    applied = []
    for name in names:
        if rng.random() < prob:
            img, params = AUGMENTATIONS[name](img, z, rng)
            applied.append({"name": name, **params})
    return img, applied
