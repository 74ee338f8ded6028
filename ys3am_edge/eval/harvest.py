"""`ys3am-edge eval harvest`: what the harvester cuts, measured end to end on simulated drives.

Each sequence (`sim/sequence.py`: one scene, the harvester's camera driving along the ridge, the
odometry it would report) is played frame by frame through the real harvest loop
(`runtime/loop.py`: the configured detector and segmenter, the truth's masks with `true_masks`, or
the truth's boxes and the segmenter with `true_boxes`; the geometry; the plausibility gates, grade,
field-frame tracker and ordering of `harvest/select.py`) which sends its targets over a private
virtual CAN bus to the controller simulator. An acknowledged target is cut: the next frames are
rendered without that spear above its cut height, and the runtime's own verification (`harvest/select.py`:
after the controller reports the cut finished, nothing taller than the stub stands at the cut point
in the next frames) says whether it sees the spear gone.

Every target that went onto the bus is scored against the truth of the frame it came from, in the
robot frame (the camera is fixed on the machine, so the nominal mount maps the true camera-frame cut
point into the arm's frame exactly): `score_target`.

What is made non-binding, and why: the loop runs here slower than the camera (renders are ~0.3 s a
frame), so the bridge's real-time limits (target age 0.25 s, 50 ms per answer, the controller's
3.44 s per cut and 4-place queue) would measure this machine's speed, not the harvest decisions.
They are relaxed to values nothing here reaches; `run` and `bench` measure them.

The sequences' robot frame has its origin at the camera's nominal position; the configured
workspace (sized for an arm under the camera) is placed with its x-middle under the point the
optical axis meets the ridge (`eval_workspace`), its extents unchanged.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ys3am_edge.types import Detection, Frame

KINDS = ("true", "wrong_spear", "immature", "not_a_spear")
TRUE_TOLERANCE_M = 0.010  # a target within this of a ripe spear's true cut point is true
SPEAR_TOLERANCE_M = 0.030  # no spear axis within this: the target is on no spear at all
CUT_REACH_M = 0.015  # an acknowledged target cuts the spear whose axis passes this close
# what a rejected stem-frame was on: a harvestable spear, another (too short, out of reach, rarely
# seen), the stub of a spear already cut, or no spear (its box overlaps no true spear's)
BY_TRUTH = ("harvestable", "other_spear", "cut", "no_spear")


# --- scoring (pure: tested on hand-made truth) ------------------------------------------------

@dataclass(frozen=True)
class TruthSpear:
    """One true spear as seen in one frame, robot frame."""

    spear_id: int
    cut_point: np.ndarray  # (3,)
    axis: np.ndarray  # (M,3) polyline, base to tip
    length_m: float


@dataclass(frozen=True)
class Verdict:
    kind: str  # one of KINDS
    spear_id: int | None  # the spear it is on (true), or nearest to (wrong_spear, immature)
    error_m: float | None  # distance to that spear's true cut point
    # that distance split along the spear's axis at its cut point (signed, + toward the tip: cut too
    # high) and across it (beside the spear: a neighbour, or between two): a cut at the wrong height
    # and a cut on the wrong spear are different faults
    along_m: float | None = None
    across_m: float | None = None
    # of `across`, the part along the camera's line of sight (signed, + farther than the axis): a
    # depth or radius error of the stem model, where the rest (sideways in the image) is the mask's
    across_depth_m: float | None = None


def distance_to_polyline(p, poly) -> float:
    p, poly = np.asarray(p, float), np.atleast_2d(np.asarray(poly, float))
    if len(poly) == 1:
        return float(np.linalg.norm(p - poly[0]))
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def split_error(p, cut_point, axis, camera=None) -> tuple[float, float, float | None]:
    """(signed distance along the axis, distance across it, the across part along the line of sight
    from `camera`, signed: + farther) of `p` from `cut_point`, with the axis direction that of the
    polyline's segment nearest the cut point (base to tip). Without `camera` the last is None."""
    p, c, poly = np.asarray(p, float), np.asarray(cut_point, float), np.atleast_2d(np.asarray(axis, float))
    d = p - c
    if len(poly) < 2:
        return 0.0, float(np.linalg.norm(d)), None
    mid = 0.5 * (poly[:-1] + poly[1:])
    i = int(np.argmin(np.linalg.norm(mid - c, axis=1)))
    u = poly[i + 1] - poly[i]
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    along = float(d @ u)
    perp = d - along * u
    depth = None
    if camera is not None:
        ray = c - np.asarray(camera, float)
        w = ray - float(ray @ u) * u  # the line of sight, square to the axis
        n = float(np.linalg.norm(w))
        depth = float(perp @ (w / n)) if n > 1e-9 else None
    return along, float(np.linalg.norm(perp)), depth


def on_mother_stalk(p, stalks: list[np.ndarray], spears: list[TruthSpear],
                    tol_m: float = SPEAR_TOLERANCE_M) -> bool:
    """A target within `tol_m` of a mother stalk's line (base to top, robot frame) and nearer to it
    than to any spear's axis: the false alarm a grower fears most (a cut stalk costs next year's
    yield), counted apart from the kind, which only speaks of spears."""
    p = np.asarray(p, float)
    d = min((distance_to_polyline(p, s) for s in stalks), default=math.inf)
    ds = min((distance_to_polyline(p, s.axis) for s in spears), default=math.inf)
    return d <= tol_m and d < ds


