"""Stem geometry: depth completion, deprojection, section model, soil plane, cut point.

Pure, vectorized numpy over (mask, depth, intrinsics, config); no Python loop over pixels.
"""
