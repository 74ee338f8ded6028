"""A full disk, a nearly full one, a start on a full one, a run's cap and retention across runs.

Two ways to fill a disk: a fault-injecting file object (`FakeDisk`: writes what fits, then
OSError(ENOSPC), as a real filesystem does) everywhere, and a real 2 MB tmpfs where the test runs as
root and may mount one (skipped with the reason otherwise)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import subprocess
import sys
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.configs import small_config
from tests.test_fieldlog_writer import log_frames
from tests.test_runtime_loop import ListSource, bus, make_loop, perception, run_to_end, sim_frames  # noqa: F401
from ys3am_edge.fieldlog import FieldLog, LogReader, logged_frames, read_records, retention

REPO = Path(__file__).resolve().parents[1]


class FakeDisk:
    """Files in a real folder, with a capacity shared by all of them."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.sizes: dict[str, int] = {}
        self.failed_writes = 0

    def free(self) -> int:
        return max(0, self.capacity - sum(self.sizes.values()))

    def open(self, path):
        return _FakeFile(self, str(path))


class _FakeFile:
    def __init__(self, disk: FakeDisk, path: str):
        self.disk, self.path = disk, path
        self.f = open(path, "xb", buffering=0)
        disk.sizes[path] = 0

    def write(self, b) -> int:
        room = self.disk.free()
        if room <= 0:
            self.disk.failed_writes += 1
            raise OSError(errno.ENOSPC, "No space left on device")
        n = self.f.write(bytes(b[:room]))
        self.disk.sizes[self.path] = max(self.disk.sizes[self.path], self.f.tell())
        return n

    def truncate(self, n: int) -> None:
        self.f.truncate(n)
        self.disk.sizes[self.path] = n

    def seek(self, n: int) -> int:
        return self.f.seek(n)

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()


def wait_for(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


@contextlib.contextmanager
def tmpfs(where: Path, size: str = "2m"):
    """A real tiny filesystem, or a skip that says why there is none."""
    if os.geteuid() != 0:
        pytest.skip("a tmpfs needs root (mount -t tmpfs); the fault-injected disk covers the same paths")
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def fill(folder: Path) -> Path:
    """A file that takes every free byte of the filesystem of `folder`."""
    path = folder / f"filler-{uuid.uuid4().hex}"
    with open(path, "wb", buffering=0) as f:
        block = b"\0" * 65536
        try:
            while True:
                f.write(block)
        except OSError as err:
            assert err.errno == errno.ENOSPC
        with contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 512)
    return path


def test_enospc_keeps_targets_pauses_visibly_and_resumes_in_a_new_file(tmp_path):
    disk = FakeDisk(60_000)
    lines = []
    log = FieldLog(tmp_path, chunk_bytes=16_000, flush_s=0.1, reserve_bytes=0, opener=disk.open,
                   disk_free=disk.free, log=lines.append)
    rng = np.random.default_rng(0)
    log_frames(log, range(0, 10), rng)  # ~10 kB of images each: the disk fills on the way
    assert wait_for(lambda: log.paused)
    log_frames(log, range(10, 20), rng)  # while it is full: the loop goes on, targets are held
    time.sleep(0.3)
    assert log.paused and disk.failed_writes > 0
    disk.capacity = 1 << 40  # space returns
    assert wait_for(lambda: log.state == "writing", 5.0)
    log_frames(log, range(20, 25), rng)
    log.close(timeout=10)
    files = sorted(log.dir.glob("*.mcap"))
    assert len(files) == 2  # the file given up at the full disk, and the one after
    targets = read_records(log.dir, "target")
    assert sorted(t["frame"] for t in targets) == list(range(25))  # every target, none lost
    kinds = [e["kind"] for e in read_records(log.dir, "event")]
    assert kinds.index("fieldlog_paused") < kinds.index("fieldlog_resumed")
    reader = LogReader(files[0])
    list(reader.messages())
    assert not reader.reports[0].finished and reader.reports[0].problem is None  # cut at a whole record
    frames = {g.sequence: g for g in logged_frames(log.dir)}
    assert all(frames[s].color is not None for s in range(20, 25))  # images again after the pause
    assert any(frames.get(s) is None or frames[s].color is None for s in range(10, 20))  # dropped meanwhile
    assert log.problems()["fieldlog_paused"] == 1 and log.drops["image"] > 0 and "fieldlog_lost_keep" not in \
        log.problems()
    assert any("PAUSED" in m for m in lines) and any("resumed" in m for m in lines)