def score_target(p, spears: list[TruthSpear], min_length_m: float, true_tol_m: float = TRUE_TOLERANCE_M,
                 spear_tol_m: float = SPEAR_TOLERANCE_M, camera=None) -> Verdict:
    """`true`: within `true_tol_m` of the true cut point of a spear at least `min_length_m` long
    (the nearest such); else, among the spears whose axis passes within `spear_tol_m`, the one
    whose cut point is nearest makes it `immature` (shorter than the grade's minimum) or
    `wrong_spear` (a ripe spear, but not at its cut point: another spear, or the right one cut in the
    wrong place); `not_a_spear` when no spear axis is within `spear_tol_m`. The error is split along
    and across that spear's axis, and with `camera` (its position, same frame) the across part along
    the line of sight (`split_error`)."""
    p = np.asarray(p, float)
    d_cut = {s.spear_id: float(np.linalg.norm(p - s.cut_point)) for s in spears}
    ripe = [s for s in spears if s.length_m >= min_length_m and d_cut[s.spear_id] <= true_tol_m]
    if ripe:
        s = min(ripe, key=lambda s: d_cut[s.spear_id])
        return Verdict("true", s.spear_id, d_cut[s.spear_id], *split_error(p, s.cut_point, s.axis, camera))
    # the cut point itself lies on the axis line below the seen part: the axis runs from the base
    near = [s for s in spears if min(distance_to_polyline(p, s.axis), d_cut[s.spear_id]) <= spear_tol_m]
    if not near:
        return Verdict("not_a_spear", None, None)
    s = min(near, key=lambda s: d_cut[s.spear_id])
    return Verdict("immature" if s.length_m < min_length_m else "wrong_spear", s.spear_id, d_cut[s.spear_id],
                   *split_error(p, s.cut_point, s.axis, camera))


def wilson_interval(k: int, n: int, z: float = 1.96) -> list[float] | None:
    """95 % Wilson score interval of a share k / n (None for n = 0): how far the rate could move
    from sampling alone. On 243 spears a recall near 84 % spans about +-4.5 points, so smaller
    differences between two configurations say little (docs/perception-field.md §33)."""
    if n <= 0:
        return None
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / d
    return [round(max(0.0, centre - half), 4), round(min(1.0, centre + half), 4)]


def summarise(targets: list[dict], harvestable: list[set] | dict, sequences: int, frames: int,
              verified: int = 0, not_verified: int = 0) -> dict:
    """The figures from the scored targets of all sequences. `targets`: dicts with `sequence`,
    `kind`, `spear_id`, `error_m` and, optionally, `along_m`, `across_m`, `across_depth_m` (as
    `score_target` gives, in sending order; the last three make `wrong_spear_split`); `harvestable`: per
    sequence, the harvestable spear ids (a list indexed by sequence number, or a dict keyed by the
    targets' sequence names, e.g. "SEED/Q"). A duplicate is a target on a spear (the one its verdict
    names) that already had one in that sequence; a false cut is a target that is not `true` or is a
    duplicate. `duplicates_after_missed_cut`: those of them whose spear had only targets off its cut
    point before (the earlier cut missed: a second try, not a second cut); still duplicates.
    `verification_vs_truth`: the runtime's verdicts (`verified`) against whether the target cut a
    spear (`cut_spears`), for the targets that have both."""
    counts = {k: 0 for k in KINDS}
    seen: set = set()
    hit_before: set = set()  # spears that had a true target
    duplicates = false_cuts = on_stalks = retries = 0
    true_spears: set = set()
    errors, errors_true = [], []
    wrong_split = []  # (along, across, its line-of-sight part or None) of the wrong_spear targets
    for t in targets:
        counts[t["kind"]] += 1
        if t["kind"] == "wrong_spear" and t.get("along_m") is not None:
            depth = t.get("across_depth_m")
            wrong_split.append((t["along_m"] * 1e3, t["across_m"] * 1e3, None if depth is None else depth * 1e3))
        key = (t["sequence"], t["spear_id"])
        dup = t["spear_id"] is not None and key in seen
        retries += dup and key not in hit_before
        if t["spear_id"] is not None:
            seen.add(key)
            if t["kind"] == "true":
                hit_before.add(key)
        duplicates += dup
        false_cuts += dup or t["kind"] != "true"
        on_stalks += t["kind"] != "true" and bool(t.get("on_mother_stalk"))
        if t["kind"] == "true" and not dup:
            true_spears.add(key)
        if t["error_m"] is not None:
            errors.append(t["error_m"] * 1e3)
            if t["kind"] == "true":
                errors_true.append(t["error_m"] * 1e3)
    keyed = harvestable.items() if isinstance(harvestable, dict) else enumerate(harvestable)
    n_harv, hit = 0, 0
    for q, h in keyed:
        n_harv += len(h)
        hit += sum(1 for s in h if (q, s) in true_spears)

    def pct(v, q):
        return round(float(np.percentile(v, q)), 2) if v else None

    # the runtime's verdict on each cut against what the cut did (targets with both known)
    vt = Counter(("verified" if t["verified"] else "not_verified") + ("_cut" if t["cut_spears"] else "_nothing_cut")
                 for t in targets if t.get("verified") is not None and "cut_spears" in t)
    n = len(targets)
    return {"sequences": sequences, "frames": frames, "harvestable": n_harv, "targets": n,
            "true_targets": counts["true"], "wrong_spear": counts["wrong_spear"], "immature": counts["immature"],
            "not_a_spear": counts["not_a_spear"], "duplicates": duplicates,
            "duplicates_after_missed_cut": retries, "false_on_mother_stalks": on_stalks,
            "false_cut_rate": round(false_cuts / n, 4) if n else 0.0,
            "harvest_recall": round(hit / n_harv, 4) if n_harv else None,
            "false_cut_rate_ci95": wilson_interval(false_cuts, n), "harvest_recall_ci95": wilson_interval(hit, n_harv),
            "cut_error_mm": {"p50": pct(errors, 50), "p95": pct(errors, 95)},
            "cut_error_true_mm": {"p50": pct(errors_true, 50), "p95": pct(errors_true, 95)},
            "true_targets_not_harvestable": len(true_spears) - hit,
            "wrong_spear_split": _wrong_split(wrong_split),
            "verified": verified, "not_verified": not_verified,
            "verification_vs_truth": {k: vt[k] for k in ("verified_cut", "verified_nothing_cut", "not_verified_cut",
                                                         "not_verified_nothing_cut")}}


