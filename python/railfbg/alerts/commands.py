"""``railfbg`` subcommands of the alerts part: ``collect`` (the wayside) and ``alerts`` (listing)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
from dataclasses import asdict
from typing import Any

DEFAULT_COLLECT_LISTEN = "tcp/127.0.0.1:7447"


def add_link_args(p: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """zenoh session options shared by the commands (passed through to zenoh's config). With
    ``--zenoh-config`` the file is the base and only the options given override it."""
    g = p.add_argument_group(
        "zenoh",
        "A --zenoh-config file is the base; the options below override only what they name. "
        "RUST_LOG=info (or debug) shows zenoh's own log.",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help=f"default: the config file's, else {default_mode}",
    )
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT")
    g.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config file")
    p.set_defaults(zenoh_default_mode=default_mode)
    g.add_argument("--user", help="zenoh user/password authentication: user")
    g.add_argument("--password", help="zenoh user/password authentication: password")
    g.add_argument(
        "--auth-dictionary", metavar="FILE", help="user:password lines accepted from others"
    )
    g.add_argument("--tls-root-ca", metavar="FILE")
    g.add_argument("--tls-cert", metavar="FILE")
    g.add_argument("--tls-key", metavar="FILE")
    g.add_argument(
        "--multicast-scouting",
        action="store_const",
        const=True,
        default=None,
        help="find peers by multicast (default: the config file's, else off)",
    )


def link_from_args(args: argparse.Namespace) -> Any:
    """Build a LinkConfig from :func:`add_link_args` options."""
    from railfbg.alerts.link import LinkConfig

    mode = args.mode
    if mode is None and args.zenoh_config is None:
        mode = args.zenoh_default_mode
    return LinkConfig(
        mode=mode,
        connect=list(args.connect) if args.connect else None,
        listen=list(args.listen) if args.listen else None,
        config_file=args.zenoh_config,
        user=args.user,
        password=args.password,
        dictionary_file=args.auth_dictionary,
        tls_root_ca=args.tls_root_ca,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        multicast_scouting=args.multicast_scouting,
    )


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``collect`` and ``alerts`` to the ``railfbg`` parser."""
    p = sub.add_parser(
        "collect",
        help="wayside: receive, store and acknowledge alerts; serve history",
        description=(
            "Subscribe to railfbg/alert/**, validate, store in SQLite keyed by alert id, "
            "acknowledge on railfbg/ack/<fleet>/<vehicle>, and answer railfbg/history/** and "
            "railfbg/sites/** queries. Secure by default: listens on tcp/127.0.0.1:7447 unless "
            "--listen/--connect say otherwise, and needs --keys (HMAC per vehicle) unless "
            "--insecure. Runs until SIGINT/SIGTERM; prints its counters as one JSON line on exit."
        ),
    )
    p.add_argument("--db", default="railfbg-alerts.db", help="SQLite file (default: %(default)s)")
    p.add_argument("--name", default="wayside", help="collector name in stats and acks")
    p.add_argument(
        "--keys",
        metavar="FILE",
        help='vehicle keys, JSON {"fleet/vehicle": "hex secret"} (make one: railfbg keys add)',
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="accept unsigned alerts (no --keys) and, with --http, marking without credentials",
    )
    p.add_argument("--site-radius-m", type=float, default=5.0)
    p.add_argument(
        "--stats-interval", type=float, default=0.0, help="print counters every S seconds"
    )
    add_link_args(p)
    # --http HOST:PORT (the dashboard in this process, docs/dashboard.md) is added to this parser
    # by railfbg.dashboard.commands.extend (railfbg.cli's EXTENSIONS): alerts runs on the car
    # and does not import the wayside's web server.
    p.set_defaults(handler=cmd_collect)

    p = sub.add_parser(
        "alerts",
        help="list stored alerts or sites (table or JSON lines)",
        description=(
            "List alerts from a collector's SQLite file (--db) or from a running collector over "
            "zenoh (--connect ENDPOINT, queries railfbg/history/** or railfbg/sites/**)."
        ),
    )
    p.add_argument("--db", help="SQLite file written by railfbg collect")
    p.add_argument("--sites", action="store_true", help="group into sites (fleet view)")
    p.add_argument("--rejected", action="store_true", help="list the latest rejections")
    p.add_argument(
        "--dead-letters",
        action="store_true",
        help="list the alerts an edge's outbox (--outbox) holds as refused for good",
    )
    p.add_argument(
        "--requeue",
        action="store_true",
        help="with --dead-letters: put them back in the outbox (sent when the edge runs)",
    )
    p.add_argument("--outbox", metavar="FILE", help="an edge's outbox file (railfbg run)")
    p.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    p.add_argument("--fleet")
    p.add_argument("--vehicle")
    p.add_argument("--kind", choices=("crack", "break"))
    p.add_argument("--since-ns", type=int, help="detected at or after (UTC ns)")
    p.add_argument("--until-ns", type=int, help="detected at or before (UTC ns)")
    p.add_argument("--from-m", type=float, help="odometer at or beyond (m)")
    p.add_argument("--to-m", type=float, help="odometer at or before (m)")
    p.add_argument("--limit", type=int, default=10_000)
    p.add_argument("--site-radius-m", type=float, default=5.0, help="site grouping distance (m)")
    p.add_argument("--radius-m", type=float, dest="site_radius_m", help=argparse.SUPPRESS)
    p.add_argument("--timeout-s", type=float, default=5.0, help="zenoh query timeout (s)")
    p.add_argument("--timeout", type=float, dest="timeout_s", help=argparse.SUPPRESS)
    add_link_args(p, default_mode="client")
    p.set_defaults(handler=cmd_alerts)


def cmd_collect(args: argparse.Namespace) -> int:
    """Run the collector until interrupted."""
    from railfbg.alerts.collector import Collector, CollectorConfig
    from railfbg.alerts.signing import load_key_ring
    from railfbg.errors import CommandError, UsageError

    try:
        ring = load_key_ring(args.keys) if args.keys else None
        keys = None if ring is None else {name: r[0] for name, r in ring.items()}
        old_keys = {} if ring is None else {name: r[1:] for name, r in ring.items() if r[1:]}
        link = link_from_args(args)
        if not (link.listen or link.connect or link.config_file):
            # Loopback unless told: a wayside reachable from elsewhere is a deliberate choice.
            link.listen = [DEFAULT_COLLECT_LISTEN]
        link.to_zenoh()  # surface config errors as CommandError, before anything starts
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    if keys is None and not args.insecure:
        raise UsageError(
            "no vehicle keys: give --keys FILE (make one with `railfbg keys add`) or "
            "--insecure to accept unsigned alerts from anyone who reaches the port"
        )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = CollectorConfig(
        args.db, link, args.name, keys, old_keys=old_keys, site_radius_m=args.site_radius_m
    )
    try:
        collector = Collector(cfg)
    except (OSError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    except Exception as exc:  # zenoh.ZError: endpoint in use, router unreachable
        raise CommandError(f"zenoh: {exc}") from None
    web = None
    make_web = getattr(args, "web_server", None)  # set with --http by railfbg.dashboard.commands
    if make_web is not None and getattr(args, "http", None) is not None:
        try:
            web = make_web(args, args.db, args.site_radius_m).start()
        except CommandError:
            collector.close()
            raise
    signed = (
        f"signed: yes ({len(keys)} vehicle keys"
        + (f", {len(old_keys)} rotating" if old_keys else "")
        + ", unsigned alerts refused)"
        if keys
        else "signed: NO (--insecure: unsigned alerts accepted from anyone)"
    )
    print(
        f"railfbg collect: {args.name} ready, db {args.db}, {link.describe()}, {signed}",
        file=sys.stderr,
        flush=True,
    )
    try:
        next_stats = time.monotonic() + args.stats_interval
        while not stop.wait(0.2):
            if args.stats_interval and time.monotonic() >= next_stats:
                print(json.dumps(collector.stats_dict()), file=sys.stderr, flush=True)
                next_stats += args.stats_interval
    finally:
        if web is not None:
            web.close()
        collector.close()
        print(json.dumps(asdict(collector.stats)), flush=True)
    return 0


def _fmt_ns(ns: int) -> str:
    return (
        time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns / 1e9)) + f".{ns % 10**9 // 10**6:03d}Z"
    )