def test_a_start_on_a_full_disk_runs_without_a_log_says_so_and_starts_one_later(tmp_path):
    disk = FakeDisk(0)
    lines = []
    log = FieldLog(tmp_path, opener=disk.open, disk_free=disk.free, reserve_bytes=0, log=lines.append)
    assert log.paused and "WITHOUT a field log" in lines[0]
    assert list(log.dir.glob("*.mcap")) == []  # no empty file left behind
    log.write_json("run.json", {"version": "x"})
    log_frames(log, range(5), np.random.default_rng(1))  # never raises, never blocks
    time.sleep(0.2)
    disk.capacity = 1 << 40
    assert wait_for(lambda: log.state == "writing", 5.0)
    log_frames(log, range(5, 8), np.random.default_rng(2))
    log.close(timeout=10)
    assert [t["frame"] for t in read_records(log.dir, "target")] == list(range(8))
    assert LogReader(log.dir).run_info() == {"version": "x"}
    assert "fieldlog_paused" in [e["kind"] for e in read_records(log.dir, "event")]


def test_a_nearly_full_disk_pauses_images_and_keeps_the_records(tmp_path):
    free = [1 << 40]
    log = FieldLog(tmp_path, chunk_bytes=32_000, flush_s=0.1, reserve_bytes=10**6, disk_free=lambda: free[0])
    rng = np.random.default_rng(3)
    log_frames(log, range(3), rng)
    free[0] = 500_000
    assert wait_for(lambda: log.state == "images_paused", 3.0)
    log_frames(log, range(3, 6), rng)
    free[0] = 1 << 40
    assert wait_for(lambda: log.state == "writing", 3.0)
    log_frames(log, range(6, 9), rng)
    log.close(timeout=10)
    with_images = [g.sequence for g in logged_frames(log.dir) if g.color is not None]
    assert set(range(3)) <= set(with_images) and not set(range(3, 6)) & set(with_images)
    assert set(range(6, 9)) <= set(with_images)
    assert len(read_records(log.dir, "frame")) == 9 and len(read_records(log.dir, "target")) == 9
    kinds = [e["kind"] for e in read_records(log.dir, "event")]
    assert "fieldlog_images_paused" in kinds and "fieldlog_images_resumed" in kinds
    assert log.problems() == {"fieldlog_disk_low": 1}


def test_the_runs_cap_stops_images_not_records(tmp_path):
    log = FieldLog(tmp_path, max_mb=0.03, chunk_bytes=8_000, flush_s=0.05)
    log_frames(log, range(20), np.random.default_rng(4), pace_s=0.02)
    log.close(timeout=10)
    with_images = [g.sequence for g in logged_frames(log.dir) if g.color is not None]
    assert 0 < len(with_images) < 20 and with_images == list(range(len(with_images)))
    assert len(read_records(log.dir, "frame")) == 20
    assert any(e["kind"] == "fieldlog_images_paused" and "cap" in e["detail"] for e in read_records(log.dir, "event"))


