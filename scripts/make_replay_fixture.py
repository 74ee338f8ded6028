"""Make the process-replay regression log (tests/data/replay/sim-pool.mcap) and its reference.

Two simulated frames of the embedded default, each seen three times (a harvester standing over
them: spears confirmed after three sightings become targets), through the service's loop with the
controller simulator, logged by the real field log (JPEG color, every frame). Then the reference
outputs: what `ys3am-edge replay` makes of the log today (tests/data/replay/sim-pool.refs.json).

    .venv/bin/python scripts/make_replay_fixture.py

Only when the log itself must change (a new field log format, new simulator frames); when only the
outputs are meant to change, refresh the reference alone:
`ys3am-edge replay tests/data/replay/sim-pool.mcap --refs tests/data/replay/sim-pool.refs.json --update-refs`.
"""

from __future__ import annotations

import shutil
import tempfile
import time
import uuid
from dataclasses import replace
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "replay"


def main() -> None:
    from ys3am_edge import __version__
    from ys3am_edge.bench import PoolSource
    from ys3am_edge.camera.base import EndOfStream
    from ys3am_edge.camera.simulated import render_pool
    from ys3am_edge.config import Config, render_toml
    from ys3am_edge.fieldlog import FieldLog
    from ys3am_edge.runtime import build
    from ys3am_edge.runtime.perception import Perception
    from ys3am_edge.runtime.replay import replay, write_refs

    cfg = Config()
    cfg = replace(cfg, sim=replace(cfg.sim, seed=4242),
                  bridge=replace(cfg.bridge, can_channel=f"fixture-{uuid.uuid4().hex}",
                                 simulator=replace(cfg.bridge.simulator, cycle_time_s=0.02, queue_size=64)))
    pool = render_pool(cfg, 2)  # each seen three times: 6 frames
    perception = Perception.from_config(cfg.models)
    tmp = Path(tempfile.mkdtemp())
    flog = FieldLog(tmp, "all")
    flog.write_json("run.json", {"version": __version__, "config": render_toml(cfg, comments=False),
                                 "start_wall": time.time(), "fixture": "scripts/make_replay_fixture.py"})
    sim, client = build.simulated_controller(cfg)
    loop = build.harvest_loop(cfg, PoolSource(pool, 6), perception, client, flog, source=("sim", "synthetic"))
    try:
        while True:
            try:
                loop.step(timeout=5.0)
            except EndOfStream:
                break
        loop.drain(2.0)
        summary = loop.summary(1.0)
    finally:
        loop.close()
        client.close()
        sim.close()
        flog.record("summary", **summary)
        flog.close(5.0)
    (log,) = sorted(flog.dir.glob("*.mcap"))
    OUT.mkdir(parents=True, exist_ok=True)
    shutil.copy(log, OUT / "sim-pool.mcap")
    shutil.rmtree(tmp, ignore_errors=True)
    r = replay(OUT / "sim-pool.mcap")
    write_refs(OUT / "sim-pool.refs.json", r)
    print(f"{OUT / 'sim-pool.mcap'}: {(OUT / 'sim-pool.mcap').stat().st_size / 1e6:.2f} MB, {r.frames} frames, "
          f"targets logged {r.targets_logged}, replayed {r.targets_replayed}; summary targets acked "
          f"{summary['targets_acked']}")


if __name__ == "__main__":
    main()
