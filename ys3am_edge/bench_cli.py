"""`ys3am-edge bench ...`: the benchmarks' command line (the benchmarks themselves are in bench.py).
Timings are measured and reported here, never asserted in tests."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ys3am_edge.config import RESOLUTIONS


def register(sub) -> None:
    """Add `bench sim|detect|segment|geometry|loop|bridge` to the top-level sub-parsers."""
    from ys3am_edge.cli import _float_in, _int_in

    bench = sub.add_parser("bench", help="benchmarks (timings; never asserted in tests)")
    bsub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    bsub.required = True
    bsim = bsub.add_parser("sim", help="simulator render time per frame on one core")
    bsim.add_argument("--frames", type=_int_in(1, 10000), default=30)
    bsim.add_argument("--resolution", choices=RESOLUTIONS, default="640x480")
    bsim.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=1000)
    bdet = bsub.add_parser("detect", help="detector time per frame (ORT, 2 threads)")
    bdet.add_argument("--model", type=Path, action="append", required=True, help="repeat to compare models")
    bdet.add_argument("--runs", type=_int_in(1, 10000), default=50)
    bdet.add_argument("--ops", action="store_true", help="also print the share of time per operator type")
    bdet.add_argument("--view-width", type=_int_in(32, 4096), help="the frame scaled to this width, on overlapping "
                      "tiles of the model's input (config models.detector_view_width_px); default: the model card's "
                      "view_width_px, as the runtime, else one pass (320: one pass)")
    bseg = bsub.add_parser("segment", help="segmenter time per spear, boxes batched (ORT, 2 threads)")
    bseg.add_argument("--model", type=Path, action="append", required=True)
    bseg.add_argument("--boxes", type=_int_in(1, 100), default=10)
    bgeo = bsub.add_parser("geometry", help="completion + section model time per spear, one core")
    bgeo.add_argument("--frames", type=_int_in(1, 1000), default=20)
    bgeo.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=2024)
    bgeo.add_argument("--out", type=Path, help="also write the speed table (Markdown) here")
    blp = bsub.add_parser("loop", help="harvest loop latency, capture -> targets sent, per stage (640x480, int8)")
    blp.add_argument("--frames", type=_int_in(1, 10000), default=60)
    blp.add_argument("--max-spears", type=_int_in(1, 200), default=10)
    blp.add_argument("--seed", type=_int_in(0, 2**31 - 1), default=3000)
    blp.add_argument("--live-seconds", type=_float_in(0.0, 3600.0), default=60.0,
                     help="also run the real loop against the 30 fps simulated camera this long (0: skip)")
    blp.add_argument("--detector", help="another detector model (default: config models.detector, int8)")
    blp.add_argument("--runs", type=_int_in(1, 10), default=1, help="repeat the whole benchmark (ranges reported)")
    blp.add_argument("--no-paper", action="store_true", help="leave out the run with the paper's geometry")
    blp.add_argument("--config", type=Path, help="TOML config whose [models] and [run] settings (ORT threads, "
                     "pipeline) are measured; default: the embedded default")
    blp.add_argument("--out", type=Path, help="write the report (Markdown) here, e.g. docs/loop-speed.md")
    blp.add_argument("--json", action="store_true")
    bbr = bsub.add_parser("bridge", help="target -> acknowledgement round trip and bus load (virtual CAN bus)")
    bbr.add_argument("--targets", type=_int_in(10, 100000), default=2000)
    bbr.add_argument("--load-seconds", type=_float_in(1.0, 600.0), default=5.0)
    bbr.add_argument("--json", action="store_true")
    bsim.add_argument("--repeats", type=_int_in(1, 20), default=3, help="renders per frame; the fastest is kept")
    bsim.add_argument("--json", action="store_true", help="print the result as JSON")
    bench.set_defaults(bench_run=run)  # cli.main dispatches to `bench_run`


def run(args) -> int:
    from ys3am_edge.bench import bench_geometry, bench_sim

    if args.bench_command == "detect":
        from ys3am_edge.bench import bench_detect

        for m in args.model:
            r = bench_detect(m, args.runs, view_width=args.view_width)
            tiles = f", {r['tiles']} tiles" if r["tiles"] > 1 else ""
            print(f"{m}: median {r['median_ms']:.2f} ms, p95 {r['p95_ms']:.2f} ms per frame "
                  f"(input {r['input']}{tiles}, 2 threads)")
            if args.ops:
                from ys3am_edge.bench import op_time_shares

                shares = op_time_shares(m)
                print("  time by operator (%): " + ", ".join(f"{k} {v}" for k, v in list(shares.items())[:10]))
        return 0
    if args.bench_command == "segment":
        from ys3am_edge.bench import bench_segment

        for m in args.model:
            r = bench_segment(m, args.boxes)
            print(f"{m}: median {r['median_ms_per_spear']:.3f} ms per spear, p95 {r['p95_ms_per_spear']:.3f} ms "
                  f"({args.boxes} boxes per call, 2 threads)")
        return 0
    if args.bench_command == "loop":
        from ys3am_edge.bench import bench_loop
        from ys3am_edge.config import load_config

        base = load_config(args.config)
        runs = []
        for k in range(args.runs):
            if args.runs > 1:
                print(f"run {k + 1} of {args.runs}", file=sys.stderr)
            runs.append(bench_loop(args.frames, args.max_spears, args.seed, args.live_seconds, args.detector,
                                   paper=not args.no_paper, base=base))
        if args.out:
            from ys3am_edge.bench import loop_report

            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(loop_report(runs, "ys3am-edge bench loop " + " ".join(sys.argv[3:])))
        if args.json:
            print(json.dumps(runs if args.runs > 1 else runs[0]))
            return 0
        from ys3am_edge.bench import LOOP_MODES

        for r in runs:
            for key, title in LOOP_MODES:
                if key not in r:
                    continue
                s = r[key]
                lat, snd = s["latency_ms"], s["capture_to_send_ms"]
                skipped = (f", {s['frames_skipped']} skipped ({s['skipped_fraction']:.1%})"
                           if "skipped_fraction" in s else "")
                print(f"{title}: {s['frames']} frames at {s['fps']} fps{skipped}")
                print(f"  capture -> handed over p50 {lat['p50']} / p95 {lat['p95']} / p99 {lat['p99']} ms "
                      f"(goal p95 <= 33); capture -> send p50 {snd['p50']} / p95 {snd['p95']} ms")
                print("  stages p50/p95 ms: " + ", ".join(f"{k} {v['p50']}/{v['p95']}"
                                                        for k, v in s["stage_ms"].items()))
            if "paper_geometry_ratio" in r:
                pr = r["paper_geometry_ratio"]
                print(f"paper's geometry / ours: p50 {pr['p50']}x, p95 {pr['p95']}x")
            d = r["detections_per_frame"]
            print(f"detector {r['detector']}; detections per frame: mean {d['mean']:.1f}, max {d['max']} (cap "
                  f"{r['max_spears']}); spears in view (truth) mean {r['spears_in_view_mean']:.1f}")
        return 0
    if args.bench_command == "bridge":
        from firmware_bridge.tools import bench_bridge

        r = bench_bridge(args.targets, args.load_seconds)
        if args.json:
            print(json.dumps(r))
            return 0
        print(f"target -> acknowledgement on the virtual CAN bus, {r['acked']}/{r['targets']} acked: "
              f"p50 {r['rtt_ms_p50']:.3f} ms, p99 {r['rtt_ms_p99']:.3f} ms, max {r['rtt_ms_max']:.2f} ms "
              f"(goal p99 <= 5 ms)")
        print(f"bus load at {r['bitrate'] // 1000} kbit/s with {r['load_targets_per_s']:.1f} targets/s + heartbeats: "
              f"{r['load_frames_per_s']:.0f} frames/s, {r['load_bits_per_s'] / 1000:.1f} kbit/s = "
              f"{r['bus_load_pct']:.2f} % (worst-case bit stuffing; goal < 10 %)")
        return 0
    if args.bench_command == "geometry":
        r = bench_geometry(args.frames, args.seed)
        print(f"geometry, one core, {r['spears']} spears in {args.frames} frames "
              f"(fastest of {r['repeats']} runs each):")
        print(f"  per spear in its frame (model_frame, soil given, / spears): median {r['median_ms']:.2f} ms, "
              f"p95 {r['p95_ms']:.2f} ms (goal <= 0.5 ms median)")
        print(f"  per spear alone (model_stem_pixels): median {r['alone_median_ms']:.2f} ms, p95 "
              f"{r['alone_p95_ms']:.2f} ms; of which completion {r['completion_median_ms']:.2f} ms")
        print(f"  soil plane: {r['soil_plane_median_ms']:.2f} ms per frame, p95 {r['soil_plane_p95_ms']:.2f} ms "
              f"(goal <= 2 ms); reused (SoilTracker check only): {r['soil_reuse_median_ms']:.2f} ms, p95 "
              f"{r['soil_reuse_p95_ms']:.2f} ms ({r['soil_reused_frames']}/{args.frames} frames kept the plane)")
        if args.out:
            def mark(value, goal):
                return "met" if value <= goal else f"NOT met (gap +{value - goal:.2f} ms)"
            table = (f"# Geometry speed\n\nProduced by `ys3am-edge bench geometry --frames {args.frames} --seed "
                     f"{args.seed} --out {args.out}` (true masks, simulated D435i depth, one core, every "
                     f"measurement run {r['repeats']} times and the fastest kept; {r['spears']} spears).\n\n"
                     "| step | median ms | p95 ms | goal |\n|---|---|---|---|\n"
                     f"| per spear in its frame (model_frame with the soil given, / the frame's spears) | "
                     f"{r['median_ms']:.2f} | {r['p95_ms']:.2f} | <= 0.5 ms median: {mark(r['median_ms'], 0.5)} |\n"
                     f"| per spear alone (model_stem_pixels; over spears) | {r['alone_median_ms']:.2f} | "
                     f"{r['alone_p95_ms']:.2f} | |\n"
                     f"| of which depth completion, per spear | {r['completion_median_ms']:.2f} | "
                     f"{r['completion_p95_ms']:.2f} | |\n"
                     f"| soil plane (points, near-spear selection, RANSAC + refit), per frame | "
                     f"{r['soil_plane_median_ms']:.2f} | {r['soil_plane_p95_ms']:.2f} | <= 2 ms: "
                     f"{mark(r['soil_plane_median_ms'], 2.0)} |\n"
                     f"| soil plane reused (SoilTracker check only), per frame | {r['soil_reuse_median_ms']:.2f} | "
                     f"{r['soil_reuse_p95_ms']:.2f} | |\n\n"
                     "In the running loop (several threads, both models on the same two cores) the geometry "
                     "stage per frame is measured by `ys3am-edge bench loop`.\n")
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(table)
        return 0
    result = bench_sim(args.frames, args.resolution, args.seed, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"sim render {args.resolution}, one core, {args.frames} frames (seed {args.seed}), "
              f"fastest of {args.repeats} renders each:")
        print(f"  per frame: median {result['median_ms']:.1f} ms, p95 {result['p95_ms']:.1f} ms, "
              f"max {result['max_ms']:.1f} ms  (goal <= 150 ms)")
        print("  median of each run: " + ", ".join(f"{m:.1f}" for m in result["run_medians_ms"]) + " ms")
        print("  stages (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in result["stage_median_ms"].items()))
    return 0
