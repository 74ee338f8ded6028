"""`ys3am-edge logs summary LOG`: what a run did, from its log alone (the run's own summary may be
missing: a run killed or out of power never wrote one)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from ys3am_edge.fieldlog.reader import LogReader

LINK_KINDS = ("link_up", "link_down", "bus_off", "bus_error", "estop", "resume", "late_reply", "worker_error")
FIELDLOG_KINDS = ("fieldlog_paused", "fieldlog_resumed", "fieldlog_images_paused", "fieldlog_images_resumed",
                  "retention")


def _pct(values, qs=(50, 95, 99)) -> dict:
    if not values:
        return {f"p{q}": None for q in qs}
    a = np.asarray(values, float)
    return {f"p{q}": round(float(np.percentile(a, q)), 3) for q in qs}


def collect(path) -> dict:
    """One pass over the log's JSON topics -> the records the commands need, grouped."""
    reader = LogReader(path)
    counts: Counter = Counter()
    frames, targets, events, summaries = [], [], [], []
    for m in reader.messages():
        counts[m.topic] += 1
        if m.encoding != "json" or m.topic not in ("/frame", "/target", "/event", "/summary"):
            continue
        try:
            rec = m.json()
        except ValueError:
            continue
        rec["_wall"] = m.log_ns / 1e9
        {"/frame": frames, "/target": targets, "/event": events, "/summary": summaries}[m.topic].append(rec)
    return {"reader": reader, "counts": counts, "frames": frames, "targets": targets, "events": events,
            "summary": summaries[-1] if summaries else None}


def final_targets(targets: list[dict]) -> dict[int, dict]:
    """target_id -> its last record (a late reply logs the target again with its real outcome),
    with `first_t` (when it was first logged) added."""
    out: dict[int, dict] = {}
    for t in targets:
        tid = t.get("target_id")
        first = out[tid]["first_t"] if tid in out else t.get("t")
        out[tid] = {**t, "first_t": first}
    return out


def summarize(path) -> dict:
    c = collect(path)
    frames, events = c["frames"], c["events"]
    reader = c["reader"]
    caps = [f["capture_t"] for f in frames if isinstance(f.get("capture_t"), (int, float))]
    duration = (max(caps) - min(caps)) if len(caps) > 1 else 0.0
    stages: dict[str, list] = {}
    for f in frames:
        for k, v in (f.get("stage_ms") or {}).items():
            stages.setdefault(k, []).append(v)
    final = final_targets(c["targets"])
    outcomes = Counter(str(t.get("status")) for t in final.values())
    errors: Counter = Counter()
    for e in events:
        if e.get("kind") == "error":
            errors[str(e.get("reason") or "error")] += 1
    run_summary = c["summary"]
    if run_summary:  # what only the run knew (e.g. a paused field log, recording gaps)
        for k, v in (run_summary.get("errors") or {}).items():
            errors[k] = max(errors[k], int(v))
    size = sum(r.size for r in reader.reports)
    images = sum(1 for f in frames if "color" in (f.get("images") or []))
    return {
        "log": str(reader.path),
        "files": [{"name": r.path.name, "bytes": r.size, "complete": r.finished, "messages": r.messages,
                   "problem": None if r.finished else (r.problem or "not closed by the writer")}
                  for r in reader.reports],
        "bytes": size,
        "duration_s": round(duration, 3),
        "mb_per_min": round(size / 1e6 / duration * 60.0, 2) if duration > 0 else None,
        "frames": len(frames),
        "frames_with_images": images,
        "frames_skipped": int(frames[-1].get("frames_skipped", 0)) if frames else 0,
        "fps": round((len(frames) - 1) / duration, 3) if duration > 0 else None,
        "latency_ms": _pct([f["latency_ms"] for f in frames if "latency_ms" in f]),
        "stage_ms": {k: _pct(v, (50, 95)) for k, v in stages.items()},
        "targets": {"total": len(final), "by_outcome": dict(sorted(outcomes.items())),
                    "late_replies": sum(1 for t in c["targets"] if t.get("late"))},
        "errors": dict(sorted(errors.items())),
        "link_events": dict(sorted(Counter(e["kind"] for e in events if e.get("kind") in LINK_KINDS).items())),
        "link_timeline": [{"t": e.get("t"), "kind": e.get("kind"), "detail": e.get("detail")}
                          for e in events if e.get("kind") in LINK_KINDS][:50],
        "fieldlog_events": [{"t": e.get("t"), "kind": e.get("kind"), "detail": e.get("detail")}
                            for e in events if e.get("kind") in FIELDLOG_KINDS],
        "camera_events": sum(1 for e in events if e.get("kind") == "camera"),
        "stopped_by": run_summary.get("stopped_by") if run_summary else None,
        "messages": dict(sorted(c["counts"].items())),
    }


def text(s: dict) -> str:
    lat = s["latency_ms"]
    lines = [f"log {s['log']}: {len(s['files'])} file(s), {s['bytes'] / 1e6:.1f} MB"
             + (f" ({s['mb_per_min']} MB/min)" if s["mb_per_min"] else "")]
    for f in s["files"]:
        lines.append(f"  {f['name']}: " + ("complete" if f["complete"] else f"UNFINISHED, recovered ({f['problem']})")
                     + f", {f['messages']} messages")
    lines.append(f"frames {s['frames']} ({s['frames_skipped']} skipped by the loop, {s['frames_with_images']} with "
                 f"images) over {s['duration_s']:.1f} s"
                 + (f" = {s['fps']} fps" if s["fps"] else ""))
    lines.append(f"latency ms: p50 {lat['p50']} / p95 {lat['p95']} / p99 {lat['p99']}")
    if s["stage_ms"]:
        lines.append("stage p50/p95 ms: " + ", ".join(f"{k} {v['p50']}/{v['p95']}" for k, v in s["stage_ms"].items()))
    t = s["targets"]
    by = ", ".join(f"{k} {v}" for k, v in t["by_outcome"].items()) or "none"
    lines.append(f"targets {t['total']}: {by}" + (f" ({t['late_replies']} late replies)" if t["late_replies"] else ""))
    lines.append("errors: " + (", ".join(f"{k} {v}" for k, v in s["errors"].items()) or "none"))
    lines.append("link events: " + (", ".join(f"{k} {v}" for k, v in s["link_events"].items()) or "none"))
    for e in s["fieldlog_events"]:
        lines.append(f"field log: {e['kind']}: {e['detail']}")
    if s["stopped_by"]:
        lines.append(f"stopped by {s['stopped_by']}")
    else:
        lines.append("no run summary in the log (the run did not end normally, or its end was not logged)")
    return "\n".join(lines) + "\n"
