"""Mask-guided depth completion (paper §2.5.1, after IP_BASIC), on one spear's region of interest.

Steps: drop depth beyond the 2 m distance threshold; erode the spear mask with a 3x3 ellipse (its
edge pixels carry the flying pixels and the occlusion band); keep the valid depth inside the
eroded mask, less isolated pixels (under a fifth of their 5x5 neighbourhood valid: flying pixels and
the D435i's near-range garbage). The paper's V-channel filter is not repeated: the V channel of a colour-mapped depth
is a monotonic function of depth, so it only removes a depth range, which the distance threshold
already does (a filter around the spear's median depth was tried and dropped: a spear seen along
its length spans 30 cm of depth, and such a filter discarded its far end).
Then fill the rest of the mask by repeated dilation with a 9x9 ellipse, nearest depth winning (as
IP_BASIC does by dilating inverted depth), until no hole is left, nothing more can be filled, or
`max_iterations` is reached. (The paper stops when the largest change falls under a threshold;
here a pixel, once filled, never changes again, so the largest change is zero exactly when nothing
new was filled.)

Also here, for the side-by-side measurement: `ip_basic_fill_in_fast`, a reimplementation of
IP_BASIC's fast fill (whole image, no mask) scaled to metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

ELLIPSE3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
ELLIPSE9 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))


@dataclass(frozen=True)
class CompletionParams:
    max_distance_m: float = 2.0
    max_iterations: int = 8


def complete_depth(depth_m: np.ndarray, mask: np.ndarray, params: CompletionParams = CompletionParams()
                   ) -> tuple[np.ndarray, int]:
    """Dense depth (float32 m) over `mask` from sparse `depth_m` (0 = invalid), both the ROI's size.

    Returns the completed depth (0 outside the mask, and inside where nothing could be filled) and
    the number of valid seed pixels it started from.
    """
    mask_u8 = mask.astype(np.uint8)
    eroded = cv2.erode(mask_u8, ELLIPSE3).astype(bool)
    if not eroded.any():  # a mask thinner than 3 px: use it as it is
        eroded = mask.astype(bool)
    d = depth_m.astype(np.float32)
    seed = eroded & (d > 0) & (d < params.max_distance_m)
    # Isolated valid pixels inside a hole are flying pixels or near-range garbage, not depth: a
    # seed needs at least a fifth of its 5x5 neighbourhood valid too.
    density = cv2.boxFilter(seed.astype(np.float32), -1, (5, 5), normalize=True, borderType=cv2.BORDER_CONSTANT)
    seed &= density >= 0.2
    n_seed = int(seed.sum())
    if n_seed == 0:
        return np.zeros_like(d), 0
    # Work on inverted depth (0 = empty), so that dilation lets the nearest surface win.
    inv_max = np.float32(params.max_distance_m + 1.0)
    inv = np.where(seed, inv_max - d, np.float32(0))
    for _ in range(params.max_iterations):
        holes = mask & (inv <= 0)
        if not holes.any():
            break
        grown = cv2.dilate(inv, ELLIPSE9)
        take = holes & (grown > 0)
        if not take.any():
            break
        inv[take] = grown[take]
    filled = np.where(mask & (inv > 0), inv_max - inv, np.float32(0))
    return filled, n_seed


def ip_basic_fill_in_fast(depth_m: np.ndarray, max_depth: float = 2.0) -> np.ndarray:
    """IP_BASIC's `fill_in_fast` (Ku et al. 2018) in metres: invert, dilate with a 5x5 diamond,
    close 5x5, fill small holes 7x7, fill large holes 31x31 and columns to the top, median and
    Gaussian blur, invert back. Whole image; no mask."""
    d = depth_m.astype(np.float32).copy()
    valid = d > 0.1
    d[valid] = max_depth - d[valid]
    diamond = np.array([[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]],
                       np.uint8)
    d = cv2.dilate(d, diamond)
    d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    empty = d < 0.1
    dil = cv2.dilate(d, np.ones((7, 7), np.uint8))
    d[empty] = dil[empty]
    # Extend the highest pixel of each column to the top of the image.
    top_valid = np.argmax(d > 0.1, axis=0)
    rows = np.arange(d.shape[0])[:, None]
    has = (d > 0.1).any(axis=0)
    top_val = d[top_valid, np.arange(d.shape[1])]
    fill_top = (rows < top_valid[None, :]) & has[None, :]
    d = np.where(fill_top, top_val[None, :], d)
    empty = d < 0.1
    dil = cv2.dilate(d, np.ones((31, 31), np.uint8))
    d[empty] = dil[empty]
    blurred = cv2.medianBlur(d, 5)
    valid = d > 0.1
    d[valid] = blurred[valid]
    blurred = cv2.GaussianBlur(d, (5, 5), 0)
    valid = d > 0.1
    d[valid] = blurred[valid]
    valid = d > 0.1
    d[valid] = max_depth - d[valid]
    return d
