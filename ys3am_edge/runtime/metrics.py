"""Optional health metrics as Prometheus text on 127.0.0.1 (config run.metrics_port; off by default).

A request computes nothing: the loop side calls `publish(metrics)` at most once per period (the
status interval), which renders the text once; a request only writes the newest rendered bytes.
Many clients polling cost the loop nothing beyond that one render per period (issue 11, item 5).
"""

from __future__ import annotations

import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def render(metrics: dict) -> str:
    lines = []
    for name, value in metrics.items():
        base = name.split("{", 1)[0]
        kind = "counter" if base.endswith("_total") else "gauge"
        if f"# TYPE {base} " not in "\n".join(lines):
            lines.append(f"# TYPE {base} {kind}")
        lines.append(f"{name} {value}")
    return "\n".join(lines) + "\n"


class MetricsServer:
    """Serves the last published snapshot. `collect()` is called by `publish_due()` on the caller's
    thread (the loop), never by a request."""

    def __init__(self, port: int, collect, host: str = "127.0.0.1", period_s: float = 1.0, clock=None):
        import time

        self._collect = collect
        self._clock = clock or time.monotonic
        self.period_s = period_s
        self._next = 0.0
        self.published = 0  # snapshots rendered (for the tests: requests must not add to it)
        self.requests = 0
        self._count_lock = threading.Lock()
        self._body = b""
        self.publish(collect())  # the first snapshot before the first request can come
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server API
                if self.path not in ("/metrics", "/"):
                    self.send_error(404)
                    return
                body = server._body  # one reference read: a finished snapshot, never a half-written one
                with server._count_lock:
                    server.requests += 1
                self.send_response(200)
                self.send_header("Content-Type", "text/plain; version=0.0.4")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer((host, port), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, name="metrics", daemon=True)
        self._thread.start()

    def publish(self, metrics: dict) -> None:
        self._body = render(metrics).encode()
        self.published += 1
        self._next = self._clock() + self.period_s

    def publish_due(self) -> bool:
        """Collect and publish if the period has passed (call from the loop); whether it did."""
        if self._clock() < self._next:
            return False
        self.publish(self._collect())
        return True

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
