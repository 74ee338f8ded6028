"""The simulated D435i (the embedded default): renders a pool of frames at start, then serves them
at the configured rate, like a camera would. Rendering (~150 ms a frame) is slower than the camera,
so the pool is rendered once, on all cores, with a progress bar.

`camera.sim_mode`: "pool" (independent random scenes, the default) or "sequence" (one driving
sequence, `sim/sequence.py`: the camera moving along the ridge at `camera.sim_speed_mps`, each frame
with the odometry the harvester would report, so the loop's field-frame tracking sees a moving
machine). Served in a loop, a sequence starts again with its odometry: the spears already sent are
at the same field places and are not sent again."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import cv2
import numpy as np

from ys3am_edge.camera.base import FrameSource
from ys3am_edge.progress import Progress
from ys3am_edge.types import Frame

_SETTINGS = None
_SEQUENCE = None  # SequenceSettings in sequence mode (set per worker by _init)


def _init(settings, sequence=None) -> None:
    global _SETTINGS, _SEQUENCE
    cv2.setNumThreads(1)
    _SETTINGS, _SEQUENCE = settings, sequence


def _render(args):
    seed, index = args
    if _SEQUENCE is not None:
        from ys3am_edge.sim.sequence import render_sequence_frame

        f = render_sequence_frame(seed, 0, index, _SETTINGS, _SEQUENCE)
        return f.color, f.depth, f.intrinsics, tuple(float(x) for x in f.truth["gravity"]), f.truth
    from ys3am_edge.sim.render import render_frame

    f = render_frame(seed, index, _SETTINGS)
    g = f.pose.rotation.T @ np.array([0.0, 0.0, -1.0])  # world z is up
    return f.color, f.depth, f.intrinsics, tuple(float(x) for x in g), f.truth


def odometry_of(truth: dict) -> tuple[float, float, float] | None:
    """The odometry a sequence frame's truth carries (what the harvester reports), else None."""
    o = truth.get("odometry") if isinstance(truth, dict) else None
    return None if o is None else (float(o["x_m"]), float(o["y_m"]), float(o["yaw_rad"]))


def render_pool(cfg, count: int, workers: int = 0) -> list[tuple]:
    """Frames 0..count-1 of the configured seed as (color, depth, intrinsics, gravity, truth) tuples,
    rendered on worker processes (started by a forkserver, safe whatever threads this process has)."""
    from ys3am_edge.sim.render import RenderSettings

    settings = RenderSettings(weather=cfg.sim.weather, resolution=cfg.camera.resolution,
                              cut_height_m=cfg.harvest.cut_height_m, augment=tuple(cfg.sim.augment),
                              augment_prob=cfg.sim.augment_prob, depth=cfg.sim.depth)
    sequence = None
    if cfg.camera.sim_mode == "sequence":
        from ys3am_edge.sim.sequence import SequenceSettings

        sequence = SequenceSettings(count=count, speed_mps=cfg.camera.sim_speed_mps, fps=cfg.camera.fps)
    jobs = [(cfg.sim.seed, i) for i in range(count)]
    workers = max(1, min(workers or os.cpu_count() or 1, count))
    progress = Progress(count, "simulated camera: rendering frames", "frames")
    out = []
    if workers == 1:
        _init(settings, sequence)
        for j in jobs:
            out.append(_render(j))
            progress.update()
    else:
        # forkserver, not fork: a fork copies whatever lock another thread holds at that moment (a
        # library's thread pool, an import) into the child, which then hangs; it happened at start-up
        # about one time in five. The forkserver process is started clean and forks the workers.
        methods = mp.get_all_start_methods()
        ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
        with ctx.Pool(workers, initializer=_init, initargs=(settings, sequence)) as pool:
            for r in pool.imap(_render, jobs):
                out.append(r)
                progress.update()
    return out


class SimulatedSource(FrameSource):
    name = "sim"
    realtime = True

    def __init__(self, cfg, pool: list[tuple] | None = None, **kw):
        super().__init__(**kw)
        self.fps = cfg.camera.fps
        self.pool = pool if pool is not None else render_pool(cfg, cfg.camera.sim_pool_frames, cfg.run.workers)
        self.truth = [p[4] for p in self.pool]
        self._t0 = None
        self._next = 0

    def _open(self) -> None:
        self._t0 = time.monotonic()
        self._next = 0

    def _read_raw(self, timeout: float) -> Frame | None:
        due = self._t0 + self._next / self.fps
        wait = due - time.monotonic()
        if wait > timeout:
            time.sleep(timeout)
            raise TimeoutError("camera slower than the timeout")
        if wait > 0:
            time.sleep(wait)
        # a real camera does not wait for a slow reader: frames due meanwhile are gone
        now = time.monotonic()
        seq = max(self._next, int((now - self._t0) * self.fps))
        self._next = seq + 1
        color, depth, intr, gravity, truth = self.pool[seq % len(self.pool)]
        return Frame(color, depth, intr, now, seq, gravity, odometry_of(truth))
