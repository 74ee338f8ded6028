"""Why a target of `ys3am-edge eval harvest` is false: its mask or the geometry.

Usage: .venv/bin/python scripts/false_target_causes.py ROWS.jsonl [--dump DIR] -- EVAL-HARVEST-ARGS
e.g.   .venv/bin/python scripts/false_target_causes.py /tmp/rows.jsonl -- eval harvest \
           --seeds 41000:20,42000:20 --json > /tmp/figures.json

Runs `ys3am-edge eval harvest` unchanged (the same figures) and, for every target chosen in the frame
it is scored in, writes one JSON line: its kind, error and split, how its mask is made up against the
frame's truth (pixels on the spear it is nearest to, on other spears, on the background, on mother
stalks; depth more than 1 cm off the noise-free depth), and its stem modelled again three ways on the
same frame, soil plane and local soil:
  A_true_mask     the truth's pixels of that spear, the sensor depth (the geometry with a perfect mask),
  C_mask_and_true the detected mask cut to that spear's pixels (the bleed removed, the misses kept),
  B_clean_depth   the detected mask on noise-free depth (the depth noise removed).
A false target that turns true under A but not under B is the mask's fault, not the depth's.
At the end it prints the summary per kind. `--dump DIR`: an .npz per false target (colour, depth,
noise-free depth, the perception's and the truth's labels) to look at. docs/harvest.md, eighteenth
session, has what it found on the tuning set. The eval's own code is not changed: the script wraps
`render_sequence_frame`, the loop's `model_frame` and `score_target` to see what they saw.
"""

from __future__ import annotations

import collections
import json
import sys

import numpy as np

import ys3am_edge.eval.harvest as harvest
import ys3am_edge.runtime.loop as loop
import ys3am_edge.sim.sequence as sequence
from ys3am_edge.geometry.stem import model_stems_pixels

VARIANTS = ("A_true_mask", "C_mask_and_true", "B_clean_depth")


