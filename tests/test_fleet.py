"""`logs eval` over many logs: the local process pool and Ray give identical aggregates (issue 14,
item 6). Ten logs: copies of the committed regression log (a season's folder of run folders)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ys3am_edge.runtime.fleet import aggregate, evaluate, find_logs

REPO = Path(__file__).resolve().parents[1]
LOG = REPO / "tests" / "data" / "replay" / "sim-pool.mcap"


@pytest.fixture(scope="module")
def season(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("season")
    for k in range(10):  # two harvesters, five runs each
        run = root / f"harvester-{k % 2}" / f"20261214T0{k}0000Z"
        run.mkdir(parents=True)
        shutil.copy(LOG, run / "log-0000.mcap")
    return root


def test_ten_logs_are_found_and_the_pool_adds_them_up(season):
    logs = find_logs([str(season)])
    assert len(logs) == 10
    agg = evaluate(logs, workers=2)
    one = evaluate(logs[:1], workers=1)
    assert agg["logs"] == 10 and agg["logs_failed"] == 0
    for k, v in one["total"].items():
        assert agg["total"][k] == (v if k == "max_cut_point_shift_m" else 10 * v), k
    assert agg["total"]["frames"] > 0 and agg["total"]["targets_logged"] > 0


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (the fleet extra)")
def test_the_pool_and_a_local_ray_instance_give_identical_aggregates(season):
    logs = find_logs([str(season / "*")])
    pool = evaluate(logs, workers=2)
    on_ray = evaluate(logs, ray_local=True)
    assert on_ray == pool


def test_the_aggregate_does_not_depend_on_the_order_the_tasks_finished():
    rows = [{"log": f"/l/{k}", "frames": k, "frames_without_images": 0, "frames_differing": 0,
             "detections_logged": 2 * k, "detections_replayed": 2 * k, "stems_ok_logged": k, "stems_ok_replayed": k,
             "stems_changed": 0, "targets_logged": 1, "targets_replayed": 1, "targets_matched": 1,
             "max_cut_point_shift_m": 0.0} for k in range(5)]
    assert aggregate(rows, {}) == aggregate(rows[::-1], {})


def test_logs_eval_on_the_command_line(season):
    r = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "logs", "eval", str(season / "harvester-0"),
                        "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["logs"] == 5
    bad = subprocess.run([sys.executable, "-m", "ys3am_edge.cli", "logs", "eval", str(season / "nothing-here")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no field logs" in bad.stderr
