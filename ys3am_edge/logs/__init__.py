"""`ys3am-edge logs ...`: looking at field logs (summary, plots, export of frames for `process`, eval of
many logs with other models).

The package registers its own sub-commands (`register`) so that cli.py only wires packages.
Every problem with a log is one line and exit 2 (UserError), never a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ys3am_edge.errors import UserError


def register(sub) -> None:
    """Add `logs summary|plot|export` to the top-level sub-parsers."""
    logs = sub.add_parser("logs", help="look at a field log (MCAP): summary, plots, export frames for `process`")
    lsub = logs.add_subparsers(dest="logs_command", metavar="ACTION")
    s = lsub.add_parser("summary", help="frames, fps, latency percentiles, targets by outcome, errors, link events")
    s.add_argument("log", type=Path, help="a run folder (fieldlog/<UTC time>/) or one .mcap file")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    p = lsub.add_parser("plot", help="PNGs: fps and latency over time, stage times, targets over time, map of "
                                     "cut points")
    p.add_argument("log", type=Path, help="a run folder or one .mcap file")
    p.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    e = lsub.add_parser("export", help="frames as color/depth/intrinsics files that `ys3am-edge process` reads, "
                                       "plus a colorised depth PNG")
    e.add_argument("log", type=Path, help="a run folder or one .mcap file")
    e.add_argument("--frames", required=True, help="a:b (frame sequence numbers, b excluded), a:, :b or n")
    e.add_argument("--out", type=Path, required=True, help="folder for the files")
    e.add_argument("--json", action="store_true", help="print what was written as JSON")
    v = lsub.add_parser("eval", help="replay many logs with the given models and add up detections, stems and "
                                     "targets (local process pool, or a Ray cluster)")
    v.add_argument("logs", nargs="+", help="run folders, .mcap files, folders holding them, or globs")
    v.add_argument("--detector", help="detector model (default: each log's own)")
    v.add_argument("--segmenter", help="segmenter model (default: each log's own)")
    v.add_argument("--workers", type=int, default=0, help="local processes (0: one per core)")
    v.add_argument("--ray", metavar="ADDRESS", help="run the replays on the Ray cluster at ADDRESS ('auto': the "
                   "one this machine belongs to; 'local': start one here); needs the fleet extra")
    v.add_argument("--json", action="store_true", help="print the aggregate as JSON")
    logs.set_defaults(logs_parser=logs, logs_run=run)  # cli.main dispatches to `logs_run`


def run(args) -> int:
    if not getattr(args, "logs_command", None):
        args.logs_parser.print_help(sys.stderr)
        return 2
    try:
        return _run(args)
    except UserError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as err:  # a log of a shape we do not know
        where = getattr(args, "log", None) or " ".join(getattr(args, "logs", []))
        raise UserError(f"{where}: not a field log this version can read ({type(err).__name__}: {err})") from None


def _run(args) -> int:
    if args.logs_command == "summary":
        from ys3am_edge.logs.summary import summarize, text

        s = summarize(args.log)
        sys.stdout.write(json.dumps(s, indent=2) + "\n" if args.json else text(s))
        return 0
    if args.logs_command == "plot":
        from ys3am_edge.logs.plot import plot

        for path in plot(args.log, args.out):
            print(path)
        return 0
    if args.logs_command == "eval":
        from ys3am_edge.runtime.fleet import evaluate, find_logs

        logs = find_logs(args.logs)
        done = []

        def progress(r):
            done.append(r)
            if not args.json:
                sys.stderr.write(f"logs eval: {len(done)}/{len(logs)} {r['log']}"
                                 f"{': ' + r['error'] if 'error' in r else ''}\n")

        agg = evaluate(logs, args.detector, args.segmenter, args.workers,
                       None if args.ray in (None, "local") else args.ray, args.ray == "local", progress)
        if args.json:
            print(json.dumps(agg, indent=2))
        else:
            t = agg["total"]
            print(f"{agg['logs']} logs ({agg['logs_failed']} failed), {t['frames']} frames replayed; detections "
                  f"logged {t['detections_logged']} -> {t['detections_replayed']}; stems ok {t['stems_ok_logged']} -> "
                  f"{t['stems_ok_replayed']}; targets logged {t['targets_logged']}, chosen again "
                  f"{t['targets_matched']}, new {t['targets_replayed'] - t['targets_matched']}")
        return 0
    from ys3am_edge.logs.export import export, parse_frames

    done = export(args.log, parse_frames(args.frames), args.out)
    if args.json:
        print(json.dumps(done, indent=2))
    else:
        for d in done:
            print(f"frame {d['sequence']}: {d['process']}")
    return 0
