"""`ys3am-edge run`: build everything from the config, run the loop, report, stop cleanly.

Start-up order matters to systemd: models are loaded and warmed up, the controller link is opened
and the camera source is started before READY=1. WATCHDOG=1 is sent only from the loop, only
while it advances and the capture thread is not stuck inside the driver, so a hung stage or camera
makes systemd restart the service. SIGTERM/SIGINT: the host heartbeat says
"stopping", tell the controller to stop, flush the field log, write the summary, exit 0.

Before anything opens, the safety interlock (`interlock.py`) decides whether this config may reach
a real controller; the e-stop (`estop.py`) is attached to the client before its thread starts, so
an e-stop the controller reports at start-up is latched too. The host heartbeat reports the loop's
real state (`host_state`): degraded while a step has not ended for `STUCK_AFTER_S` or the capture
stalled, stopping on shutdown.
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


STUCK_AFTER_S = 2.0  # the host heartbeat says "degraded" when one loop step has not ended for this long


def host_state(stopping: bool, since_step_end_s: float, capture_stalled: bool) -> str:
    """What the host heartbeat reports: stopping on shutdown, degraded while the loop is stuck or
    the camera stalled, else ok. Asked by the client's thread at every beat, so a stuck loop shows."""
    if stopping:
        return "stopping"
    if capture_stalled or since_step_end_s > STUCK_AFTER_S:
        return "degraded"
    return "ok"


def run(cfg: Config, duration_s: float | None = None, summary_json: Path | None = None, out=None) -> int:
    from firmware_bridge.client import ControllerClient
    from firmware_bridge.simulator import ControllerSimulator
    from firmware_bridge.transport import LinkError, open_link
    from ys3am_edge import config_rules
    from ys3am_edge.camera import LatestFrame, open_source
    from ys3am_edge.camera.base import CaptureDied, EndOfStream
    from ys3am_edge.errors import UserError
    from ys3am_edge.fieldlog import FieldLog
    from ys3am_edge.harvest.handeye import HandEye
    from ys3am_edge.perception.operating import effective_thresholds
    from ys3am_edge.runtime import build, interlock
    from ys3am_edge.runtime.bridge import client_settings, link_settings, simulator_settings, workspace
    from ys3am_edge.runtime.estop import Estop, latch_path
    from ys3am_edge.runtime.metrics import MetricsServer
    from ys3am_edge.runtime.notify import Notifier
    from ys3am_edge.runtime.perception import Perception

    config_rules.check(cfg)  # the same cross-field rules as `config check` (cfg may be built in code)
    decision = interlock.decide(cfg)  # before anything opens: may this config reach a real arm at all?
    out = out or sys.stdout
    duration_s = cfg.run.duration_s if duration_s is None else duration_s
    HandEye.from_config(cfg.hand_eye)  # both checked before anything opens (the loop's builder makes them)
    workspace(cfg.bridge)
    estop = Estop(latch_path(cfg), log=_log)
    notifier = Notifier()
    stop = _Stop()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    root = Path(cfg.run.log_dir or Path(cfg.run.output_dir) / "fieldlog")
    # The source first: the simulated camera renders its pool now (the slow part of start-up, on
    # worker processes from a forkserver), before the field log, the models and the link start.
    notifier.status("starting camera")
    try:
        source = open_source(cfg)
    except BaseException:
        _restore(previous)
        raise
    try:
        # a full disk is no error here: the log runs paused (and says so) until space returns
        flog = FieldLog(root, cfg.run.log_images, cfg.run.log_images_every, cfg.run.log_max_mb,
                        cfg.run.log_keep_gb, log=_log, color_format=cfg.run.log_color)
    except OSError as err:
        source.close()
        _restore(previous)
        raise UserError(f"field log {root}: cannot create ({err})") from None
    source.log = lambda m: (_log(m), flog.record("event", kind="camera", detail=m))
    sim = client = frames = metrics = loop = None
    t_start = time.monotonic()
    try:
        notifier.status("loading models")
        perception = Perception.from_config(cfg.models)
        cards = {"detector": perception.detector.session.card, "segmenter": perception.segmenter.session.card}
        flog.write_json("run.json", {"version": __version__, "config": render_toml(cfg, comments=False),
                                     "models": cards, "interlock": decision.line(), "start_wall": time.time(),
                                     "thresholds": effective_thresholds(cfg.models, cfg.harvest, perception.card)})
        flog.record("event", kind="interlock", detail=decision.line())
        ls = link_settings(cfg.bridge)
        try:
            client_link = open_link(ls)
        except LinkError as err:
            raise UserError(str(err)) from None
        client = ControllerClient(client_link, client_settings(cfg.bridge),
                                  on_event=lambda k, d: (flog.record("event", kind=k, detail=d),
                                                         _log(_event_line(k, d))))
        try:
            # a simulated controller on a shared bus: nobody else may be there (listened to before it
            # starts), and a controller that joins later stops every target (watched while it runs)
            interlock.check_bus_is_private(client_link, decision)
            if cfg.bridge.simulate_controller:
                sim_link = interlock.watch_for_other_controllers(decision, open_link(ls), client)
                sim = ControllerSimulator(sim_link, simulator_settings(cfg.bridge)).start()
        except LinkError as err:
            client_link.close()
            raise UserError(str(err)) from None
        except BaseException:
            client_link.close()
            raise
        estop.attach(client)  # before the client's thread starts: an e-stop at start-up is latched too

        def health() -> str:
            if loop is None:  # starting up: nothing stuck yet
                return "stopping" if stop.event.is_set() else "ok"
            stalled = isinstance(frames, LatestFrame) and frames.stalled_s > stall_limit
            return host_state(stop.event.is_set(), time.monotonic() - loop.last_step_end, stalled)

        stall_limit = max(5.0, 3.0 * cfg.camera.frame_timeout_s)
        client.health = health
        client.link.add_tap(lambda d, f: flog.record("bus", dir=d, id=f.arbitration_id, data=f.data.hex(),
                                                     error=f.is_error))
        client.start()
        for _ in range(20):  # up to 2 s for the controller's first status, but SIGTERM still counts
            if stop.event.is_set() or client.wait_link_up(0.1):
                break
        frames = LatestFrame(source) if source.realtime else source
        build.freeze_start_up()
        loop = build.harvest_loop(cfg, frames, perception, client, flog, log=_log,
                                  source=(decision.source, decision.source_kind))
        if cfg.run.metrics_port:
            try:
                metrics = MetricsServer(cfg.run.metrics_port, lambda: _metrics(loop, client),
                                        period_s=cfg.run.status_interval_s)
            except OSError as err:
                raise UserError(f"run.metrics_port {cfg.run.metrics_port}: cannot listen on 127.0.0.1 "
                                f"({err.strerror or err})") from None
        t_start = time.monotonic()
        loop.stats.restart_clock()
        notifier.ready(f"running: source {cfg.camera.source}, link {'up' if client.link_up else 'down'}")
        _log(f"running ({decision.line()}; controller link {'up' if client.link_up else 'down'}"
             f"{', E-STOP LATCHED' if client.estop_latched else ''}; field log {flog.dir})")
        status = _StatusLine(out, cfg.run.status_interval_s)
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
            if estop.poll():
                client.resume()  # the operator removed the latch file: `ys3am-edge bridge resume`
            stalled = isinstance(frames, LatestFrame) and frames.stalled_s > stall_limit
            if not stalled:
                notifier.watchdog()
            text = status.maybe(loop, client, time.monotonic() - t_start, stalled, flog.state)
            if text:
                notifier.status(text)
            if metrics is not None:
                metrics.publish_due()  # here, once per period: requests only send the last snapshot
        elapsed = time.monotonic() - t_start
        client.stopping()  # the heartbeat says so at once
        status.end()
        notifier.stopping()
        summary = loop.summary(elapsed)
        summary["stopped_by"] = stop.why or ("end of recording" if ended else "duration")
        summary["interlock"] = decision.line()
        summary["interlock_refused"] = client.refused  # a refusal while running: why (None: none)
        if client.refused is not None:
            exit_code = exit_code or 1  # a run the interlock stopped is not a success
        summary["estop_latched"] = estop.latched
        summary["source"] = source.stats.to_json()
        integrity = getattr(source, "integrity", None)  # a recording: what played against what it holds
        if integrity is not None:
            summary["recording"] = integrity.to_json()
            summary["errors"].update(integrity.problems())
            _log(f"recording {source.path}: {integrity.line()}")
            if integrity.damaged:
                exit_code = exit_code or 1  # a replay that did not play its file is not a success
        summary["fieldlog"] = str(flog.dir)
    except BaseException:
        flog.close()
        raise
    finally:
        if loop is not None:
            loop.close()  # the perception worker and the target sender: nothing more goes out from here
        if client is not None:
            try:
                client.stopping()
                client.stop()  # the arm must not go on cutting for a process that is going away
            except Exception:  # noqa: BLE001
                pass
            client.close()
        if sim is not None:
            sim.close()
        if frames is not None:
            _close_quickly(frames)
        elif source is not None:
            _close_quickly(source)
        if metrics is not None:
            metrics.close()
        _restore(previous)
    summary["link"] = dict(client.counters)  # the client's thread has stopped: a stable copy
    summary["errors"].update(flog.problems())  # a paused or lossy log is an error the summary names
    flog.record("summary", **summary)
    flog.close()
    summary["errors"].update(flog.problems())  # and what closing it found
    summary["fieldlog_dropped"] = flog.dropped
    summary["fieldlog_status"] = flog.status()
    out.write(_summary_text(summary))  # first: an unwritable --summary-json must not lose it
    out.flush()
    if summary_json is not None:
        try:
            Path(summary_json).parent.mkdir(parents=True, exist_ok=True)
            Path(summary_json).write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as err:
            raise UserError(f"--summary-json {summary_json}: cannot write it ({err.strerror or err})") from None
    return exit_code


