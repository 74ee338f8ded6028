"""Hand-made spear instances for the selection and gate tests.

The camera looks horizontally (REP-103: x right, y down, z forward); the soil is the plane y = 0.3 m
(normal up = -y), gravity +y. A spear stands on it at (x, 0.3, z), `length` up, optionally tilted
in x, bent sideways, its base modelled `base_gap` below the lowest seen point.
"""

from __future__ import annotations

import numpy as np

from ys3am_edge.harvest.instance import Instance, MaskShape
from ys3am_edge.types import Detection, Section, StemModel

PLANE = np.array([0.0, -1.0, 0.0, 0.3])
GRAVITY = (0.0, 1.0, 0.0)


def spear(x=0.0, z=0.5, length=0.2, radii=(0.008, 0.0075, 0.007, 0.006), tilt_deg=0.0, bend_m=0.0, unc=0.005,
          base_gap=0.0, base_lift=0.0, status="ok", cut_radius=None) -> StemModel:
    if status != "ok":
        return StemModel(1, status)
    t = np.radians(tilt_deg)
    up = np.array([np.sin(t), -np.cos(t), 0.0])
    bottom = np.array([x, 0.3 - base_lift, z])
    n = len(radii)
    mids = (np.arange(n) + 0.5) / n
    bow = np.array([0.0, 0.0, 1.0])  # bent toward/away from the camera, peak at the middle
    centres = [bottom + m * length * up + 4 * m * (1 - m) * bend_m * bow for m in mids]
    sections = tuple(Section(tuple(map(float, c)), float(r), length / n, tuple(map(float, up))) for c, r in
                     zip(centres, radii))
    cut = bottom + 0.02 * up
    return StemModel(1, "ok", top_m=tuple(map(float, bottom + length * up)), bottom_m=tuple(map(float, bottom)),
                     base_seen=base_gap < 0.015, sections=sections, max_rmse_m=0.001, length_m=float(length),
                     cut_point_m=tuple(map(float, cut)), approach=(0.0, 0.0, 1.0),
                     cut_radius_m=float(radii[0] if cut_radius is None else cut_radius), cut_uncertainty_m=unc,
                     base_gap_m=float(base_gap))


def instance(label, stem, score=0.9, pixels=2000, in_box=1.0, two_ridges=0.0, detection=True) -> Instance:
    from dataclasses import replace

    det = Detection((10.0, 20.0, 30.0, 200.0), score) if detection else None
    return Instance(label, det, MaskShape(pixels, in_box, two_ridges),
                    None if stem is None else replace(stem, stem_id=label))
