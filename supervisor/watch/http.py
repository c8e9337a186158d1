"""The watch's HTTP server: the standard library's, on 127.0.0.1 only.

Routes: ``/`` the page (``page.html``: inline script and style, no external resource, so it
works offline), ``/view.json?steps_from=N&bus_from=M`` the model's view (the page polls
it). Each page is served with a fresh nonce in a Content-Security-Policy that allows only
its own inline script and style and requests to this server: even a string that slipped
past the page's text-only rendering could not run. A request whose Host header is not
this server's own address is refused (no DNS rebinding from another site).
"""
from __future__ import annotations

import json
import logging
import secrets
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Optional
from urllib.parse import parse_qs, urlsplit

from supervisor.runtime.record import jsonable
from supervisor.watch.model import WatchModel

log = logging.getLogger("clnet.watch")
HOST = "127.0.0.1"


def page_template() -> str:
    return resources.files("supervisor.watch").joinpath("page.html").read_text(encoding="utf-8")


class _Handler(BaseHTTPRequestHandler):
    server: "_Server"
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt: str, *args) -> None:  # quiet: stdout carries the URL only
        log.debug("http: " + fmt, *args)

    def _host_ok(self) -> bool:
        host = (self.headers.get("Host") or "").strip().lower()
        port = self.server.server_address[1]
        return host in {f"{HOST}:{port}", f"localhost:{port}"}

    def _send(self, code: int, body: bytes, ctype: str, extra: Optional[dict] = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        for name, value in (extra or {}).items():
            self.send_header(name, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._host_ok():
            self._send(403, b"forbidden: wrong Host\n", "text/plain; charset=utf-8")
            return
        url = urlsplit(self.path)
        if url.path in ("/", "/index.html"):
            nonce = secrets.token_urlsafe(18)
            body = self.server.template.replace("__NONCE__", nonce).encode("utf-8")
            csp = (f"default-src 'none'; script-src 'nonce-{nonce}'; style-src 'nonce-{nonce}'; "
                   "connect-src 'self'; img-src 'self'; base-uri 'none'; form-action 'none'; "
                   "frame-ancestors 'none'")
            self._send(200, body, "text/html; charset=utf-8",
                       {"Content-Security-Policy": csp, "X-Frame-Options": "DENY"})
        elif url.path == "/view.json":
            query = parse_qs(url.query)
            view = self.server.model.view(steps_from=_int_arg(query, "steps_from"),
                                          bus_from=_int_arg(query, "bus_from"))
            body = json.dumps(jsonable(view), allow_nan=False, separators=(",", ":")).encode("utf-8")
            self._send(200, body, "application/json")
        elif url.path == "/favicon.ico":
            self._send(204, b"", "image/x-icon")
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")


def _int_arg(query: dict, name: str) -> int:
    try:
        return max(0, int(query.get(name, ["0"])[0]))
    except ValueError:
        return 0


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = False

    def __init__(self, address, model: WatchModel, template: str):
        self.model = model
        self.template = template
        super().__init__(address, _Handler)


class WatchServer:
    """Serves ``model`` on http://127.0.0.1:``port``/ (0: a free port) in a thread."""

    def __init__(self, model: WatchModel, port: int = 0):
        self._httpd = _Server((HOST, int(port)), model, page_template())
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="clnet-watch-http", daemon=True)

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    def start(self) -> "WatchServer":
        self._thread.start()
        return self

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)
