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
SHRINK_PX = 6000  # regions above this dilate only around the remaining holes after the first round


@dataclass(frozen=True)
class CompletionParams:
    max_distance_m: float = 2.0
    max_iterations: int = 8


def _fill_inverted(d: np.ndarray, mask_u8: np.ndarray, params: CompletionParams, tight: bool
                   ) -> tuple[np.ndarray, np.float32, int]:
    """The completion on inverted depth (inv_max - depth, 0 = empty): (inv, inv_max, seed count).

    `tight`: the region is the mask's bounding box exactly; outside it counts as not-mask for the
    erosion (as a zero margin would), which lets the caller skip the margin. The dilation and the box
    filter need no margin: inverted depth outside the mask is zero, and the dilation's border value
    never wins a maximum. Masks and seeds stay uint8 0/1 (OpenCV's fast paths; `.view(bool)`)."""
    if tight:
        eroded = cv2.erode(mask_u8, ELLIPSE3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    else:
        eroded = cv2.erode(mask_u8, ELLIPSE3)
    if not cv2.countNonZero(eroded):  # a mask thinner than 3 px: use it as it is
        eroded = mask_u8
    # Few, reused buffers: fresh large arrays cost page faults here, more than the arithmetic.
    seed = np.greater(d, 0)
    tmp = np.less(d, params.max_distance_m)
    seed &= tmp
    seed &= eroded.view(bool)
    # Isolated valid pixels inside a hole are flying pixels or near-range garbage, not depth: a
    # seed needs at least a fifth of its 5x5 neighbourhood valid too (5 of 25, counted in uint8).
    seed_u8 = seed.view(np.uint8)
    count = cv2.boxFilter(seed_u8, -1, (5, 5), normalize=False, borderType=cv2.BORDER_CONSTANT)
    seed &= np.greater_equal(count, 5, out=tmp)
    n_seed = cv2.countNonZero(seed_u8)
    inv_max = np.float32(params.max_distance_m + 1.0)
    if n_seed == 0:
        return np.zeros(d.shape, np.float32), inv_max, 0
    # Work on inverted depth (0 = empty), so that dilation lets the nearest surface win.
    inv = np.zeros(d.shape, np.float32)
    np.subtract(inv_max, d, out=inv, where=seed)
    holes = np.greater(mask_u8, seed_u8)  # in the mask, not a seed
    grown = np.empty_like(inv)
    take = tmp
    H, W = inv.shape
    y0, y1, x0, x1 = 0, H, 0, W
    for it in range(params.max_iterations):
        if it and H * W > SHRINK_PX:
            # Later rounds fill what is left of the larger holes: dilate only around them (the
            # values inside their box need the inverted depth up to 4 px outside it).
            rows = np.flatnonzero(holes.any(axis=1))
            if not len(rows):
                break
            y0, y1 = int(rows[0]), int(rows[-1]) + 1
            cols = np.flatnonzero(holes[y0:y1].any(axis=0))
            x0, x1 = int(cols[0]), int(cols[-1]) + 1
            gy0, gy1, gx0, gx1 = max(y0 - 4, 0), min(y1 + 4, H), max(x0 - 4, 0), min(x1 + 4, W)
            g = cv2.dilate(inv[gy0:gy1, gx0:gx1], ELLIPSE9, dst=grown[gy0:gy1, gx0:gx1])
            g = g[y0 - gy0:y1 - gy0, x0 - gx0:x1 - gx0]
        else:
            if not holes.any():
                break
            g = cv2.dilate(inv, ELLIPSE9, dst=grown)
        hv, tk = holes[y0:y1, x0:x1], take[y0:y1, x0:x1]
        np.greater(g, 0, out=tk)
        tk &= hv
        if not tk.any():
            break
        np.copyto(inv[y0:y1, x0:x1], g, where=tk)
        hv ^= tk  # take is within the holes
    return inv, inv_max, n_seed


def complete_depth(depth_m: np.ndarray, mask: np.ndarray, params: CompletionParams = CompletionParams()
                   ) -> tuple[np.ndarray, int]:
    """Dense depth (float32 m) over `mask` from sparse `depth_m` (0 = invalid), both the ROI's size.

    Returns the completed depth (0 outside the mask, and inside where nothing could be filled) and
    the number of valid seed pixels it started from.
    """
    mask_u8 = np.ascontiguousarray(mask, dtype=bool).view(np.uint8)
    d = np.asarray(depth_m, np.float32)
    inv, inv_max, n_seed = _fill_inverted(d, mask_u8, params, tight=False)
    if n_seed == 0:
        return inv, 0
    filled = np.where(mask_u8.view(bool) & (inv > 0), inv_max - inv, np.float32(0))
    return filled, n_seed


def complete_at(depth_roi: np.ndarray, mask_u8: np.ndarray, flat: np.ndarray,
                params: CompletionParams = CompletionParams()) -> tuple[np.ndarray, int]:
    """`complete_depth` read out at the mask pixels only (`flat`: their indices into the raveled
    region), float32, 0 where nothing was filled: what the stem model needs, without the
    full-region output. `depth_roi` and `mask_u8` (0/1, C-contiguous) span the mask's bounding box
    exactly."""
    inv, inv_max, n_seed = _fill_inverted(np.asarray(depth_roi, np.float32), mask_u8, params, tight=True)
    if n_seed == 0:
        return np.zeros(len(flat), np.float32), 0
    got = inv.ravel()[flat]
    np.subtract(inv_max, got, out=got, where=got > 0)  # back to depth; unfilled stays 0
    return got, n_seed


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
