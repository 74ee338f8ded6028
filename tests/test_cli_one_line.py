"""The remaining one-line error paths of issue 11 ("Why" points 6 and 9): bad `bridge` numbers and
`process` given a folder or an unwritable overlay give one line and exit status 2, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import pytest

CLI = [sys.executable, "-m", "ys3am_edge.cli"]


def _one_line(r: subprocess.CompletedProcess, needle: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("args, needle", [
    (["monitor", "--duration", "-1"], "--duration: -1 must be above 0"),
    (["monitor", "--count", "0"], "--count: 0 must be above 0"),
    (["sim-controller", "--bitrate", "-5"], "--bitrate: -5 must be above 0"),
    (["sim-controller", "--duration", "nan"], "--duration: nan must be above 0"),
    (["sim-controller", "--cycle-time", "x"], "'x' is not a number"),
])
def test_bridge_refuses_bad_numbers_in_one_line(args, needle):
    _one_line(subprocess.run([*CLI, "bridge", *args], capture_output=True, text=True, timeout=60), needle)


@pytest.fixture()
def capture(tmp_path, frames):
    f = frames[0]
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), f.depth)
    cv2.imwrite(str(tmp_path / "l.png"), f.labels)
    f.intrinsics.save_json(tmp_path / "i.json")
    (tmp_path / "folder").mkdir()
    return tmp_path


def _process(cwd, **over) -> subprocess.CompletedProcess:
    args = {"--color": "c.png", "--depth": "d.png", "--intrinsics": "i.json", "--labels": "l.png", **over}
    return subprocess.run([*CLI, "process", *[x for kv in args.items() for x in kv]], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


@pytest.mark.parametrize("option", ["--color", "--depth", "--intrinsics", "--labels"])
def test_process_with_a_folder_as_input_is_one_line(capture, option):
    _one_line(_process(capture, **{option: "folder"}), f"{option} folder: not a file")


def test_process_with_an_unwritable_overlay_is_one_line(capture):
    blocker = capture / "blocker"
    blocker.write_text("a file, not a folder")
    _one_line(_process(capture, **{"--overlay": str(blocker / "o.png")}), "--overlay")
    (capture / "ro").mkdir(mode=0o555)
    if os.geteuid() != 0:  # root writes into a read-only folder anyway
        _one_line(_process(capture, **{"--overlay": str(capture / "ro" / "o.png")}), "cannot write")
    assert _process(capture, **{"--overlay": "ok.png"}).returncode == 0 and (capture / "ok.png").is_file()