def _wrong_split(split: list[tuple[float, float, float | None]]) -> dict:
    """The wrong_spear targets by their larger error component: `wrong_height` (more along the
    spear's axis than across it: the right spear cut too high or too low; `too_high` of them above
    the true cut point) or `beside` (more across: a neighbour's cut point, or between two spears);
    of those beside, `beside_in_depth` with more of it along the camera's line of sight than
    sideways in the image (the stem model's depth or radius; `beside_farther` of them placed behind
    the axis), the rest sideways (the mask's place); with the median of each component in mm."""
    height = [a for a, c, _ in split if abs(a) >= c]
    beside = [(c, z) for a, c, z in split if abs(a) < c and z is not None]
    in_depth = [z for c, z in beside if abs(z) >= math.sqrt(max(c * c - z * z, 0.0))]
    return {"wrong_height": len(height), "too_high": sum(a > 0 for a in height),
            "beside": len(split) - len(height), "beside_in_depth": len(in_depth),
            "beside_farther": sum(z > 0 for z in in_depth),
            "along_abs_p50_mm": round(float(np.median([abs(a) for a, _, _ in split])), 2) if split else None,
            "across_p50_mm": round(float(np.median([c for _, c, _ in split])), 2) if split else None}


# --- the loop over simulated drives -----------------------------------------------------------

class TruthPerception:
    """The detector and segmenter replaced by the simulator's truth: each spear visible in the frame
    is one detection (the box of its true mask, score 1: the truth is certain) with its true mask.
    Set `labels` to the frame's true label image before the loop processes it."""

    card = None

    def __init__(self):
        self.labels: np.ndarray | None = None
        self.keep: set[int] | None = None  # the truth ids to box (None: every labelled one)

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        self._dets = {}
        lab = self.labels
        vs, us = np.nonzero(lab)
        ids = lab[vs, us]
        for k in (int(x) for x in np.unique(ids)):
            if self.keep is not None and k not in self.keep:
                continue
            sel = ids == k
            u, v = us[sel], vs[sel]
            self._dets[k] = Detection((float(u.min()), float(v.min()), float(u.max() + 1), float(v.max() + 1)), 1.0)
        return list(self._dets.values())

    def segment_instances(self, rgb: np.ndarray, dets: list[Detection]):
        from ys3am_edge.harvest.instance import instances_from_labels

        return self.labels, instances_from_labels(self.labels, self._dets)


class TruthBoxPerception(TruthPerception):
    """The detector replaced by the truth's boxes (as `TruthPerception`), the masks from the
    configured segmenter: with `TruthPerception` and the real perception it tells which model loses
    a spear (a spear lost here and not with true masks was lost by the segmenter). Only spears a
    detector is asked to find are boxed (`keep`: the labelling policy's visibility, not yet cut: the
    stub of a cut spear is no spear)."""

    def __init__(self, perception):
        super().__init__()
        self.perception = perception

    def segment_instances(self, rgb: np.ndarray, dets: list[Detection]):
        return self.perception.segment_instances(rgb, dets)


def eval_workspace(ws_cfg, seq):
    """The configured workspace's extents, its x-middle moved under the point where the nominal
    optical axis meets the ridge (the sequences' robot origin is the camera)."""
    from firmware_bridge.client import Workspace

    look = seq.height_m / math.tan(math.radians(seq.pitch_deg))
    shift = look - 0.5 * (ws_cfg.x_min_m + ws_cfg.x_max_m)
    return Workspace(ws_cfg.x_min_m + shift, ws_cfg.x_max_m + shift, ws_cfg.y_min_m, ws_cfg.y_max_m,
                     ws_cfg.z_min_m, ws_cfg.z_max_m)


def _truth_stalks(truth: dict, rot: np.ndarray) -> list[np.ndarray]:
    """Each mother stalk of the frame's truth as a (2, 3) line, base to top, robot frame."""
    return [np.stack([rot @ np.asarray(n["base_m"]), rot @ np.asarray(n["top_m"])])
            for n in truth.get("negatives", [])]


def _truth_spears(truth: dict, rot: np.ndarray) -> list[TruthSpear]:
    return [TruthSpear(s["id"], rot @ np.asarray(s["cut_point_m"]), np.asarray(s["axis_m"]) @ rot.T,
                       float(s["length_m"])) for s in truth["spears"]]


def labelled(spear: dict, sim_cfg) -> bool:
    """A spear of a frame's truth the labelling policy counts as visible (`sim.min_visible_pixels`,
    `sim.min_visible_fraction`): one a detector is asked to find."""
    return (spear["visible_pixels"] >= sim_cfg.min_visible_pixels
            and spear["visible_fraction"] >= sim_cfg.min_visible_fraction)


def drive_settings(cfg, frames: int, speed_mps: float):
    """(SequenceSettings, RenderSettings) of the drives `eval harvest` renders: the camera's rate and
    resolution, the simulator's weather, augmentations and depth model. `eval segment --sequences`
    takes the same, so both read the very same frames."""
    from ys3am_edge.sim.render import RenderSettings
    from ys3am_edge.sim.sequence import SequenceSettings

    return (SequenceSettings(count=frames, speed_mps=speed_mps, fps=cfg.camera.fps),
            RenderSettings(weather=cfg.sim.weather, resolution=cfg.camera.resolution,
                           cut_height_m=cfg.harvest.cut_height_m, augment=tuple(cfg.sim.augment),
                           augment_prob=cfg.sim.augment_prob, depth=cfg.sim.depth))


def harvestable_ids(truths: list[dict], rot: np.ndarray, ws, min_length_m: float, k: int, sim_cfg) -> set:
    """Spears at least `min_length_m` long seen (the labelling policy's visibility, `labelled`) in at
    least `k` frames with their true cut point in the workspace."""
    frames: dict[int, int] = {}
    for truth in truths:
        for s in truth["spears"]:
            if labelled(s, sim_cfg) and ws.contains(tuple(float(x) for x in rot @ np.asarray(s["cut_point_m"]))):
                frames[s["id"]] = frames.get(s["id"], 0) + 1
    lengths = {s["id"]: s["length_m"] for s in truths[0]["spears"]} if truths else {}
    return {i for i, n in frames.items() if n >= k and lengths[i] >= min_length_m}


def spear_of_instances(instances, truth_spears: list[dict], min_iou: float = 0.3) -> dict[int, int]:
    """Instance label -> the truth spear id its detection box overlaps most (box IoU with the
    spear's visible box at least `min_iou`); instances on no spear are left out."""
    from ys3am_edge.eval.detect import iou_matrix

    with_box = [i for i in instances if i.detection is not None]
    vis = [(t["id"], t["visible_box"]) for t in truth_spears if t.get("visible_box")]
    if not with_box or not vis:
        return {}
    iou = iou_matrix(np.array([i.detection.box_xyxy for i in with_box]), np.array([b for _, b in vis]))
    best = iou.argmax(axis=1)
    return {i.label: vis[j][0] for i, j, v in zip(with_box, best, iou.max(axis=1)) if v >= min_iou}