def _event_line(kind: str, detail: str) -> str:
    """The log line of a link event; a safety refusal while running says so first."""
    return f"safety interlock: {detail}" if kind == "interlock_refused" else f"controller link: {kind}: {detail}"


def _restore(previous: dict) -> None:
    for s, h in previous.items():
        signal.signal(s, h)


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

    def maybe(self, loop, client, elapsed: float, stalled: bool, log_state: str = "writing") -> str | None:
        now = time.monotonic()
        if now < self.next:
            return None
        self.next = now + self.interval
        snap = loop.stats.snapshot(windows=False)
        frames = snap.counts["frames"]
        fps = (frames - self._frames) / max(now - self._t, 1e-6)
        self._frames, self._t = frames, now
        link = ("REFUSED" if client.refused else "e-stop" if client.estop_latched
                else "up" if client.link_up else "DOWN")
        log = {"paused": " | FIELD LOG PAUSED", "images_paused": " | field log: images paused"}.get(log_state, "")
        text = snap.status_text(fps) + f" | link {link}" + (" | CAPTURE STALLED" if stalled else "") + log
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
    """The metrics snapshot: the loop's one stats snapshot under its names, plus the link's state.
    Called on the loop's thread, once per period (MetricsServer.publish_due)."""
    m = loop.stats.snapshot(windows=False).to_metrics()
    m["ys3am_link_up"] = int(client.link_up)
    m["ys3am_estop_latched"] = int(client.estop_latched)
    return m
