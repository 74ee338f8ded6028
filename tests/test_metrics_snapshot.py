"""The metrics endpoint computes nothing per request (issue 11 item 5, "Why" point 7): the loop
publishes a rendered snapshot once per period; many concurrent clients only read it."""

from __future__ import annotations

import threading
import urllib.request
import uuid
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ys3am_edge.runtime import main as runtime_main
from ys3am_edge.runtime.metrics import MetricsServer, render


def _get(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        return r.read().decode()


def test_requests_serve_the_published_snapshot_without_collecting():
    now = [0.0]
    calls = []

    def collect():
        calls.append(threading.current_thread().name)
        return {"ys3am_frames_total": len(calls), "ys3am_lag_ms": 1.5}

    m = MetricsServer(0, collect, period_s=1.0, clock=lambda: now[0])
    try:
        with ThreadPoolExecutor(16) as pool:
            bodies = list(pool.map(lambda _: _get(m.port), range(400)))
        assert m.requests == 400 and set(bodies) == {render({"ys3am_frames_total": 1, "ys3am_lag_ms": 1.5})}
        assert len(calls) == 1 and m.published == 1  # at construction only: 400 requests collected nothing
        assert not m.publish_due()  # the period has not passed
        now[0] = 1.0
        assert m.publish_due() and len(calls) == 2 and "ys3am_frames_total 2" in _get(m.port)
        assert set(calls) == {threading.current_thread().name}  # collected on the caller's thread only
    finally:
        m.close()


def test_a_running_loop_hammered_by_clients_computes_percentiles_only_on_its_own_thread(tmp_path, monkeypatch):
    """The real `run` with metrics on and 8 clients polling as fast as they can: no percentile and no
    snapshot is computed on a request thread; snapshots come once per status interval."""
    from ys3am_edge.cli import main

    off_loop: list[str] = []
    collects: list[str] = []
    real_pct, real_metrics = np.percentile, runtime_main._metrics
    loop_thread = threading.current_thread()

    def counting_pct(*a, **kw):
        if threading.current_thread() is not loop_thread:
            off_loop.append(threading.current_thread().name)
        return real_pct(*a, **kw)

    def counting_metrics(loop, client):
        collects.append(threading.current_thread().name)
        return real_metrics(loop, client)

    monkeypatch.setattr(np, "percentile", counting_pct)
    monkeypatch.setattr(runtime_main, "_metrics", counting_metrics)
    started = threading.Event()
    servers: list[MetricsServer] = []
    real_init = MetricsServer.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        servers.append(self)
        started.set()

    monkeypatch.setattr(MetricsServer, "__init__", init)
    done = threading.Event()
    served = []

    def client():
        if not started.wait(120):
            return
        n = 0
        while not done.is_set():
            try:
                body = _get(servers[0].port)
            except OSError:  # the server closed at the end of the run
                break
            assert "ys3am_frames_total" in body
            n += 1
        served.append(n)

    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[camera]\nsim_pool_frames = 3\n[run]\noutput_dir = "{tmp_path / "out"}"\n'
                   f'status_interval_s = 0.5\nmetrics_port = {_free_port()}\n'
                   f'[bridge]\ncan_channel = "met-{uuid.uuid4().hex}"\n')
    threads = [threading.Thread(target=client) for _ in range(8)]
    for t in threads:
        t.start()
    try:
        rc = main(["run", "--config", str(cfg), "--duration", "3"])
    finally:
        done.set()
        started.set()
        for t in threads:
            t.join(30)
    assert rc == 0
    assert off_loop == [] and set(collects) == {loop_thread.name}
    assert servers[0].requests == sum(served) and sum(served) > len(collects) > 1
    assert servers[0].published == len(collects)


def _free_port() -> int:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_the_snapshot_p95_is_over_the_recent_frames():
    from ys3am_edge.runtime.stats import RECENT, LoopStats

    class Loop:
        stats = LoopStats()

    for ms in range(1, 5001):  # the recent frames are the slow ones
        Loop.stats.frame_done(float(ms), {"detect": 1.0})

    class Client:
        link_up = estop_latched = False

    m = runtime_main._metrics(Loop(), Client())
    recent = np.arange(5001 - RECENT, 5001)
    assert m["ys3am_latency_p95_ms"] == round(float(np.percentile(recent, 95)), 3)
    assert m["ys3am_frames_total"] == 5000 and m["ys3am_link_up"] == 0