def lost_spears(seen: dict, targeted: set, true_hit: set, harvestable: set) -> dict[int, str]:
    """For each harvestable spear without a true target, the stage that lost it: `not_detected`
    (no instance on it in any frame), `rejected:<reason>` (instances, none passed the single-frame
    gates; the most frequent reason), `not_confirmed` (passed them, but the tracker never confirmed
    it or the selector held it back: the most frequent later reason; `target_on_another_spear` when
    that is a target made from its instance that was scored on a neighbour, whose cut point is
    nearer), `off_target` (a target went to it, not within the true tolerance). `seen`: spear id ->
    {reason or "target": frames}."""
    passed_gates = {"not_confirmed", "awaiting_base", "already_sent", "in_flight", "inconsistent_length",
                    "track_too_short", "same_spear", "target"}
    out: dict[int, str] = {}
    for sid in sorted(harvestable - true_hit):
        reasons = seen.get(sid, {})
        if sid in targeted:
            key = "off_target"
        elif not reasons:
            key = "not_detected"
        elif not any(r in passed_gates for r in reasons):
            key = "rejected:" + max(reasons, key=reasons.get)
        else:
            later = {r: n for r, n in reasons.items() if r in passed_gates}
            key = max(later, key=later.get)
            key = "target_on_another_spear" if key == "target" else key
        out[sid] = key
    return out


def why_missed(seen: dict, targeted: set, true_hit: set, harvestable: set) -> dict:
    """`lost_spears` counted by stage."""
    return dict(sorted(Counter(lost_spears(seen, targeted, true_hit, harvestable).values()).items()))