def _table(rows: list[list[str]], header: list[str]) -> None:
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)
    ]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)))


def _remote(args: argparse.Namespace, prefix: str) -> list[dict[str, Any]]:
    import zenoh

    from railfbg.errors import CommandError, UsageError

    if not (args.connect or args.zenoh_config):
        raise UsageError("give --db FILE, --connect ENDPOINT or --zenoh-config FILE")
    params = {
        k: str(v)
        for k, v in (
            ("kind", args.kind),
            ("since_ns", args.since_ns),
            ("until_ns", args.until_ns),
            ("from_m", args.from_m),
            ("to_m", args.to_m),
            ("limit", args.limit),
        )
        if v is not None
    }
    key = f"{prefix}/{args.fleet or '*'}/{args.vehicle or '*'}/**"
    if prefix.endswith("sites"):
        key = f"{prefix}/{args.fleet or '*'}/**"
        if args.vehicle:
            params["vehicle"] = args.vehicle
    selector = key + ("?" + ";".join(f"{k}={v}" for k, v in params.items()) if params else "")
    try:
        session = zenoh.open(link_from_args(args).to_zenoh())
    except Exception as exc:
        raise CommandError(f"zenoh: {exc}") from None
    out: list[dict[str, Any]] = []
    try:
        for reply in session.get(selector, timeout=args.timeout_s):
            if reply.ok is not None:
                out.append(json.loads(reply.ok.payload.to_bytes()))
            elif reply.err is not None:
                raise CommandError(f"collector refused {selector}: {reply.err.payload.to_string()}")
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return out


