"""The dashboard's HTTP server: standard library only (``http.server.ThreadingHTTPServer``).

The wayside server is a small box beside the track; what runs there should need nothing beyond
the railfbg wheel, so there is no framework: one thread per connection, routes in a table, the
page's three static files served from memory, JSON everywhere else.

Safe by default:

- binds to 127.0.0.1 unless told otherwise; bound to loopback, a request whose ``Host`` is not a
  loopback name is refused (403), which stops DNS-rebinding pages from reading the API;
- marking a site requires a bearer token and/or HTTP basic credentials (compared in constant
  time); with neither configured marking is refused (403) unless the server was started
  ``insecure`` (then anyone who reaches it may mark); a POST must be ``application/json`` and, if the browser says where it comes from
  (``Origin``), come from this server: a form on another site cannot mark anything;
- every response carries ``X-Content-Type-Options: nosniff`` and a Content-Security-Policy that
  allows only this server's own script and style, so even a value that slipped through as markup
  could not run; the page itself writes store values with ``textContent`` only.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import hmac
import json
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from railfbg.dashboard import api
from railfbg.dashboard.address import is_loopback, parse_http_address
from railfbg.dashboard.feed import ChangeFeed
from railfbg.dashboard.view import FleetView

__all__ = ["DashboardConfig", "DashboardServer", "is_loopback", "parse_http_address"]

STATIC_DIR = Path(__file__).parent / "static"
_STATIC_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
# Page routes all get the one HTML shell; the script renders what the path names.
_PAGES = ("", "sites", "labels", "alerts")
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
_LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1"}


@dataclass
class DashboardConfig:
    """Where to serve what. ``token``/``basic`` (user, password): required to mark sites;
    with neither, marking is disabled unless ``insecure`` (then open to anyone).

    ``poll_s`` is how often the change feed looks at the store (s); ``sse_max_s`` how long one
    event stream lasts before the browser reconnects (bounds the threads a forgotten tab holds).
    """

    db_path: str | Path
    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = None
    basic: tuple[str, str] | None = None
    site_radius_m: float = 5.0
    allowed_hosts: list[str] = field(default_factory=list)
    poll_s: float = 0.5
    sse_max_s: float = 300.0
    max_streams: int = 32
    access_log: bool = False
    insecure: bool = False


class DashboardServer:
    """The HTTP server over a :class:`FleetView`; :meth:`start` runs it on a thread."""

    def __init__(self, config: DashboardConfig) -> None:
        self.config = config
        self.view = FleetView(config.db_path, site_radius_m=config.site_radius_m)
        self.static = {
            p.name: (_STATIC_TYPES[p.suffix], p.read_bytes())
            for p in sorted(STATIC_DIR.iterdir())
            if p.suffix in _STATIC_TYPES
        }
        self.feed = ChangeFeed(self.view, config.poll_s)
        self.streams = 0
        self.streams_lock = threading.Lock()
        handler = type("Handler", (_Handler,), {"app": self})
        try:
            self.httpd = ThreadingHTTPServer((config.host, config.port), handler)
        except OSError:
            self.feed.stop()
            self.view.close()
            raise
        self.httpd.daemon_threads = True
        self.loopback = is_loopback(config.host)
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The port actually bound (useful with port 0)."""
        return int(self.httpd.server_address[1])

    @property
    def url(self) -> str:
        """Base URL of the dashboard."""
        host = self.config.host
        return f"http://{'[' + host + ']' if ':' in host else host}:{self.port}/"

    @property
    def has_credentials(self) -> bool:
        """Whether a token or basic credentials are configured."""
        return self.config.token is not None or self.config.basic is not None

    @property
    def auth_required(self) -> bool:
        """Whether marking needs credentials (always, unless started ``insecure`` without any)."""
        return self.has_credentials or not self.config.insecure

    @property
    def marking(self) -> str:
        """How marking is guarded: "basic", "bearer", "open" (insecure) or "disabled"."""
        if self.config.basic is not None:
            return "basic"
        if self.config.token is not None:
            return "bearer"
        return "open" if self.config.insecure else "disabled"

    def start(self) -> DashboardServer:
        """Serve on a daemon thread; returns self."""
        self._thread = threading.Thread(
            target=self.httpd.serve_forever,
            kwargs={"poll_interval": 0.1},  # how soon close() is noticed
            name="railfbg-dashboard",
            daemon=True,
        )
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Serve on this thread until :meth:`close` is called from another."""
        self.httpd.serve_forever()

    def close(self) -> None:
        """Stop serving, end the event streams, close the database connections."""
        self.feed.stop()
        self.httpd.shutdown()
        self.httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.view.close()

    def __enter__(self) -> DashboardServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def authorized(self, header: str | None) -> bool:
        """Whether an ``Authorization`` header grants marking."""
        if not self.has_credentials:
            return self.config.insecure
        if not header:
            return False
        scheme, _, cred = header.partition(" ")
        cred = cred.strip()
        token, basic = self.config.token, self.config.basic
        if scheme.lower() == "bearer" and token is not None:
            return hmac.compare_digest(cred.encode(), token.encode())
        if scheme.lower() == "basic" and basic is not None:
            try:
                user, _, pw = base64.b64decode(cred, validate=True).decode().partition(":")
            except (binascii.Error, UnicodeDecodeError):
                return False
            # Both compared, always: no early exit that would tell which one was wrong.
            ok_user = hmac.compare_digest(user.encode(), basic[0].encode())
            ok_pw = hmac.compare_digest(pw.encode(), basic[1].encode())
            return ok_user and ok_pw
        return False


_Route = Callable[["_Handler", list[str], dict[str, list[str]]], None]


class _Handler(BaseHTTPRequestHandler):
    app: DashboardServer
    protocol_version = "HTTP/1.1"
    server_version = "railfbg-dashboard"
    # A client that opens a connection and sends nothing must not hold a thread for ever.
    timeout = 30

    # -- plumbing ------------------------------------------------------------------------------

    def setup(self) -> None:
        super().setup()
        # Headers and body go out as separate writes; without NODELAY, Nagle's algorithm holds
        # the body back until the client's delayed ACK (~40 ms per keep-alive request).
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def version_string(self) -> str:
        return self.server_version  # no Python version: nothing for a scanner to match

    def log_message(self, format: str, *args: Any) -> None:
        if self.app.config.access_log:
            sys.stderr.write(f"railfbg dashboard: {self.address_string()} {format % args}\n")

    def _headers(self, status: int, ctype: str, length: int | None, extra: dict[str, str]) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        if length is not None:
            self.send_header("Content-Length", str(length))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", _CSP)
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("X-Frame-Options", "DENY")
        for k, v in extra.items():
            self.send_header(k, v)
        self.end_headers()

    def send_bytes(
        self, status: int, ctype: str, body: bytes, extra: dict[str, str] | None = None
    ) -> None:
        headers = {"Cache-Control": "no-store"}
        headers.update(extra or {})
        self._headers(status, ctype, len(body), headers)
        if self.command != "HEAD":
            self.wfile.write(body)

    def send_json(self, status: int, doc: Any, extra: dict[str, str] | None = None) -> None:
        body = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
        self.send_bytes(status, "application/json", body, extra)

    def send_error_json(
        self, status: int, message: str, extra: dict[str, str] | None = None
    ) -> None:
        self.send_json(status, {"error": {"status": status, "message": message}}, extra)

    def _split(self) -> tuple[list[str], dict[str, list[str]]]:
        parts = urlsplit(self.path)
        # Split before unquoting: an alert id may contain an encoded "/".
        segs = [unquote(s, errors="strict") for s in parts.path.split("/")[1:]]
        if segs and segs[-1] == "" and len(segs) > 1:
            segs.pop()
        params = parse_qs(
            parts.query, keep_blank_values=True, strict_parsing=False, errors="strict"
        )
        return segs, params

    def _host_ok(self) -> bool:
        if not self.app.loopback:
            return True
        host = self.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if host.startswith("["):
            name = host[1 : host.find("]")]
        name = name.lower()
        return name in _LOOPBACK_NAMES or name in self.app.config.allowed_hosts or is_loopback(name)

    def _dispatch(self, method: str) -> None:
        # One handler object serves every request of a keep-alive connection.
        self._body_read = False
        try:
            if not self._host_ok():
                raise api.ApiError(403, "Host header is not a loopback name (DNS rebinding?)")
            try:
                segs, params = self._split()
            except UnicodeDecodeError:
                raise api.ApiError(400, "the URL is not valid UTF-8 once decoded") from None
            route, args = self._route(method, segs)
            route(self, args, params)
            self._drain()
        except api.ApiError as exc:
            self._drain()
            extra = {"WWW-Authenticate": self._challenge()} if exc.status == 401 else None
            self.send_error_json(exc.status, exc.message, extra)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        except Exception:
            traceback.print_exc(file=sys.stderr)
            self.close_connection = True
            with contextlib.suppress(OSError):
                self.send_error_json(500, "internal error (see the server's log)")

    def _drain(self) -> None:
        # A request body nobody read would be parsed as the next request on this connection:
        # read it (small) or close the connection after this response (large or unparsable).
        if self._body_read:
            return
        n = self._content_length(strict=False)
        if n > api.MAX_BODY_BYTES:
            self.close_connection = True
        elif n:
            self.rfile.read(n)
        self._body_read = True

    def _content_length(self, strict: bool = True) -> int:
        raw = self.headers.get("Content-Length")
        if raw is None:
            return 0
        if not raw.isdigit():
            if strict:
                raise api.ApiError(400, "Content-Length is not a number")
            self.close_connection = True
            return 0
        return int(raw)

    def _challenge(self) -> str:
        if self.app.config.basic is not None:
            return 'Basic realm="railfbg dashboard", charset="UTF-8"'
        return 'Bearer realm="railfbg dashboard"'

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_HEAD(self) -> None:
        if urlsplit(self.path).path == "/api/events":
            self._dispatch("HEAD")  # a stream has no head: 405
        else:
            self._dispatch("GET")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_PUT(self) -> None:
        self._dispatch("PUT")

    def do_DELETE(self) -> None:
        self._dispatch("DELETE")

    # -- routes --------------------------------------------------------------------------------

    def _route(self, method: str, segs: list[str]) -> tuple[_Route, list[str]]:
        get: _Route | None = None
        post: _Route | None = None
        args: list[str] = []
        n = len(segs)
        if n >= 5 and segs[0] == "api" and segs[1] in ("alerts", "sites"):
            # /api/alerts/{fleet}/{vehicle}/{id}[...]: the key's three parts as one argument,
            # the same ref an encoded single segment (fleet%2Fvehicle%2Fid) gives.
            segs = [segs[0], segs[1], "/".join(segs[2:5]), *segs[5:]]
            n = len(segs)
        if (n == 1 and segs[0] in _PAGES) or (n in (2, 4) and segs[0] == "alerts"):
            get = _Handler.page
        elif n == 2 and segs[0] == "static":
            get, args = _Handler.static_file, [segs[1]]
        elif n >= 2 and segs[0] == "api":
            name = segs[1]
            if n == 2 and name in _API_GET:
                get = _API_GET[name]
            elif n == 3 and name == "labels" and segs[2] == "export":
                get = _Handler.labels_export
            elif n == 3 and name == "alerts":
                get, args = _Handler.alert, [segs[2]]
            elif n == 3 and name == "sites":
                get, args = _Handler.site, [segs[2]]
            elif n == 4 and name == "sites" and segs[3] == "label":
                post, args = _Handler.label_site, [segs[2]]
        chosen = get if method == "GET" else post if method == "POST" else None
        if chosen is None:
            if get is None and post is None:
                raise api.ApiError(404, f"no such page or endpoint: {urlsplit(self.path).path}")
            raise api.ApiError(405, f"{method} is not allowed on {urlsplit(self.path).path}")
        return chosen, args

    def page(self, args: list[str], params: dict[str, list[str]]) -> None:
        ctype, body = self.app.static["index.html"]
        self.send_bytes(200, ctype, body, {"Cache-Control": "no-cache"})

    def static_file(self, args: list[str], params: dict[str, list[str]]) -> None:
        found = self.app.static.get(args[0])
        if found is None or args[0] == "index.html":
            raise api.ApiError(404, f"no static file {args[0]!r}")
        self.send_bytes(200, found[0], found[1], {"Cache-Control": "no-cache"})

    def health(self, args: list[str], params: dict[str, list[str]]) -> None:
        api._only(params, set())
        seq, count, label_n, maps = self.app.view.version()
        self.send_json(
            200,
            {
                "ok": True,
                "alerts": count,
                "seq": seq,
                "labels": label_n,
                "maps": dict(maps),
                "auth_required": self.app.auth_required,
                "marking": self.app.marking,
                "auth_scheme": "basic"
                if self.app.config.basic is not None
                else "bearer"
                if self.app.config.token is not None
                else None,
                "time_ns": time.time_ns(),
            },
        )

    def alerts(self, args: list[str], params: dict[str, list[str]]) -> None:
        self.send_json(200, api.list_alerts(self.app.view.snapshot(), params))

    def alert(self, args: list[str], params: dict[str, list[str]]) -> None:
        api._only(params, set())
        self.send_json(200, api.get_alert(self.app.view, args[0]))

    def sites(self, args: list[str], params: dict[str, list[str]]) -> None:
        self.send_json(200, api.list_sites(self.app.view.snapshot(), params))

    def site(self, args: list[str], params: dict[str, list[str]]) -> None:
        api._only(params, set())
        self.send_json(200, api.get_site(self.app.view.snapshot(), args[0]))

    def features(self, args: list[str], params: dict[str, list[str]]) -> None:
        self.send_json(200, api.list_features(self.app.view.snapshot(), params))

    def labels(self, args: list[str], params: dict[str, list[str]]) -> None:
        self.send_json(200, api.list_labels(self.app.view, params))

    def labels_export(self, args: list[str], params: dict[str, list[str]]) -> None:
        ctype, body, name = api.export_labels(self.app.view.snapshot(), params)
        self.send_bytes(200, ctype, body, {"Content-Disposition": f'attachment; filename="{name}"'})

    def openapi(self, args: list[str], params: dict[str, list[str]]) -> None:
        from railfbg.dashboard.openapi import openapi_document

        self.send_json(200, openapi_document())

    def label_site(self, args: list[str], params: dict[str, list[str]]) -> None:
        api._only(params, set())
        if self.app.marking == "disabled":
            raise api.ApiError(
                403,
                "marking is disabled: start the dashboard with --http-token-file, "
                "--http-basic-auth-file or --insecure",
            )
        if not self.app.authorized(self.headers.get("Authorization")):
            raise api.ApiError(401, "marking a site needs credentials (bearer token or basic)")
        origin = self.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc != self.headers.get("Host", ""):
            raise api.ApiError(403, f"cross-origin POST from {origin!r} refused")
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise api.ApiError(415, "POST a JSON object with Content-Type: application/json")
        n = self._content_length()
        if n > api.MAX_BODY_BYTES:
            self.close_connection = True
            raise api.ApiError(413, f"body of {n} bytes > {api.MAX_BODY_BYTES}")
        body = self.rfile.read(n)
        self._body_read = True
        self.send_json(201, api.post_label(self.app.view, args[0], body))

    def events(self, args: list[str], params: dict[str, list[str]]) -> None:
        """Server-sent events: ``change`` with the store's version whenever it changes."""
        api._only(params, set())
        app = self.app
        with app.streams_lock:
            if app.streams >= app.config.max_streams:
                raise api.ApiError(
                    503, "too many event streams open; the page falls back to polling"
                )
            app.streams += 1
        try:
            self.close_connection = True
            self._headers(
                200,
                "text/event-stream; charset=utf-8",
                None,
                {"Cache-Control": "no-store", "Connection": "close"},
            )
            feed = app.feed
            end = time.monotonic() + app.config.sse_max_s

            def send(counter: int) -> None:
                seq, count, label_n, maps = feed.version
                data = json.dumps(
                    {
                        "seq": seq,
                        "alerts": count,
                        "labels": label_n,
                        "maps": dict(maps),
                        "n": counter,
                    }
                )
                self.wfile.write(f"retry: 2000\nevent: change\ndata: {data}\n\n".encode())
                self.wfile.flush()

            with feed.cond:
                seen = feed.counter
            send(seen)
            while not feed.stopping.is_set() and time.monotonic() < end:
                now = feed.wait_change(seen, timeout_s=15)
                if now != seen:
                    seen = now
                    send(seen)
                else:
                    self.wfile.write(b": keep-alive\n\n")  # proxies close idle streams
                    self.wfile.flush()
        finally:
            with app.streams_lock:
                app.streams -= 1


_API_GET: dict[str, _Route] = {
    "health": _Handler.health,
    "alerts": _Handler.alerts,
    "sites": _Handler.sites,
    "features": _Handler.features,
    "labels": _Handler.labels,
    "events": _Handler.events,
    "openapi.json": _Handler.openapi,
}