def run(cfg, seed: int, sequences: int, frames: int = 40, speed_mps: float = 0.2, true_masks: bool = False,
        keep_false: int = 6, log=None, true_boxes: bool = False) -> tuple[dict, dict]:
    """Run the harvest loop over `sequences` drives of `frames` frames. Returns (the figures, the
    material for the report: errors, false-target frames, per sequence). `true_masks`: the truth
    instead of both models; `true_boxes`: the truth instead of the detector only."""
    if true_masks and true_boxes:
        raise ValueError("true_masks and true_boxes: choose one")
    from firmware_bridge.client import ClientSettings, ControllerClient
    from firmware_bridge.simulator import ControllerSimulator, SimulatorSettings
    from firmware_bridge.transport import LinkSettings, open_link
    from ys3am_edge.geometry.stem import params_from_config
    from ys3am_edge.harvest.handeye import HandEye
    from ys3am_edge.harvest.select import Grade, SelectionRules, TargetSelector
    from ys3am_edge.progress import Progress
    from ys3am_edge.runtime.loop import HarvestLoop
    from ys3am_edge.sim.sequence import mount_rotation, render_sequence_frame

    log = log or (lambda m: None)
    seq, settings = drive_settings(cfg, frames, speed_mps)
    if true_masks:
        perception = TruthPerception()
    else:
        from ys3am_edge.runtime.perception import Perception

        perception = Perception.from_config(cfg.models)
        if true_boxes:
            perception = TruthBoxPerception(perception)
    rot = mount_rotation(seq)
    hand_eye = HandEye(rot, np.zeros(3))
    ws = eval_workspace(cfg.bridge.workspace, seq)
    rules = SelectionRules.from_config(cfg.harvest, perception.card)
    grade = Grade.from_config(cfg.harvest)
    params = params_from_config(cfg)
    b = cfg.bridge
    client_settings = ClientSettings(max_target_age_s=3600.0, ack_timeout_s=2.0, retries=b.retries,
                                     heartbeat_hz=b.heartbeat_hz, link_timeout_s=30.0, workspace=ws)
    sim_settings = SimulatorSettings(ws, cycle_time_s=0.001, queue_size=255, heartbeat_hz=b.heartbeat_hz,
                                     host_timeout_s=30.0)
    scored, harvest_sets, false_frames, per_seq = [], [], [], []
    rejections: dict[str, int] = {}
    # reason -> {"harvestable", "other_spear", "cut", "no_spear": stem-frames}: which gate costs harvestable spears
    by_truth: dict[str, Counter] = {}
    lost_rows: list[dict] = []
    verified = not_verified = errors = pending_at_end = 0
    progress = Progress(sequences * frames, "eval harvest", "frames")
    number = 0
    for q in range(sequences):
        link = LinkSettings("can", "virtual", f"ys3am-eval-{os.getpid()}-{seed}-{q}")
        sim = ControllerSimulator(open_link(link), sim_settings).start()
        client = ControllerClient(open_link(link), client_settings)
        client.start()
        try:
            if not client.wait_link_up(30.0):
                raise RuntimeError("eval harvest: the controller simulator did not answer on the virtual bus")
            loop = HarvestLoop(None, perception, params, TargetSelector(rules, hand_eye, ws), client, None,
                               max_targets_per_frame=2, log=log)
            cut: set[int] = set()
            rows_by_target: dict[int, dict] = {}  # target id -> its row (for the runtime's verification)
            truths = []
            seq_targets = []
            targeted: set[int] = set()
            seen_as: dict[int, dict[str, int]] = {}  # truth spear -> {why not a target / "target": frames}
            rejected_on: list[tuple[str, int | None]] = []  # (reason, truth spear, -1 its stub, None) per stem-frame
            for k in range(frames):
                f = render_sequence_frame(seed, q, k, settings, seq, cut=frozenset(cut))
                truth = f.truth
                truths.append(truth)
                o = truth["odometry"]
                odo = (o["x_m"], o["y_m"], o["yaw_rad"])
                if true_masks or true_boxes:
                    perception.labels = f.labels
                if true_boxes:
                    perception.keep = {s["id"] for s in truth["spears"] if s["id"] not in cut and labelled(s, cfg.sim)}
                frame = Frame(f.color, f.depth, f.intrinsics, time.monotonic(), number,
                              tuple(float(x) for x in truth["gravity"]), odo)
                number += 1
                res = loop.process(frame)
                # the controller's answers to this frame's targets before the next frame: a harvester
                # whose arm cuts a spear before the camera sees that place again
                arrived = res.arrived + loop.drain(5.0)
                # ... and its report of the cuts finished (the runtime starts verifying from it)
                client.wait_cuts_reported(2.0)
                loop.take_cuts()
                errors += res.error is not None
                if res.choice is not None:
                    sent = {t.extras.get("stem_id") for t in res.choice.targets}
                    on_spear = spear_of_instances(res.instances, truth["spears"])
                    rejected_on += [(why.value, -1 if on_spear.get(label) in cut else on_spear.get(label))
                                    for label, why in res.choice.reasons.items()]
                    for label, sid in on_spear.items():
                        why = "target" if label in sent else getattr(res.choice.reasons.get(label), "value", "unknown")
                        seen_as.setdefault(sid, {})
                        seen_as[sid][why] = seen_as[sid].get(why, 0) + 1
                for target_id, gone in res.choice.verified if res.choice is not None else ():
                    rows_by_target[target_id]["verified"] = gone
                    verified += gone
                    not_verified += not gone
                spears = _truth_spears(truth, rot)
                stalks = _truth_stalks(truth, rot)
                for target, outcome in ((a.target, a.outcome) for a in arrived):
                    if outcome.attempts == 0:
                        continue
                    # the sequences' robot frame has its origin at the camera (module docstring)
                    v = score_target(target.position_m, spears, grade.min_length_m, camera=np.zeros(3))
                    true_len = next((s.length_m for s in spears if s.spear_id == v.spear_id), None)
                    row = {"sequence": q, "frame": k, "kind": v.kind, "spear_id": v.spear_id, "error_m": v.error_m,
                           "along_m": None if v.along_m is None else round(v.along_m, 4),
                           "across_m": None if v.across_m is None else round(v.across_m, 4),
                           "across_depth_m": None if v.across_depth_m is None else round(v.across_depth_m, 4),
                           "true_length_m": None if true_len is None else round(float(true_len), 4),
                           "on_mother_stalk": v.kind != "true" and on_mother_stalk(target.position_m, stalks, spears),
                           "status": outcome.status, "position_m": [round(x, 4) for x in target.position_m],
                           "track_id": target.extras.get("track_id"), "tip_seen": target.extras.get("tip_seen"),
                           "base_widening": target.extras.get("base_widening"),
                           "base_seen": target.extras.get("base_seen"), "base_gap_m": target.extras.get("base_gap_m"),
                           "uncertainty_m": round(float(target.uncertainty_m), 4),
                           "score": round(float(target.confidence), 3), "length_m": round(float(target.length_m), 4),
                           "verified": None}
                    seq_targets.append(row)
                    rows_by_target[target.target_id] = row
                    dup = v.spear_id is not None and v.spear_id in targeted
                    if v.spear_id is not None:
                        targeted.add(v.spear_id)
                    if (v.kind != "true" or dup) and len(false_frames) < keep_false:
                        # its detection, where the target was chosen in this frame (labels are per frame)
                        this_frame = res.choice is not None and any(t is target for t in res.choice.targets)
                        inst = next((i for i in res.instances if i.label == target.extras.get("stem_id")),
                                    None) if this_frame else None
                        box = None if inst is None or inst.detection is None else inst.detection.box_xyxy
                        false_frames.append({**row, "duplicate": dup, "color": f.color.copy(), "box": box,
                                             "intrinsics": f.intrinsics, "rot": rot,
                                             "truth_cut_points": [(s.spear_id, s.cut_point, s.length_m)
                                                                  for s in spears]})
                    if outcome.acked:
                        row["cut_spears"] = [s.spear_id for s in spears if s.spear_id not in cut and
                                             distance_to_polyline(target.position_m, s.axis) <= CUT_REACH_M]
                        cut.update(row["cut_spears"])
                progress.update()
            # cut in the last frames: too few frames left to verify
            pending_at_end += sum(r["status"] == "acked" and r["verified"] is None for r in seq_targets)
            loop.close()
            for key, n in loop.stats.rejections.items():
                rejections[key] = rejections.get(key, 0) + n
        finally:
            client.close()
            sim.close()
        harv = harvestable_ids(truths, rot, ws, grade.min_length_m, rules.confirm_frames, cfg.sim)
        harvest_sets.append(harv)
        for why, sid in rejected_on:
            by_truth.setdefault(why, Counter())["no_spear" if sid is None else "cut" if sid == -1 else
                                                "harvestable" if sid in harv else "other_spear"] += 1
        true_hit = {t["spear_id"] for t in seq_targets if t["kind"] == "true"}
        lost_rows += [{"sequence": q, "spear_id": sid, "why": key, "seen_as": seen_as.get(sid, {})}
                      for sid, key in lost_spears(seen_as, targeted, true_hit, harv).items()]
        scored += seq_targets
        s1 = summarise([{**t, "sequence": 0} for t in seq_targets], [harv], 1, frames)
        per_seq.append({"sequence": q, "spears": len(truths[0]["spears"]) if truths else 0,
                        **{k: s1[k] for k in ("harvestable", "targets", "true_targets", "wrong_spear", "immature",
                                              "not_a_spear", "duplicates", "harvest_recall")}})
    res = summarise(scored, harvest_sets, sequences, sequences * frames, verified, not_verified)
    res.update({"verify_pending": pending_at_end, "seed": seed, "frames_per_sequence": frames, "speed_mps": speed_mps,
                "masks": "true" if true_masks else "true-box" if true_boxes else "detected",
                "grade": grade.name,
                "min_length_m": grade.min_length_m, "confirm_frames": rules.confirm_frames,
                "workspace_m": [ws.x_min, ws.x_max, ws.y_min, ws.y_max, ws.z_min, ws.z_max],
                "rejections": dict(sorted(rejections.items())),
                "rejections_by_truth": {k: {w: int(by_truth[k][w]) for w in BY_TRUTH} for k in sorted(by_truth)},
                "missed": dict(sorted(Counter(r["why"] for r in lost_rows).items())),
                "frame_errors": errors,
                "per_sequence": per_seq})
    detail = {"errors_mm": [t["error_m"] * 1e3 for t in scored if t["error_m"] is not None],
              "false_frames": false_frames, "targets": scored, "lost": lost_rows, "harvestable": harvest_sets}
    return res, detail


