"""Render many frames to a folder, on several processes, with a progress bar."""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from ys3am_edge.progress import Progress
from ys3am_edge.sim.camera import d435i_color_intrinsics
from ys3am_edge.sim.dataset import LabelPolicy, prepare_output, write_frame, write_index
from ys3am_edge.sim.render import RenderSettings, render_frame


@dataclass(frozen=True)
class _Job:
    out: Path
    seed: int
    settings: RenderSettings
    policy: LabelPolicy
    sequence: object = None  # SequenceSettings: frame i is frame i % count of sequence i // count


_JOB: _Job | None = None


def _init(job: _Job) -> None:
    global _JOB
    import cv2

    cv2.setNumThreads(1)  # one process per core; OpenCV's own threads would fight them
    _JOB = job


def _one(index: int) -> dict:
    assert _JOB is not None
    if _JOB.sequence is not None:
        from ys3am_edge.sim.sequence import render_sequence_frame

        n = _JOB.sequence.count
        frame = render_sequence_frame(_JOB.seed, index // n, index % n, _JOB.settings, _JOB.sequence)
    else:
        frame = render_frame(_JOB.seed, index, _JOB.settings)
    record = write_frame(_JOB.out, frame, _JOB.policy)
    record["render_ms"] = sum(frame.timing_ms.values())
    return record


def render_dataset(out: Path, seed: int, count: int, settings: RenderSettings, policy: LabelPolicy,
                   workers: int = 0, overwrite: bool = False, label: str = "rendering", sequence=None,
                   sequences: int = 1, every: int = 1) -> dict:
    """Render frames 0..count-1 of `seed` into `out` (with `sequence`, a SequenceSettings: `sequences`
    sequences of `sequence.count` frames each, frame files numbered on; with `every` K > 1 only frames
    0, K, 2K, ... of each, their files keeping their numbers). Returns a summary for the CLI."""
    out = Path(out)
    indices = list(range(count))
    if sequence is not None:
        n = sequence.count
        indices = [q * n + k for q in range(sequences) for k in range(0, n, every)]
    count = len(indices)
    prepare_output(out, overwrite)
    workers = workers or os.cpu_count() or 1
    workers = max(1, min(workers, count))
    job = _Job(out, seed, settings, policy, sequence)
    progress = Progress(count, label, "frames")
    records = []
    if workers == 1:
        _init(job)
        for i in indices:
            records.append(_one(i))
            progress.update()
    else:
        # forkserver, not fork: a fork copies whatever lock another thread of this process holds at
        # that moment (OpenCV's thread pool after frames were rendered here) into the child, which
        # then hangs. The forkserver process starts clean and forks the workers.
        methods = mp.get_all_start_methods()
        ctx = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
        with ctx.Pool(workers, initializer=_init, initargs=(job,)) as pool:
            for rec in pool.imap_unordered(_one, indices, chunksize=1):
                records.append(rec)
                progress.update()
    write_index(out, seed, count, settings, policy, records, d435i_color_intrinsics(settings.resolution).to_dict(),
                sequence=None if sequence is None else {**asdict(sequence), "sequences": sequences, "every": every})
    return {"out": str(out), "frames": count, "spears": sum(r["spears"] for r in records),
            "labelled": sum(r["labelled"] for r in records), "seconds": round(progress.elapsed(), 2),
            "workers": workers}