def test_retention_removes_the_oldest_runs_first_and_never_the_current_one(tmp_path):
    root = tmp_path / "fieldlog"
    for name in ("20260101T000000Z", "20260102T000000Z", "20260102T000000Z-1", "20260103T000000Z"):
        (root / name).mkdir(parents=True)
        (root / name / "log-0000.mcap").write_bytes(b"\0" * 3_000_000)
    (root / "notes").mkdir()
    (root / "notes" / "keep.bin").write_bytes(b"\0" * 5_000_000)  # not a run: never touched
    log = FieldLog(root, keep_gb=0.007)  # 12 MB of runs, keep 7: the two oldest go
    log.close()
    left = sorted(p.name for p in root.iterdir())
    assert left == sorted(["20260102T000000Z-1", "20260103T000000Z", "notes", log.dir.name])
    details = [e["detail"] for e in read_records(log.dir, "event") if e["kind"] == "retention"]
    assert len(details) == 2 and "20260101T000000Z" in details[0] and "20260102T000000Z " in details[1]
    removed = retention.enforce(root, 1, current=log.dir)  # a tiny budget: everything but the current run
    assert {n for n, _ in removed} == {"20260102T000000Z-1", "20260103T000000Z"} and log.dir.exists()
    assert (root / "notes" / "keep.bin").exists()


@pytest.mark.parametrize("kind", ["fault-injected", "tmpfs"])
def test_the_loop_keeps_sending_targets_while_the_disk_is_full(kind, perception, sim_frames, bus, tmp_path):  # noqa: F811
    sim, client = bus
    with contextlib.ExitStack() as stack:
        if kind == "tmpfs":
            root = stack.enter_context(tmpfs(tmp_path / "mnt"))
            inject = {}
        else:
            root = tmp_path / "log"
            disk = FakeDisk(4_000)
            inject = {"opener": disk.open, "disk_free": disk.free, "reserve_bytes": 0}
        log = FieldLog(root, chunk_bytes=128 * 1024, flush_s=0.2, **inject)
        if kind == "tmpfs":
            filler = fill(root)
        assert not log.paused  # started; from here on the disk is full
        loop = make_loop(ListSource(sim_frames), perception, client, log)
        run_to_end(loop)
        loop.close()
        assert wait_for(lambda: log.paused, 5.0)
        accepted_while_full = {t.target_id for t in sim.accepted}
        assert accepted_while_full  # the loop went on cutting with the log disk full
        assert dict(loop.errors).get("fieldlog_paused") == 1  # and said so in its errors
        if kind == "tmpfs":
            filler.unlink()
        else:
            disk.capacity = 1 << 40
        assert wait_for(lambda: log.state == "writing", 5.0)
        later = [replace(f, sequence=100 + k) for k, f in enumerate(sim_frames[:3])]
        again = make_loop(ListSource(later), perception, client, log)
        run_to_end(again)
        again.close()
        log.close(timeout=10)
        acked = {t["wire_id"] for t in read_records(log.dir, "target") if t["status"] == "acked"}
        assert {t.target_id for t in sim.accepted} <= acked  # every cut the controller took is in the log
        kinds = [e["kind"] for e in read_records(log.dir, "event")]
        assert kinds.index("fieldlog_paused") < kinds.index("fieldlog_resumed")
        after = [g for g in logged_frames(log.dir) if g.sequence >= 100]
        assert [g.sequence for g in after] == [100, 101, 102] and all(g.color is not None for g in after)


def test_a_run_started_on_a_full_disk_runs_without_a_log_and_exits_0(tmp_path):
    with tmpfs(tmp_path / "mnt") as mnt:
        fill(mnt)
        log_dir = mnt / "fieldlog"
        cfg = small_config(tmp_path, run=f'log_dir = "{log_dir}"')
        summary = tmp_path / "s.json"
        r = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "run", "--config", str(cfg), "--duration", "3",
                            "--summary-json", str(summary)], capture_output=True, text=True, timeout=180, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "WITHOUT a field log" in r.stderr and "Traceback" not in r.stderr
    assert "FIELD LOG PAUSED" in r.stdout  # the status line says so too
    s = json.loads(summary.read_text())
    assert s["frames"] > 0 and s["errors"]["fieldlog_paused"] >= 1
    assert s["fieldlog_status"]["state"] == "closed" and s["fieldlog_status"]["files"] == []