def parse_seeds(text: str, sequences: int) -> list[tuple[int, int]]:
    """`--seeds 78:4,77:4,5050`: (seed, sequences) pairs; a seed without `:N` runs `sequences`."""
    out = []
    for item in text.split(","):
        seed, _, n = item.strip().partition(":")
        try:
            pair = (int(seed), int(n) if n else sequences)
        except ValueError:
            raise ValueError(f"{item.strip()!r} is not SEED or SEED:SEQUENCES") from None
        if not (0 <= pair[0] < 2**31 and 1 <= pair[1] <= 1000):
            raise ValueError(f"{item.strip()!r}: a seed in [0, 2^31), 1-1000 sequences")
        out.append(pair)
    if len({s for s, _ in out}) != len(out):
        raise ValueError("a seed is listed twice (its sequences would be counted twice)")
    return out


PER_SEED = ("harvestable", "targets", "true_targets", "wrong_spear", "immature", "not_a_spear", "duplicates",
            "false_cut_rate", "harvest_recall", "cut_error_mm")


def run_many(cfg, seeds: list[tuple[int, int]], frames: int = 40, speed_mps: float = 0.2, true_masks: bool = False,
             keep_false: int = 6, log=None, true_boxes: bool = False) -> tuple[dict, dict]:
    """`run` over several (seed, sequences), the figures summed the way one run sums its sequences
    (`summarise` over every target and every harvestable spear: a false cut rate over all targets, not a
    mean of the seeds' rates), with each seed's own figures in `per_seed`. Sequences are named
    "SEED/Q" in the per-sequence, lost-spear and target tables."""
    if len(seeds) == 1:
        return run(cfg, seeds[0][0], seeds[0][1], frames, speed_mps, true_masks, keep_false=keep_false, log=log,
                   true_boxes=true_boxes)
    rows, sets, lost, false_frames, per_seq, per_seed = [], {}, [], [], [], []
    rejections, missed, by_truth = Counter(), Counter(), {}
    counts = Counter()
    for seed, n in seeds:
        res, det = run(cfg, seed, n, frames, speed_mps, true_masks, keep_false=keep_false - len(false_frames), log=log,
                       true_boxes=true_boxes)
        per_seed.append({"seed": seed, "sequences": n, **{k: res[k] for k in PER_SEED}})
        rows += [{**t, "sequence": f"{seed}/{t['sequence']}"} for t in det["targets"]]
        sets.update({f"{seed}/{q}": h for q, h in enumerate(det["harvestable"])})
        lost += [{**r, "sequence": f"{seed}/{r['sequence']}"} for r in det["lost"]]
        false_frames += [{**f, "sequence": f"{seed}/{f['sequence']}"} for f in det["false_frames"]]
        per_seq += [{**q, "sequence": f"{seed}/{q['sequence']}"} for q in res["per_sequence"]]
        rejections.update(res["rejections"])
        missed.update(res["missed"])
        for k, v in res["rejections_by_truth"].items():
            by_truth.setdefault(k, Counter()).update(v)
        counts.update({k: res[k] for k in ("verified", "not_verified", "verify_pending", "frame_errors")})
    total = len(sets)
    out = summarise(rows, sets, total, total * frames, counts["verified"], counts["not_verified"])
    # the run settings are the same in every seed's run: the last one's
    out.update({"verify_pending": counts["verify_pending"], "seeds": ",".join(f"{s}:{n}" for s, n in seeds),
                **{k: res[k] for k in ("frames_per_sequence", "speed_mps", "masks", "grade", "min_length_m",
                                         "confirm_frames", "workspace_m")},
                "rejections": dict(sorted(rejections.items())),
                "rejections_by_truth": {k: {w: int(by_truth[k][w]) for w in BY_TRUTH} for k in sorted(by_truth)},
                "missed": dict(sorted(missed.items())), "frame_errors": counts["frame_errors"],
                "per_seed": per_seed, "per_sequence": per_seq})
    detail = {"errors_mm": [t["error_m"] * 1e3 for t in rows if t["error_m"] is not None],
              "false_frames": false_frames, "targets": rows, "lost": lost, "harvestable": list(sets.values())}
    return out, detail


# --- the report -------------------------------------------------------------------------------

