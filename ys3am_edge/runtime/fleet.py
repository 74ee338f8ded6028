"""`ys3am-edge logs eval`: replay many field logs and add up what the models made of them.

One log is one task (`replay_one`: the replay of runtime/replay.py, reduced to its counts), run on
a local process pool by default or on a Ray cluster when an address is given — the same task
function either way, so a season of logs from several harvesters is evaluated on a cluster with
the figures a laptop would give. The aggregate is a pure function of the per-log results, sorted
by log path: the same logs and models give the same aggregate, however the tasks were scheduled
(tests/test_fleet.py compares the pool with a local Ray instance: Ray 2.61 has no `local_mode`).

Ray is optional (the `fleet` extra, `pip install -e .[fleet]`); the pool needs nothing beyond the
runtime. Pool workers come from a forkserver: a plain fork would copy whatever lock one of this
process's threads holds into the child.
"""

from __future__ import annotations

import glob
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ys3am_edge.errors import UserError

COUNTS = ("frames", "frames_without_images", "frames_differing", "detections_logged", "detections_replayed",
          "stems_ok_logged", "stems_ok_replayed", "stems_changed", "targets_logged", "targets_replayed",
          "targets_matched")


def find_logs(specs: list[str]) -> list[Path]:
    """Field logs named by folders (every run folder or .mcap under them), globs or files; sorted."""
    out: set[Path] = set()
    for spec in specs:
        p = Path(spec)
        hits = [Path(h) for h in glob.glob(spec)] if any(c in spec for c in "*?[") else [p]
        for h in hits:
            if h.is_file() and h.suffix == ".mcap":
                out.add(h.resolve())
            elif h.is_dir():
                runs = {f.parent for f in h.rglob("*.mcap")}
                out.update(r.resolve() for r in runs)
    if not out:
        raise UserError(f"no field logs (.mcap files or run folders with them) in {', '.join(specs)}")
    return sorted(out)


def replay_one(log: str, detector: str | None, segmenter: str | None) -> dict:
    """One log's counts (the task a pool worker or a Ray worker runs)."""
    from ys3am_edge.runtime.replay import replay

    try:
        r = replay(log, None, detector, segmenter)
    except UserError as err:
        return {"log": log, "error": str(err)}
    return {"log": log, **{k: getattr(r, k) for k in COUNTS}, "max_cut_point_shift_m": r.max_cut_point_shift_m}


def aggregate(results: list[dict], models: dict) -> dict:
    """The sum over logs (and each log's row), independent of the order the tasks finished in."""
    rows = sorted(results, key=lambda r: r["log"])
    ok = [r for r in rows if "error" not in r]
    total = {k: sum(r[k] for r in ok) for k in COUNTS}
    total["max_cut_point_shift_m"] = max((r["max_cut_point_shift_m"] for r in ok), default=0.0)
    t = total

    def rate(a, b):
        return round(a / b, 6) if b else None

    return {"logs": len(rows), "logs_failed": len(rows) - len(ok), "models": models, "total": total,
            "detections_ratio": rate(t["detections_replayed"], t["detections_logged"]),
            "targets_kept": rate(t["targets_matched"], t["targets_logged"]),
            "frames_identical": rate(t["frames"] - t["frames_differing"], t["frames"]),
            "per_log": rows}


def evaluate(logs: list[Path], detector: str | None = None, segmenter: str | None = None, workers: int = 0,
             ray_address: str | None = None, ray_local: bool = False, progress=None) -> dict:
    """Replay every log (pool of `workers` processes, or Ray at `ray_address` / in local mode)."""
    args = [(str(p), detector, segmenter) for p in logs]
    if ray_address or ray_local:
        results = _on_ray(args, ray_address, ray_local, progress)
    else:
        n = max(1, min(workers or os.cpu_count() or 1, len(args)))
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
        results = []
        with ProcessPoolExecutor(n, mp_context=ctx) as pool:
            for r in pool.map(replay_one, *zip(*args)):
                results.append(r)
                if progress:
                    progress(r)
    return aggregate(results, {"detector": detector or "the log's own", "segmenter": segmenter or "the log's own"})


def _on_ray(args, address: str | None, local: bool, progress) -> list[dict]:
    try:
        import ray
    except ImportError:
        raise UserError("Ray is not installed: pip install -e '.[fleet]' (or pip install ray)") from None
    started = False
    if not ray.is_initialized():
        # "local": a Ray instance on this machine (Ray 2.61 removed `local_mode`; this is the same
        # scheduler and workers a cluster uses, on one node)
        kw = {"num_cpus": os.cpu_count() or 1} if local else {"address": address}
        ray.init(**kw, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        started = True
    try:
        task = ray.remote(num_cpus=1)(replay_one)
        pending = [task.remote(*a) for a in args]
        results = []
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            r = ray.get(done[0])
            results.append(r)
            if progress:
                progress(r)
        return results
    finally:
        if started:
            ray.shutdown()
