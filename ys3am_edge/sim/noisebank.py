"""Pre-drawn random fields, cropped at random offsets per frame.

Drawing and blurring several full-frame Gaussian fields costs more than the rest of a frame's
sensor model; a fixed bank (drawn once per process from a fixed seed, so still deterministic)
with a random crop, flip and sign per use gives statistically the same noise for a fraction.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np

_SIZE = 1400  # covers 1280x720 with room for offsets


@cache
def _bank(kind: str, sigma_px: float) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([0x5EED, int(sigma_px * 100), len(kind)]))
    shape = (_SIZE, _SIZE, 3) if kind == "rgb" else (_SIZE, _SIZE)
    field = rng.standard_normal(shape, dtype=np.float32)
    if sigma_px > 0:
        field = cv2.GaussianBlur(field, (0, 0), sigma_px)
        field /= float(field.std())
    return field


def _crop(bank: np.ndarray, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    h, w = shape[:2]
    y0 = int(rng.integers(0, _SIZE - h + 1))
    x0 = int(rng.integers(0, _SIZE - w + 1))
    crop = bank[y0:y0 + h, x0:x0 + w]
    if rng.random() < 0.5:
        crop = crop[::-1]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return crop


def gaussian(rng: np.random.Generator, shape: tuple[int, ...], sigma_px: float = 0.0) -> np.ndarray:
    """Unit-variance Gaussian field of `shape` (H,W) or (H,W,3), correlated over `sigma_px`."""
    crop = _crop(_bank("rgb" if len(shape) == 3 else "mono", float(sigma_px)), rng, shape)
    return -crop if rng.random() < 0.5 else crop


@cache
def _uniform_bank(sigma_px: float) -> np.ndarray:
    return (0.5 * (1.0 + np.tanh(_bank("mono", sigma_px) * np.float32(0.9)))).astype(np.float32)


def uniform(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float = 0.0) -> np.ndarray:
    """A field with values roughly uniform in [0, 1], smooth over `sigma_px` (a read-only view)."""
    crop = _crop(_uniform_bank(float(sigma_px)), rng, shape)
    # 1 - u is as uniform as u: a cheap fourth symmetry.
    return np.float32(1.0) - crop if rng.random() < 0.5 else crop
