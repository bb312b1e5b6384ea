"""The studio's local web server: the standard library's ThreadingHTTPServer around
facegen.studio.api.handle.

Bound to 127.0.0.1 by default. The API opens and writes recipe files on this machine, so a
request whose Host header names another host is refused (a web page elsewhere cannot reach
the API by DNS rebinding), and a POST must say ``Content-Type: application/json`` (a page of
another origin cannot send that without a CORS preflight, which this server never grants).
"""

from __future__ import annotations

import errno
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

from ..core.errors import BadInputError
from .api import MAX_BODY_BYTES, Response, handle, json_response
from .session import Session

LOCAL_NAMES = ("127.0.0.1", "localhost", "[::1]")


class StudioServer(ThreadingHTTPServer):
    daemon_threads = True  # a hung browser connection does not keep the process alive
    session: Session
    quiet: bool = True

    @property
    def url(self) -> str:
        host, port = str(self.server_address[0]), self.server_address[1]
        return f"http://{host}:{port}/"


def _handler(server_host: str):
    class Handler(BaseHTTPRequestHandler):
        server: StudioServer
        protocol_version = "HTTP/1.1"  # keep-alive: a drag's request reuses the page's connection
        disable_nagle_algorithm = True  # TCP_NODELAY: a frame's last segment goes out without waiting for an ACK

        def _allowed_host(self) -> bool:
            if server_host not in LOCAL_NAMES + ("::1",):
                return True  # --host given: the user chose to serve other machines
            host = self.headers.get("Host") or ""
            name = host[: host.find("]") + 1] if host.startswith("[") else host.split(":")[0]
            return name in LOCAL_NAMES

        def _send(self, r: Response, server_ms: float | None = None) -> None:
            self.send_response(r.status)
            self.send_header("Content-Type", r.content_type)
            self.send_header("Content-Length", str(len(r.body)))
            if server_ms is not None:  # the page records it beside its own times (studio.js)
                self.send_header("Server-Timing", f"app;dur={server_ms:.2f}")
            for k, v in r.headers.items():
                self.send_header(k, v)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(r.body)

        def _serve(self, method: str) -> None:
            try:
                if not self._allowed_host():
                    self._send(json_response({"error": "this server answers only requests to localhost",
                                              "kind": "bad_input"}, 403))
                    return
                body = b""
                if method == "POST":
                    try:
                        length = int(self.headers.get("Content-Length") or 0)
                    except ValueError:
                        length = -1
                    if length < 0 or length > MAX_BODY_BYTES:
                        self.close_connection = True  # the body is not read: the connection cannot be reused
                        self._send(json_response({"error": f"a request body is at most {MAX_BODY_BYTES} bytes",
                                                  "kind": "bad_input"}, 413))
                        return
                    body = self.rfile.read(length)
                    if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
                        self._send(json_response({"error": "send the body as Content-Type: application/json",
                                                  "kind": "bad_input"}, 415))
                        return
                start = time.perf_counter()
                answer = handle(self.server.session, method, urlsplit(self.path).path, body)
                self._send(answer, (time.perf_counter() - start) * 1000)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the page went away mid-answer
            except Exception as e:  # a bug must not stop the server: say it, keep serving
                print(f"facegen studio: internal error on {method} {self.path}: {e!r}", file=sys.stderr)
                try:
                    self._send(json_response({"error": f"internal error: {e!r}", "kind": "internal"}, 500))
                except OSError:
                    pass

        def do_GET(self):  # noqa: N802 (http.server's names)
            self._serve("GET")

        def do_HEAD(self):  # noqa: N802
            self._serve("GET")

        def do_POST(self):  # noqa: N802
            self._serve("POST")

        def log_message(self, format, *args):  # noqa: A002 (the base class's signature)
            if not self.server.quiet:
                super().log_message(format, *args)

    return Handler


def make_server(session: Session | None, host: str = "127.0.0.1", port: int = 8765, *,
                quiet: bool = True) -> StudioServer:
    """Bind the server (port 0: a free port); BadInputError when the port is taken. A server
    bound without a session (to refuse a taken port before the model loads) gets its
    ``session`` before it serves."""
    try:
        server = StudioServer((host, port), _handler(host))
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise BadInputError(f"port {port} on {host} is in use (another studio?); choose another with --port",
                                key="--port") from None
        raise BadInputError(f"cannot listen on {host}:{port} ({e.strerror or e})", key="--host") from None
    if session is not None:
        server.session = session
    server.quiet = quiet
    return server


def serve_in_thread(server: StudioServer) -> threading.Thread:
    """Serve in a daemon thread (tests, the benchmark); stop with server.shutdown()."""
    thread = threading.Thread(target=server.serve_forever, name="facegen-studio", daemon=True)
    thread.start()
    return thread