def histogram_png(path: Path, errors_mm: list[float], p50, p95, bin_mm: float = 1.0, top_mm: float = 30.0) -> None:
    """Cut-point error histogram (1 mm bins to 30 mm, the last bin holds everything beyond), drawn
    with OpenCV."""
    import cv2

    W, H, L, R, T, B = 640, 360, 50, 20, 30, 50
    img = np.full((H, W, 3), 255, np.uint8)
    n_bins = int(round(top_mm / bin_mm))
    e = np.minimum(np.asarray(errors_mm, float), top_mm - 1e-9) if len(errors_mm) else np.zeros(0)
    counts = np.bincount((e // bin_mm).astype(int), minlength=n_bins)[:n_bins] if len(e) else np.zeros(n_bins, int)
    top = max(int(counts.max()) if len(counts) else 0, 1)
    pw, ph = W - L - R, H - T - B
    cv2.rectangle(img, (L, T), (L + pw, T + ph), (0, 0, 0), 1)
    for i, c in enumerate(counts):
        x0 = L + int(i * pw / n_bins)
        x1 = L + int((i + 1) * pw / n_bins) - 1
        y = T + ph - int(round(c / top * ph))
        cv2.rectangle(img, (x0, y), (x1, T + ph), (60, 140, 60) if (i + 1) * bin_mm <= 10 else (60, 60, 200), -1)
    for mm in range(0, int(top_mm) + 1, 5):
        x = L + int(mm / top_mm * pw)
        cv2.line(img, (x, T + ph), (x, T + ph + 4), (0, 0, 0), 1)
        cv2.putText(img, str(mm) + ("+" if mm == int(top_mm) else ""), (x - 8, T + ph + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, str(top), (8, T + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "0", (30, T + ph), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "cut-point error (mm), targets on a spear", (L, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    for value, name, col in ((p50, "p50", (200, 120, 0)), (p95, "p95", (0, 0, 200))):
        if value is None:
            continue
        x = L + int(min(value, top_mm) / top_mm * pw)
        cv2.line(img, (x, T), (x, T + ph), col, 1)
        cv2.putText(img, f"{name} {value:.1f}", (x + 3, T + 12 + (14 if name == "p95" else 0)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
    cv2.putText(img, f"{len(errors_mm)} targets", (W - 130, T - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0),
                1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def false_target_png(path: Path, item: dict) -> None:
    """The frame a false target came from: the target (red cross, its verdict; its detection's box
    with score and modelled length where the frame still has it), the true cut points (green: ripe,
    yellow: too short), drawn with OpenCV."""
    import cv2

    img = cv2.cvtColor(item["color"], cv2.COLOR_RGB2BGR)
    intr, rot = item["intrinsics"], item["rot"]

    def px(p_robot):
        c = rot.T @ np.asarray(p_robot, float)  # robot -> camera (zero translation)
        if c[2] <= 1e-6:
            return None
        return int(round(intr.fx * c[0] / c[2] + intr.ppx)), int(round(intr.fy * c[1] / c[2] + intr.ppy))

    for sid, cp, length in item["truth_cut_points"]:
        uv = px(cp)
        if uv is not None:
            col = (0, 200, 0) if length >= item.get("min_length_m", 0.0) else (0, 220, 220)
            cv2.circle(img, uv, 5, col, 2)
            cv2.putText(img, f"{sid}: {length * 100:.0f} cm", (uv[0] + 7, uv[1] + 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4, col, 1, cv2.LINE_AA)
    if item.get("box") is not None:  # the detection the target came from, with its score and length
        x0, y0, x1, y1 = (int(round(v)) for v in item["box"])
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 255), 1)
        cv2.putText(img, f"score {item['score']:.2f}, {item['length_m'] * 100:.0f} cm", (x0, max(y0 - 4, 30)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 255), 1, cv2.LINE_AA)
    uv = px(item["position_m"])
    if uv is not None:
        cv2.drawMarker(img, uv, (0, 0, 255), cv2.MARKER_CROSS, 16, 2)
    label = item["kind"] + (" (duplicate)" if item["duplicate"] else "")
    err = "" if item["error_m"] is None else f", {item['error_m'] * 1e3:.0f} mm from spear {item['spear_id']}"
    cv2.putText(img, f"seq {item['sequence']} frame {item['frame']}: {label}{err}", (8, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 255), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def write_report(out: Path, res: dict, detail: dict, command: str) -> list[Path]:
    """REPORT.md with the figures, `<stem>-errors.png` and `<stem>-false-N.png` beside it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stem = out.with_suffix("")
    hist = Path(f"{stem}-errors.png")
    histogram_png(hist, detail["errors_mm"], res["cut_error_mm"]["p50"], res["cut_error_mm"]["p95"])
    files = [out, hist]
    for old in out.parent.glob(f"{stem.name}-false-*.png"):  # a previous run's: not this report's pictures
        old.unlink()
    for i, item in enumerate(detail["false_frames"]):
        p = Path(f"{stem}-false-{i + 1}.png")
        false_target_png(p, {**item, "min_length_m": res["min_length_m"]})
        files.append(p)

    def fmt(v):
        return "n/a" if v is None else (f"{v:.2%}" if isinstance(v, float) and v <= 1.0 else str(v))

    lines = [f"# Harvest correctness ({res['masks']} masks)", "", f"Produced by `{command}`.", "",
             f"{res['sequences']} sequences of {res['frames_per_sequence']} frames at {res['speed_mps']} m/s, "
             + (f"seeds {res['seeds']} (seed:sequences)" if "seeds" in res else f"seed {res['seed']}")
             + f", grade {res['grade']} (at least {res['min_length_m'] * 100:.0f} cm), a spear becomes a "
             f"target after {res['confirm_frames']} consistent frames.", "",
             "| figure | value |", "|---|---|"]
    for k in ("harvestable", "targets", "true_targets", "wrong_spear", "immature", "not_a_spear", "duplicates"):
        lines.append(f"| {k} | {res[k]} |")
    lines.append(f"| duplicates after a missed cut (of the duplicates: the earlier targets on that spear were all off "
                 f"its cut point) | {res.get('duplicates_after_missed_cut', 0)} |")
    lines.append(f"| false targets on a mother stalk (of any kind above) | {res.get('false_on_mother_stalks', 0)} |")
    ws = res.get("wrong_spear_split") or {}
    lines.append(f"| wrong_spear: at the wrong height (too high) / beside the spear (in depth, farther); median "
                 f"along / across (mm) | {ws.get('wrong_height', 0)} ({ws.get('too_high', 0)}) / {ws.get('beside', 0)} "
                 f"({ws.get('beside_in_depth', 0)}, {ws.get('beside_farther', 0)}); "
                 f"{ws.get('along_abs_p50_mm', '–')} / {ws.get('across_p50_mm', '–')} |")
    lines += [f"| false_cut_rate | {fmt(res['false_cut_rate'])}{_ci(res.get('false_cut_rate_ci95'))} |",
              f"| harvest_recall | {fmt(res['harvest_recall'])}{_ci(res.get('harvest_recall_ci95'))} |",
              f"| cut error p50 / p95 (mm), targets on a spear | {res['cut_error_mm']['p50']} / "
              f"{res['cut_error_mm']['p95']} |",
              f"| cut error p50 / p95 (mm), true targets | {res['cut_error_true_mm']['p50']} / "
              f"{res['cut_error_true_mm']['p95']} |",
              f"| cuts verified / not verified | {res['verified']} / {res['not_verified']} |",
              "| ... against what the cut did: verified and a spear cut / verified, none cut / not verified, a "
              "spear cut / not verified, none cut | " + " / ".join(str(res.get("verification_vs_truth", {}).get(k, "–"))
                                                          for k in ("verified_cut", "verified_nothing_cut",
                                                                    "not_verified_cut", "not_verified_nothing_cut"))
              + " |", "",
              f"![cut-point errors]({hist.name})", "", "## Why stems did not become targets (stem-frames)", "",
              "On a harvestable spear: what that reason cost the harvest; on another spear (too short, out of "
              "reach, seen too rarely), on the stub of a spear already cut, or on no spear (its box overlaps no "
              "true spear's): what it saved.", "",
              "| reason | stem-frames | on a harvestable spear | on another spear | on a cut stub | on no spear |",
              "|---|---|---|---|---|---|"]
    by = res.get("rejections_by_truth", {})
    lines += [f"| {k} | {v} | " + " | ".join(str(by.get(k, {}).get(w, "–")) for w in BY_TRUTH) + " |"
              for k, v in res["rejections"].items()] or ["| none | 0 | – | – | – | – |"]
    lines += ["", "## Where the harvestable spears without a true target were lost (spears)", ""]
    lines += [f"- {k}: {v}" for k, v in res.get("missed", {}).items()] or ["- none"]
    if detail.get("lost"):
        lines += ["", "| sequence | spear | lost at | frames seen as |", "|---|---|---|---|"]
        lines += [f"| {r['sequence']} | {r['spear_id']} | {r['why']} | "
                  f"{', '.join(f'{k} {n}' for k, n in sorted(r['seen_as'].items())) or '–'} |" for r in detail["lost"]]
    if res.get("per_seed"):
        lines += ["", "## Per seed", "", "| seed | sequences | harvestable | targets | true | wrong_spear | immature | "
                  "not_a_spear | duplicates | false_cut_rate | recall | cut p95 (mm) |", "|---" * 12 + "|"]
        lines += [f"| {s['seed']} | {s['sequences']} | {s['harvestable']} | {s['targets']} | {s['true_targets']} | "
                  f"{s['wrong_spear']} | {s['immature']} | {s['not_a_spear']} | {s['duplicates']} | "
                  f"{fmt(s['false_cut_rate'])} | {fmt(s['harvest_recall'])} | {s['cut_error_mm']['p95']} |"
                  for s in res["per_seed"]]
    lines += ["", "## Per sequence", "", "| sequence | spears | harvestable | targets | true | wrong_spear | "
              "immature | not_a_spear | duplicates | recall |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in res["per_sequence"]:
        lines.append(f"| {s['sequence']} | {s['spears']} | {s['harvestable']} | {s['targets']} | {s['true_targets']} | "
                     f"{s['wrong_spear']} | {s['immature']} | {s['not_a_spear']} | {s['duplicates']} | "
                     f"{fmt(s['harvest_recall'])} |")
    lines += _target_table(detail["targets"])
    lines += ["", "## False targets", ""]
    if detail["false_frames"]:
        lines += [f"![false target {i + 1}]({p.name})" for i, p in enumerate(files[2:])]
        lines += ["", "Red cross: the target; red box: its detection, with score and modelled length; "
                  "circles: true cut points (green ripe, yellow too short)."]
    else:
        lines.append("None.")
    out.write_text("\n".join(lines) + "\n")
    return files


def _target_table(targets: list[dict]) -> list[str]:
    """Every target sent, with what made it and how it scored: the table to read a false one from.
    spear: the truth id it was scored on (the lost-spear table uses the same ids); along / across: the
    error along that spear's axis (+ above its true cut point) and across it, (in depth) the part of
    that along the camera's line of sight (+ farther); base gap: how far
    the modelled base lies below the lowest seen point (0 when the base is seen); widening: the
    lowest section's radius over the body's (a joined neighbour widens it)."""
    def num(v, scale=1.0, digits=1):
        return "–" if v is None else f"{v * scale:.{digits}f}"

    lines = ["", "## Every target", "",
             "| sequence | frame | kind | spear | error (mm) | along / across (in depth) (mm) | score | length (cm) | "
             "true length (cm) | uncertainty (mm) | tip seen | base seen | base gap (mm) | widening | on a stalk | "
             "verified |",
             "|---" * 16 + "|"]
    for t in targets:
        lines.append(f"| {t['sequence']} | {t['frame']} | {t['kind']} | {t['spear_id'] or '–'} | "
                     f"{num(t['error_m'], 1e3)} | {num(t.get('along_m'), 1e3)} / {num(t.get('across_m'), 1e3)} "
                     f"({num(t.get('across_depth_m'), 1e3)}) | "
                     f"{t['score']} | "
                     f"{num(t['length_m'], 100)} | {num(t.get('true_length_m'), 100)} | "
                     f"{num(t.get('uncertainty_m'), 1e3)} | {t.get('tip_seen')} | {t.get('base_seen')} | "
                     f"{num(t.get('base_gap_m'), 1e3)} | {num(t.get('base_widening'), 1.0, 2)} | "
                     f"{'yes' if t.get('on_mother_stalk') else 'no'} | {t.get('verified')} |")
    return lines if targets else lines[:3] + ["None."]


def _ci(ci) -> str:
    return "" if not ci else f" (95 % {ci[0]:.1%}-{ci[1]:.1%})"


def text_summary(res: dict) -> str:
    ce = res["cut_error_mm"]
    text = (f"{res['sequences']} sequences, {res['frames']} frames ({res['masks']} masks, grade {res['grade']}): "
            f"{res['harvestable']} harvestable spears, {res['targets']} targets: {res['true_targets']} true, "
            f"{res['wrong_spear']} wrong_spear, {res['immature']} immature, {res['not_a_spear']} not_a_spear, "
            f"{res['duplicates']} duplicates ({res.get('duplicates_after_missed_cut', 0)} after a missed cut); "
            f"false_cut_rate {res['false_cut_rate']:.2%}{_ci(res.get('false_cut_rate_ci95'))}, harvest_recall "
            f"{'n/a' if res['harvest_recall'] is None else format(res['harvest_recall'], '.2%')}"
            f"{_ci(res.get('harvest_recall_ci95'))}, cut error p50 "
            f"{ce['p50']} / p95 {ce['p95']} mm; cuts verified {res['verified']}, not verified {res['not_verified']}")
    for p in res.get("per_seed", ()):
        text += (f"\n  seed {p['seed']} ({p['sequences']} sequences): {p['targets']} targets, "
                 f"{p['true_targets']} true, "
                 f"false_cut_rate {p['false_cut_rate']:.2%}, harvest_recall "
                 f"{'n/a' if p['harvest_recall'] is None else format(p['harvest_recall'], '.2%')}, "
                 f"cut p95 {p['cut_error_mm']['p95']} mm")
    return text
