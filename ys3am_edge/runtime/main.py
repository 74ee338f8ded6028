"""`ys3am-edge run`: build everything from the config, run the loop, report, stop cleanly.

Start-up order matters to systemd: models are loaded and warmed up, the controller link is opened
and the camera source is started before READY=1. WATCHDOG=1 is sent only from the loop, only
while it advances and the capture thread is not stuck inside the driver, so a hung stage or camera
makes systemd restart the service. SIGTERM/SIGINT: tell the controller to stop, flush the field log,
write the summary, exit 0 — within 2 s.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

from ys3am_edge import __version__
from ys3am_edge.config import Config, render_toml


class _Stop:
    def __init__(self):
        self.event = threading.Event()
        self.why = ""

    def __call__(self, signum, _frame):
        self.why = signal.Signals(signum).name
        self.event.set()


def _log(msg: str) -> None:
    sys.stderr.write(f"ys3am-edge: {msg}\n")
    sys.stderr.flush()


def run(cfg: Config, duration_s: float | None = None, summary_json: Path | None = None, out=None) -> int:
    from firmware_bridge.client import ControllerClient
    from firmware_bridge.simulator import ControllerSimulator
    from firmware_bridge.transport import LinkError, open_link
    from ys3am_edge.camera import LatestFrame, open_source
    from ys3am_edge.camera.base import CaptureDied, EndOfStream
    from ys3am_edge.errors import UserError
    from ys3am_edge.fieldlog import FieldLog
    from ys3am_edge.geometry.stem import params_from_config
    from ys3am_edge.harvest.handeye import HandEye
    from ys3am_edge.harvest.select import SelectionRules, TargetSelector
    from ys3am_edge.runtime.bridge import client_settings, link_settings, simulator_settings, workspace
    from ys3am_edge.runtime.loop import HarvestLoop
    from ys3am_edge.runtime.metrics import MetricsServer
    from ys3am_edge.runtime.notify import Notifier
    from ys3am_edge.runtime.perception import Perception

    out = out or sys.stdout
    duration_s = cfg.run.duration_s if duration_s is None else duration_s
    notifier = Notifier()
    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    hand_eye = HandEye.from_config(cfg.hand_eye)
    ws = workspace(cfg.bridge)
    if cfg.camera.source == "recording" and not cfg.bridge.simulate_controller:
        raise UserError("camera.source = 'recording' with bridge.simulate_controller = false would send old "
                        "scenes to a real arm as fresh targets; replay only against the controller simulator")
    latch = EstopLatch(Path(cfg.run.output_dir) / "estop.latched")
    root = Path(cfg.run.log_dir or Path(cfg.run.output_dir) / "fieldlog")
    # The source first: the simulated camera renders its pool now (the slow part of start-up, on
    # worker processes from a forkserver), before the field log, the models and the link start.
    notifier.status("starting camera")
    source = open_source(cfg)
    try:
        flog = FieldLog(root, cfg.run.log_images_every, cfg.run.log_max_mb)
    except OSError as err:
        source.close()
        raise UserError(f"field log {root}: cannot create ({err})") from None
    source.log = lambda m: (_log(m), flog.record("event", kind="camera", detail=m))
    sim = client = frames = metrics = None
    t_start = time.monotonic()
    try:
        notifier.status("loading models")
        perception = Perception.from_config(cfg.models)
        cards = {"detector": perception.detector.session.card, "segmenter": perception.segmenter.session.card}
        flog.write_json("run.json", {"version": __version__, "config": render_toml(cfg, comments=False),
                                     "models": cards, "start_wall": time.time()})
        ls = link_settings(cfg.bridge)
        try:
            if cfg.bridge.simulate_controller:
                sim = ControllerSimulator(open_link(ls), simulator_settings(cfg.bridge)).start()
            client = ControllerClient(open_link(ls), client_settings(cfg.bridge),
                                      on_event=lambda k, d: (flog.record("event", kind=k, detail=d),
                                                             _log(f"controller link: {k}: {d}")))
        except LinkError as err:
            raise UserError(str(err)) from None
        client.link.add_tap(lambda d, f: flog.record("bus", dir=d, id=f.arbitration_id, data=f.data.hex(),
                                                     error=f.is_error))
        client.start()
        frames = LatestFrame(source) if source.realtime else source
        selector = TargetSelector(SelectionRules.from_config(cfg.harvest), hand_eye, ws)
        loop = HarvestLoop(frames, perception, params_from_config(cfg), selector, client, flog, log=_log)
        if cfg.run.metrics_port:
            metrics = MetricsServer(cfg.run.metrics_port, lambda: _metrics(loop, client))
        for _ in range(20):  # up to 2 s for the controller's first status, but SIGTERM still counts
            if stop.event.is_set() or client.wait_link_up(0.1):
                break
        if latch.latched():
            client._latch_estop(f"e-stop latched before this start ({latch.path}); resume with "
                                "`ys3am-edge bridge resume`")
        client.add_event_hook(lambda kind, detail: latch.set(detail) if kind == "estop" else None)
        t_start = time.monotonic()
        notifier.ready(f"running: source {cfg.camera.source}, link {'up' if client.link_up else 'down'}")
        _log(f"running (source {cfg.camera.source}, controller link {'up' if client.link_up else 'down'}, "
             f"field log {flog.dir})")
        status = _StatusLine(out, cfg.run.status_interval_s)
        stall_limit = max(5.0, 3.0 * cfg.camera.frame_timeout_s)
        ended = False
        exit_code = 0
        while not stop.event.is_set():
            if duration_s and time.monotonic() - t_start >= duration_s:
                break
            try:
                loop.step(timeout=min(0.2, cfg.camera.frame_timeout_s))  # wakes for SIGTERM within 0.2 s
            except EndOfStream:
                ended = True
                _log("recording ended")
                break
            except CaptureDied as err:
                _log(f"{err}; exiting so that systemd restarts the service")
                exit_code = 1
                break
            if client.estop_latched and not latch.latched() and latch.was_set:
                client.resume()  # the operator removed the latch file: `ys3am-edge bridge resume`
                latch.was_set = False
            stalled = isinstance(frames, LatestFrame) and frames.stalled_s > stall_limit
            if not stalled:
                notifier.watchdog()
            text = status.maybe(loop, client, time.monotonic() - t_start, stalled)
            if text:
                notifier.status(text)
        elapsed = time.monotonic() - t_start
        status.end()
        notifier.stopping()
        summary = loop.summary(elapsed)
        summary["stopped_by"] = stop.why or ("end of recording" if ended else "duration")
        summary["source"] = source.stats.to_json()
        summary["fieldlog"] = str(flog.dir)
    except BaseException:
        flog.close()
        raise
    finally:
        if client is not None:
            try:
                client.stop()  # the arm must not go on cutting for a process that is going away
            except Exception:  # noqa: BLE001
                pass
            client.close()
        if sim is not None:
            sim.close()
        if frames is not None:
            _close_quickly(frames)
        if metrics is not None:
            metrics.close()
        for s, h in previous.items():
            signal.signal(s, h)
    summary["link"] = dict(client.counters)  # the client's thread has stopped: a stable copy
    flog.record("summary", **summary)
    flog.close()
    summary["fieldlog_dropped"] = flog.dropped
    if summary_json is not None:
        Path(summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(summary_json).write_text(json.dumps(summary, indent=2) + "\n")
    out.write(_summary_text(summary))
    out.flush()
    return exit_code


class EstopLatch:
    """An e-stop survives a restart: the file exists from the e-stop until the operator's
    `ys3am-edge bridge resume` removes it; while it exists no target is sent."""

    def __init__(self, path: Path):
        self.path = path
        self.was_set = path.exists()

    def latched(self) -> bool:
        return self.path.exists()

    def set(self, why: str) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {why}\n")
            self.was_set = True
        except OSError as err:
            _log(f"cannot write the e-stop latch {self.path}: {err}")


def _close_quickly(frames) -> None:
    """Close the source without waiting long for a capture thread stuck in the driver (daemon)."""
    t = threading.Thread(target=frames.close, daemon=True)
    t.start()
    t.join(0.3)


class _StatusLine:
    """A live line on a terminal (redrawn), a plain line every 10 intervals elsewhere (journald)."""

    def __init__(self, out, interval_s: float):
        self.out = out
        self.interval = interval_s
        self.tty = hasattr(out, "isatty") and out.isatty()
        self.next = time.monotonic() + interval_s
        self.count = 0
        self._frames = 0
        self._t = time.monotonic()

    def maybe(self, loop, client, elapsed: float, stalled: bool) -> str | None:
        now = time.monotonic()
        if now < self.next:
            return None
        self.next = now + self.interval
        fps = (loop.frames_done - self._frames) / max(now - self._t, 1e-6)
        self._frames, self._t = loop.frames_done, now
        link = "e-stop" if client.estop_latched else ("up" if client.link_up else "DOWN")
        text = (f"{fps:4.1f} fps | frames {loop.frames_done} skipped {loop.frames_skipped} | stems {loop.stems_ok} | "
                f"targets sent {loop.targets_sent} acked {loop.targets_acked} | lag {loop.rate.lag_ms:.0f} ms | "
                f"link {link}" + (" | CAPTURE STALLED" if stalled else ""))
        self.count += 1
        if self.tty:
            self.out.write("\r" + text + "   ")
            self.out.flush()
        elif self.count % 10 == 1:
            self.out.write(f"[{elapsed:7.1f} s] {text}\n")
            self.out.flush()
        return text

    def end(self) -> None:
        if self.tty and self.count:
            self.out.write("\n")


def _summary_text(s: dict) -> str:
    lat = s["latency_ms"]
    stages = ", ".join(f"{k} {v['p50']}" for k, v in s["stage_ms"].items() if v["p50"] is not None)
    errors = ", ".join(f"{k} {v}" for k, v in s["errors"].items()) or "none"
    return (f"summary: {s['frames']} frames ({s['frames_skipped']} skipped) at {s['fps']} fps; latency p50 "
            f"{lat['p50']} / p95 {lat['p95']} / p99 {lat['p99']} ms; stage p50 ms: {stages}\n"
            f"         stems {s['stems']}, targets sent {s['targets_sent']}, acked {s['targets_acked']}, rejected "
            f"{s['targets_rejected']}, held back {s['targets_held_back']}; errors: {errors}\n"
            f"         stopped by {s['stopped_by']}; field log {s['fieldlog']}\n")


def _metrics(loop, client) -> dict:
    for _ in range(3):  # the loop appends to the windows meanwhile; a copy can race once
        try:
            s = loop.summary(1.0)
            break
        except RuntimeError:
            continue
    else:
        s = {"latency_ms": {"p95": None}}
    m = {"ys3am_frames_total": loop.frames_done, "ys3am_frames_skipped_total": loop.frames_skipped,
         "ys3am_stems_total": loop.stems_ok, "ys3am_targets_sent_total": loop.targets_sent,
         "ys3am_targets_acked_total": loop.targets_acked, "ys3am_targets_rejected_total": loop.targets_rejected,
         "ys3am_link_up": int(client.link_up), "ys3am_estop_latched": int(client.estop_latched),
         "ys3am_lag_ms": round(loop.rate.lag_ms, 3)}
    if s["latency_ms"]["p95"] is not None:
        m["ys3am_latency_p95_ms"] = s["latency_ms"]["p95"]
    for reason, n in loop.errors.items():
        m[f'ys3am_errors_total{{reason="{reason}"}}'] = n
    return m
