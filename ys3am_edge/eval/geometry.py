"""Geometry accuracy on the simulator with true masks: our section model and the paper's as written.

A fixed benchmark (seed, frame count, sunny and cloudy alternating) is rendered in memory; every
spear that is at least `min_visible` visible (the paper labels none more than 2/3 occluded) and
not cut by the image border is graded against the simulator's exact truth.
"""

from __future__ import annotations

import numpy as np

from ys3am_edge.geometry.frame import model_frame
from ys3am_edge.geometry.paper import model_stem_paper
from ys3am_edge.geometry.radius import METHODS as ARC_METHODS
from ys3am_edge.geometry.radius import arc_radii
from ys3am_edge.geometry.stem import GeometryParams, model_stem
from ys3am_edge.progress import Progress
from ys3am_edge.sim.render import RenderSettings, render_frame

VARIANTS = ("N=4", "N=6", "N=8", "N=10", "adaptive")


def _true_radius_at(points: np.ndarray, axis: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """True radius at the axis vertex nearest each point."""
    d = np.linalg.norm(points[:, None, :] - axis[None], axis=2)
    return radius[np.argmin(d, axis=1)]


def _grade(stem, truth) -> dict | None:
    if not stem.ok:
        return None
    axis = np.array(truth["axis_m"])
    rad = np.array(truth["radius_m"])
    cen = np.array([s.center_m for s in stem.sections])
    r_est = np.array([s.radius_m for s in stem.sections])
    r_true = _true_radius_at(cen, axis, rad)
    return {"length": stem.length_m - truth["length_m"],
            "bottom_z": stem.bottom_m[2] - truth["base_m"][2],
            "top_z": stem.top_m[2] - truth["tip_m"][2],
            "width": float(np.mean(np.abs(r_est - r_true) / r_true)),
            "cut": float(np.linalg.norm(np.array(stem.cut_point_m) - np.array(truth["cut_point_m"]))),
            "max_rmse": stem.max_rmse_m, "n": stem.n_sections, "base_seen_true": truth["base_visible"]}


def _summary(rows: list[dict]) -> dict:
    if not rows:
        return {"graded": 0}
    a = {k: np.array([r[k] for r in rows], float) for k in rows[0]}
    return {"graded": len(rows),
            "length_rmse_mm": float(np.sqrt(np.mean(a["length"] ** 2)) * 1e3),
            "bottom_depth_rmse_mm": float(np.sqrt(np.mean(a["bottom_z"] ** 2)) * 1e3),
            "top_depth_rmse_mm": float(np.sqrt(np.mean(a["top_z"] ** 2)) * 1e3),
            "width_error_mean_pct": float(np.mean(a["width"]) * 100),
            "cut_error_p95_mm": float(np.percentile(a["cut"], 95) * 1e3),
            "cut_error_median_mm": float(np.median(a["cut"]) * 1e3),
            "max_rmse_mean_mm": float(np.nanmean(a["max_rmse"]) * 1e3),
            "sections_mean": float(np.mean(a["n"]))}


def run_benchmark(frames: int = 60, seed: int = 2024, min_visible: float = 0.5, min_pixels: int = 150,
                  params: GeometryParams = GeometryParams()) -> dict:
    results = {m: {v: [] for v in VARIANTS} for m in ("ours", "paper")}
    weathers = {"sunny": 0, "cloudy": 0}
    rejected: dict[str, dict[str, int]] = {"ours": {}, "paper": {}}
    per_stem: list[float] = []
    radius_rows: list[dict] = []  # per section: true radius and each estimator's
    tip_hidden = border_cut = 0
    progress = Progress(frames, "geometry benchmark", "frames")
    for i in range(frames):
        weather = ("sunny", "cloudy")[i % 2]
        f = render_frame(seed, i, RenderSettings(weather=weather, cut_height_m=params.cut_height_m))
        depth = f.depth.astype(np.float32) * np.float32(f.intrinsics.depth_scale)
        depth_clean = np.where(np.isfinite(f.depth_true), f.depth_true, 0.0).astype(np.float32)
        geo = model_frame(f.labels, depth, f.intrinsics, params)
        if geo.stems:
            per_stem.append(geo.timing_ms["per_stem"])
        plane, pts = geo.soil_plane, geo.soil_points
        ours = {s.stem_id: s for s in geo.stems}
        for sp in f.truth["spears"]:
            if sp["visible_fraction"] < min_visible or sp["visible_pixels"] < min_pixels:
                continue
            if not sp["tip_visible"]:  # its length cannot be measured from this view
                tip_hidden += 1
                continue
            k = sp["id"]
            mask = f.labels == k
            if mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any():
                border_cut += 1  # its outline runs out of the image: not the view the tables grade
                continue
            weathers[weather] += 1
            if ours[k].ok:
                est = arc_radii(ours[k], mask, depth, f.intrinsics)
                est_clean = arc_radii(ours[k], mask, depth_clean, f.intrinsics)
                cen = np.array([x.center_m for x in ours[k].sections])
                r_true = _true_radius_at(cen, np.array(sp["axis_m"]), np.array(sp["radius_m"]))
                for i, sec in enumerate(ours[k].sections):
                    row = {"true": r_true[i], "mask_width": sec.radius_m, **{m: est[m][i] for m in ARC_METHODS},
                           **{f"{m}_noise_free": est_clean[m][i] for m in ARC_METHODS}}
                    if all(np.isfinite(v) for v in row.values()):
                        radius_rows.append(row)
            for variant in VARIANTS:
                n = None if variant == "adaptive" else int(variant[2:])
                st_o = ours[k] if n is None else model_stem(k, mask, depth, f.intrinsics, plane, params, pts, n)
                st_p = model_stem_paper(k, mask, depth, f.intrinsics, params, n)
                for method, st in (("ours", st_o), ("paper", st_p)):
                    g = _grade(st, sp)
                    if g is None:
                        if variant == "adaptive":
                            rejected[method][st.status] = rejected[method].get(st.status, 0) + 1
                        continue
                    results[method][variant].append(g)
        progress.update()
    return {"frames": frames, "seed": seed, "spears_graded": weathers, "min_visible": min_visible,
            "tip_hidden_skipped": tip_hidden, "border_cut_skipped": border_cut,
            "rejected": rejected,
            "summary": {m: {v: _summary(results[m][v]) for v in VARIANTS} for m in results},
            "base_hidden": {m: _summary([r for r in results[m]["adaptive"] if not r["base_seen_true"]])
                            for m in results},
            "model_ms_per_spear_median": float(np.median(per_stem)) if per_stem else float("nan"),
            "radius_methods": _radius_summary(radius_rows)}


def _radius_summary(rows: list[dict]) -> dict:
    """Mean absolute and signed relative error of each radius estimator on the same sections."""
    if not rows:
        return {}
    t = np.array([r["true"] for r in rows])
    out = {"sections": len(rows)}
    for m in ("mask_width", *ARC_METHODS, *(f"{m}_noise_free" for m in ARC_METHODS)):
        e = (np.array([r[m] for r in rows]) - t) / t
        out[m] = {"mean_abs_pct": float(np.mean(np.abs(e)) * 100), "median_abs_pct": float(np.median(np.abs(e)) * 100),
                  "bias_pct": float(np.median(e) * 100), "p90_abs_pct": float(np.percentile(np.abs(e), 90) * 100)}
    return out


GOALS = {"length_rmse_mm": 5.0, "bottom_depth_rmse_mm": 5.0, "top_depth_rmse_mm": 10.0,
         "width_error_mean_pct": 5.0, "cut_error_p95_mm": 5.0}


def report_markdown(res: dict) -> str:
    s = res["summary"]
    lines = [f"Benchmark: {res['frames']} frames (seed {res['seed']}), sunny and cloudy alternating; graded spears "
             f"(visible fraction >= {res['min_visible']}, tip in view): {res['spears_graded']}; "
             f"{res['tip_hidden_skipped']} more had their tip hidden (length not measurable) and were skipped. "
             "Rejected spears (reason codes below) are not in the error figures.", ""]
    lines += ["| metric | goal | ours (adaptive) | paper as written (adaptive) |", "|---|---|---|---|"]
    for key, goal in GOALS.items():
        o, p = s["ours"]["adaptive"].get(key, float("nan")), s["paper"]["adaptive"].get(key, float("nan"))
        mark = "met" if o <= goal else f"NOT met (gap {o - goal:+.2f})"
        lines.append(f"| {key} | <= {goal:g} | {o:.2f} ({mark}) | {p:.2f} |")
    lines.append(f"| graded / rejected | | {s['ours']['adaptive']['graded']} / {sum(res['rejected']['ours'].values())} "
                 f"| {s['paper']['adaptive']['graded']} / {sum(res['rejected']['paper'].values())} |")
    lines += ["", f"Rejections: ours {res['rejected']['ours']}, paper {res['rejected']['paper']}.", ""]
    bh = res["base_hidden"]
    nan = float("nan")
    if bh["ours"].get("graded"):
        lines += [f"Spears whose base is hidden ({bh['ours']['graded']}): bottom-depth RMSE ours "
                  f"{bh['ours']['bottom_depth_rmse_mm']:.2f} mm vs paper "
                  f"{bh['paper'].get('bottom_depth_rmse_mm', nan):.2f} mm; "
                  f"cut p95 ours {bh['ours']['cut_error_p95_mm']:.2f} mm vs paper "
                  f"{bh['paper'].get('cut_error_p95_mm', nan):.2f} mm.", ""]
    lines += ["Tables 9-11 analogues (section count N): MAX(RMSE_i) mean, length RMSE, mean width error.", "",
              "| N | ours MAX(RMSE_i) mm | paper MAX(RMSE_i) mm | ours length RMSE mm | paper length RMSE mm "
              "| ours width err % | paper width err % |", "|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        o, p = s["ours"][v], s["paper"][v]
        cells = [f"{x.get(k, nan):.2f}" for k in ("max_rmse_mean_mm", "length_rmse_mm", "width_error_mean_pct")
                 for x in (o, p)]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    rm = res.get("radius_methods") or {}
    if rm:
        lines += ["", f"Section radius estimators on the same {rm['sections']} sections of our adaptive models "
                  "(raw depth points of each section, seen across its axis; error relative to the true radius). "
                  "The model uses the mask width with depth:", "",
                  "| estimator | mean abs error % | median abs error % | median signed error % | p90 abs error % |",
                  "|---|---|---|---|---|"]
        names = {"mask_width": "mask width with depth (used)", "three_point": "three-point circle (paper eq. 10-13)",
                 "taubin": "least-squares circle (Taubin)", "geometric": "geometric least-squares circle"}
        names.update({f"{m}_noise_free": f"{names[m]}, on noise-free depth" for m in ARC_METHODS})
        for m, label in names.items():
            r = rm[m]
            lines.append(f"| {label} | {r['mean_abs_pct']:.1f} | {r['median_abs_pct']:.1f} | {r['bias_pct']:+.1f} "
                         f"| {r['p90_abs_pct']:.1f} |")
        lines += ["", "On noise-free depth the arc fits get near the radius on most sections (sections cut by an "
                  "occluder or the mask's end give the outliers in the mean); on the D435i's depth (noise ~1 mm "
                  "at 0.5 m against an arc sagitta of a few mm over a 5-8 mm radius) they fail by orders of "
                  "magnitude. The section radius therefore comes from the mask width with depth."]
    lines += ["", f"Completion + model, median per spear: {res['model_ms_per_spear_median']:.2f} ms "
              "(inside the benchmark; see `ys3am-edge bench geometry` for the isolated figure)."]
    return "\n".join(lines) + "\n"