class Recorder:
    def __init__(self, out, dump: str | None):
        self.out, self.dump, self.seen = out, dump, {}
        self.rows: list[dict] = []

    def install(self) -> None:
        render, init, score = sequence.render_sequence_frame, loop.HarvestLoop.__init__, harvest.score_target

        def rendered(*a, **k):
            self.seen["frame"] = f = render(*a, **k)
            return f

        def started(hl, *a, **k):
            init(hl, *a, **k)
            model_frame = hl.model_frame

            def modelled(labels, depth_m, intr, params, soil=None):
                g = model_frame(labels, depth_m, intr, params, soil=soil)
                self.seen.update(labels=labels, depth=depth_m, intr=intr, params=params, geo=g)
                return g
            hl.model_frame = modelled

        def scored(p, spears, min_length_m, *a, **k):
            v = score(p, spears, min_length_m, *a, **k)
            self.diagnose(np.asarray(p, float), spears, min_length_m, v, k.get("camera"), score)
            return v
        sequence.render_sequence_frame, loop.HarvestLoop.__init__, harvest.score_target = rendered, started, scored

    def remodel(self, label, us, vs, depth, rot, spears, min_length_m, camera, score) -> dict:
        g = self.seen["geo"]
        m = model_stems_pixels([(label, us.astype(np.int32), vs.astype(np.int32))], depth, self.seen["intr"],
                               g.soil_plane, self.seen["params"], g.soil_points)[0]
        if not m.ok:
            return {"status": m.status}
        v = score(rot @ np.asarray(m.cut_point_m), spears, min_length_m, camera=camera)
        return {"status": "ok", "kind": v.kind, "spear": v.spear_id, "base_seen": bool(m.base_seen),
                "err_mm": None if v.error_m is None else round(v.error_m * 1e3, 2),
                "length_mm": round(m.length_m * 1e3, 1)}

    def diagnose(self, p, spears, min_length_m, v, camera, score) -> None:
        f, g = self.seen["frame"], self.seen["geo"]
        rot = np.asarray(f.truth["robot_from_camera"]["rotation"], float)
        stem = next((s for s in g.stems if s.ok and np.linalg.norm(rot @ np.asarray(s.cut_point_m) - p) < 1e-6), None)
        if stem is None:  # a target chosen in an earlier frame
            return
        labels, truth_labels = np.asarray(self.seen["labels"]), np.asarray(f.labels)
        mask = labels == stem.stem_id
        vs, us = np.nonzero(mask)
        sid = v.spear_id
        on = truth_labels[mask]
        neg = np.asarray(f.negatives)[mask] if f.negatives is not None else np.zeros(len(us))
        clean = np.where(np.isfinite(f.depth_true), f.depth_true, 0).astype(np.float32)
        d, dt = self.seen["depth"][mask], clean[mask]
        both = (d > 0) & (dt > 0)
        true_len = next((s.length_m for s in spears if s.spear_id == sid), None)
        row = {"seed": f.truth.get("seed"), "sequence": f.truth["sequence"]["index"],
               "frame": f.truth["sequence"]["frame"], "kind": v.kind, "spear": sid,
               "err_mm": None if v.error_m is None else round(v.error_m * 1e3, 2),
               "along_mm": None if v.along_m is None else round(v.along_m * 1e3, 2),
               "depth_mm": None if v.across_depth_m is None else round(v.across_depth_m * 1e3, 2),
               "base_seen": bool(stem.base_seen), "length_mm": round(stem.length_m * 1e3, 1),
               "true_length_mm": None if true_len is None else round(float(true_len) * 1e3, 1),
               "px": int(len(us)), "truth_px": int(np.count_nonzero(truth_labels == sid)) if sid else 0,
               "on_spear": int(np.count_nonzero(on == sid)) if sid else 0,
               "on_other": int(np.count_nonzero((on > 0) & (on != (sid or -1)))),
               "on_background": int(np.count_nonzero(on == 0)), "on_stalks": int(np.count_nonzero(neg > 0)),
               "depth_nearer_1cm": int(np.count_nonzero(both & (d < dt - 0.01))),
               "depth_farther_1cm": int(np.count_nonzero(both & (d > dt + 0.01)))}
        args = (rot, spears, min_length_m, camera, score)
        if sid is not None:
            tv, tu = np.nonzero(truth_labels == sid)
            row["A_true_mask"] = self.remodel(stem.stem_id, tu, tv, self.seen["depth"], *args)
            cv, cu = np.nonzero(mask & (truth_labels == sid))
            row["C_mask_and_true"] = self.remodel(stem.stem_id, cu, cv, self.seen["depth"], *args)
        row["B_clean_depth"] = self.remodel(stem.stem_id, us, vs, clean, *args)
        self.rows.append(row)
        self.out.write(json.dumps(row) + "\n")
        self.out.flush()
        if self.dump and v.kind != "true":
            np.savez_compressed(f"{self.dump}/{row['seed']}-{row['sequence']}-{row['frame']}-{v.kind}.npz",
                                color=f.color, depth=self.seen["depth"], depth_true=clean, labels=labels,
                                truth_labels=truth_labels, negatives=np.asarray(f.negatives),
                                stem_id=stem.stem_id, spear=-1 if sid is None else sid, row=json.dumps(row))


def summary(rows: list[dict]) -> str:
    lines = [f"targets diagnosed: {len(rows)} {dict(collections.Counter(r['kind'] for r in rows))}"]
    for kind in harvest.KINDS:
        sel = [r for r in rows if r["kind"] == kind]
        if not sel:
            continue
        lines.append(f"{kind} ({len(sel)}):")
        for key in ("on_other", "on_background", "on_stalks"):
            share = np.array([r[key] / max(r["px"], 1) for r in sel])
            lines.append(f"  mask share {key:14s} p50 {np.median(share):.3f}  p90 {np.percentile(share, 90):.3f}")
        for var in VARIANTS:
            got = [r[var] for r in sel if var in r]
            if got:
                kinds = dict(collections.Counter(x.get("kind", x["status"]) for x in got))
                err = [x["err_mm"] for x in got if x.get("err_mm") is not None]
                tail = f", error p50 {np.median(err):.2f} p95 {np.percentile(err, 95):.2f} mm" if err else ""
                lines.append(f"  {var:16s} {kinds}{tail}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if "--" not in argv or argv.index("--") < 1:
        print(__doc__, file=sys.stderr)
        return 2
    mine, rest = argv[:argv.index("--")], argv[argv.index("--") + 1:]
    dump = mine[mine.index("--dump") + 1] if "--dump" in mine else None
    from ys3am_edge.cli import main as cli_main

    with open(mine[0], "w") as out:
        rec = Recorder(out, dump)
        rec.install()
        rc = cli_main(rest)
    print(summary(rec.rows), file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
