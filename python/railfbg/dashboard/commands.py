"""``railfbg dashboard`` and the ``--http`` options shared with ``railfbg collect``."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import Any

TOKEN_ENV = "RAILFBG_DASHBOARD_TOKEN"


def add_http_args(p: argparse.ArgumentParser, default: str | None) -> None:
    """The web server's options; ``default`` None means "no web server unless --http"."""
    g = p.add_argument_group("dashboard (web)")
    g.add_argument(
        "--http",
        metavar="HOST:PORT",
        default=default,
        help="serve the dashboard here (loopback unless a host is given; port 0: any free one)"
        + ("" if default is None else " (default: %(default)s)"),
    )
    g.add_argument(
        "--http-token-file",
        metavar="FILE",
        help=f"bearer token required to mark sites (first line of FILE; or ${TOKEN_ENV})",
    )
    g.add_argument(
        "--http-basic-auth-file",
        metavar="FILE",
        help="user:password (first line of FILE) required to mark sites, HTTP basic",
    )
    g.add_argument(
        "--http-allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="extra Host name accepted while bound to loopback (e.g. behind a reverse proxy)",
    )
    g.add_argument("--http-access-log", action="store_true", help="log every request on stderr")


def _first_line(path: str, what: str) -> str:
    from railfbg.errors import CommandError

    try:
        with open(path, encoding="utf-8") as f:
            line = f.readline().strip()
    except OSError as exc:
        raise CommandError(f"{what} {path}: {exc.strerror}") from None
    if not line:
        raise CommandError(f"{what} {path} is empty")
    return line


def server_from_args(args: argparse.Namespace, db_path: str, site_radius_m: float) -> Any:
    """Build (not start) the :class:`DashboardServer` the options describe; CommandError if bad."""
    from railfbg.dashboard.server import DashboardConfig, DashboardServer, parse_http_address
    from railfbg.errors import CommandError

    try:
        host, port = parse_http_address(args.http)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    token = os.environ.get(TOKEN_ENV) or None
    if args.http_token_file:
        token = _first_line(args.http_token_file, "token file")
    basic = None
    if args.http_basic_auth_file:
        user, sep, pw = _first_line(args.http_basic_auth_file, "basic auth file").partition(":")
        if not sep or not user or not pw:
            raise CommandError(f"basic auth file {args.http_basic_auth_file}: want user:password")
        basic = (user, pw)
    cfg = DashboardConfig(
        db_path=db_path,
        host=host,
        port=port,
        token=token,
        basic=basic,
        site_radius_m=site_radius_m,
        allowed_hosts=[h.lower() for h in args.http_allow_host],
        access_log=args.http_access_log,
        insecure=bool(getattr(args, "insecure", False)),
    )
    try:
        server = DashboardServer(cfg)
    except (OSError, ValueError) as exc:
        raise CommandError(f"dashboard: {exc}") from None
    auth = {
        "basic": "basic",
        "bearer": "bearer token",
        "open": "NONE (--insecure: anyone who reaches it may mark)",
        "disabled": "disabled (no token; give --http-token-file or --insecure)",
    }[server.marking]
    print(
        f"railfbg dashboard: serving {server.url} (db {db_path}, marking: {auth})",
        file=sys.stderr,
        flush=True,
    )
    if not server.loopback and not server.auth_required:
        print(
            f"railfbg dashboard: warning: listening on {host}, not loopback, and anyone who "
            "reaches it can mark sites: give --http-token-file or --http-basic-auth-file",
            file=sys.stderr,
            flush=True,
        )
    return server


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``dashboard`` to the ``railfbg`` parser."""
    p = sub.add_parser(
        "dashboard",
        help="wayside: web page and JSON API over a collector's alert store",
        description=(
            "Serve the alerts and sites stored by `railfbg collect --db FILE` as a web page "
            "(live list, sites along the line, plots, marking) and a JSON API described at "
            "/api/openapi.json. Binds to loopback unless told otherwise. See docs/dashboard.md."
        ),
    )
    p.add_argument("--db", required=True, help="SQLite file written by railfbg collect")
    p.add_argument("--site-radius-m", type=float, default=5.0, help="site grouping distance (m)")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow marking without credentials (default: marking needs a token or basic auth)",
    )
    add_http_args(p, default="127.0.0.1:8080")
    p.set_defaults(handler=cmd_dashboard)


def extend(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``railfbg collect --http``: the collector serves the dashboard too. Added from here (see
    railfbg.cli's EXTENSIONS) because the dependency runs dashboard -> alerts, never back:
    alerts runs on the car."""
    collect = sub.choices.get("collect")
    if collect is not None:
        add_http_args(collect, default=None)
        collect.set_defaults(web_server=server_from_args)


def cmd_dashboard(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM."""
    server = server_from_args(args, args.db, args.site_radius_m)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        server.close()
    return 0