def _dead_letters(args: argparse.Namespace) -> int:
    """``railfbg alerts --dead-letters --outbox FILE [--requeue]``."""
    from pathlib import Path

    from railfbg.alerts.outbox import Outbox
    from railfbg.errors import CommandError

    if not args.outbox:
        raise CommandError("--dead-letters needs --outbox FILE (the edge's outbox)")
    if not args.dead_letters:
        raise CommandError("--requeue goes with --dead-letters")
    path = Path(args.outbox)
    if not path.is_file():
        raise CommandError(f"{path}: no such outbox file")
    try:
        ob = Outbox(path)
    except OSError as exc:
        raise CommandError(str(exc)) from None
    try:
        dead = ob.dead_letters(args.limit)
        if args.requeue:
            n = ob.requeue([d.id for d in dead])
            print(f"{path}: {n} dead letter(s) put back in the outbox")
            return 0
    finally:
        ob.close()
    if args.json:
        for d in dead:
            row = {k: v for k, v in asdict(d).items() if k != "payload"}
            print(json.dumps(row))
        return 0
    _table(
        [
            [_fmt_ns(d.dead_ns), d.reason, d.kind, d.key, str(d.attempts), d.id, d.detail]
            for d in dead
        ],
        ["refused", "reason", "kind", "key", "sends", "id", "detail"],
    )
    return 0


def cmd_alerts(args: argparse.Namespace) -> int:
    """List alerts, sites or rejections."""
    from railfbg.alerts.schema import alert_from_dict
    from railfbg.alerts.sites import group_sites
    from railfbg.alerts.store import AlertStore, HistoryFilter
    from railfbg.errors import CommandError, UsageError

    if args.dead_letters or args.requeue:
        return _dead_letters(args)
    flt = HistoryFilter(
        fleet=args.fleet,
        vehicle=args.vehicle,
        kind=args.kind,
        since_ns=args.since_ns,
        until_ns=args.until_ns,
        from_m=args.from_m,
        to_m=args.to_m,
        limit=args.limit,
    )
    store = None
    if args.db:
        try:
            store = AlertStore(args.db, readonly=True)
        except (OSError, FileNotFoundError) as exc:
            raise CommandError(str(exc)) from None
    if args.rejected:
        if store is None:
            raise UsageError("--rejected needs --db")
        rej = store.rejections(args.limit)
        if args.json:
            for r in rej:
                print(json.dumps(r))
        else:
            counts = store.rejection_counts()
            print(
                "rejected by reason: "
                + (", ".join(f"{k} {v}" for k, v in counts.items()) or "none")
            )
            _table(
                [
                    [_fmt_ns(r["received_ns"]), r["reason"], r["key"], str(r["size"]), r["detail"]]
                    for r in rej
                ],
                ["received", "reason", "key", "bytes", "detail"],
            )
        return 0
    if store is not None:
        alerts = store.query(flt)
        # Sites from the alerts that stand (a concluded early alert is replaced by its
        # conclusion, a withdrawn one adds nothing), as the collector builds them.
        standing = store.query(dataclasses.replace(flt, current=True)) if args.sites else []
        sites = [asdict(s) for s in group_sites(standing, radius_m=args.site_radius_m)]
        store.close()
    elif args.sites:
        sites = _remote(args, "railfbg/sites")
        alerts = []
    else:
        alerts = [alert_from_dict(d) for d in _remote(args, "railfbg/history")]
        alerts.sort(key=lambda a: (a.detected_ns, a.id))
        sites = []
    if args.sites:
        if args.json:
            for s in sites:
                print(json.dumps(s))
            return 0
        _table(
            [
                [
                    s["fleet"],
                    f"{s['odometer_m']:.1f}",
                    "" if s["lat_deg"] is None else f"{s['lat_deg']:.6f},{s['lon_deg']:.6f}",
                    s["kind"],
                    str(s["alerts"]),
                    str(s["vehicles"]),
                    str(s["passes"]),
                    "yes" if s["confirmed"] else "no",
                    f"{s['max_score']:.2f}",
                    _fmt_ns(s["last_ns"]),
                ]
                for s in sites
            ],
            [
                "fleet",
                "odometer_m",
                "lat,lon",
                "kind",
                "alerts",
                "vehicles",
                "passes",
                "confirmed",
                "score",
                "last seen",
            ],
        )
        return 0
    if args.json:
        for a in alerts:
            print(a.to_json().decode())
        return 0
    _table(
        [
            [
                _fmt_ns(a.detected_ns),
                a.fleet,
                a.vehicle,
                a.side,
                a.kind,
                a.stage,
                f"{a.score:.2f}",
                f"{a.position.odometer_m:.1f}",
                f"{a.speed_mps:.1f}",
                a.id,
            ]
            for a in alerts
        ],
        [
            "detected",
            "fleet",
            "vehicle",
            "side",
            "kind",
            "stage",
            "score",
            "odometer_m",
            "speed_mps",
            "id",
        ],
    )
    return 0
