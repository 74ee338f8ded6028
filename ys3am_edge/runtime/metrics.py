"""Optional health metrics as Prometheus text on 127.0.0.1 (config run.metrics_port; off by default)."""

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
    def __init__(self, port: int, collect, host: str = "127.0.0.1"):
        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server API
                if self.path not in ("/metrics", "/"):
                    self.send_error(404)
                    return
                body = render(collect()).encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/plain; version=0.0.4")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer((host, port), Handler)
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, name="metrics", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
