#!/usr/bin/env python3
"""Alerts end to end on loopback: outbox (SQLite, fsync) -> zenoh -> `railfbg collect` -> ack.

Figures (one JSON line each, see tools/bench):
- alerts/s sustained through outbox, zenoh and the collector (stored and acked), batches of 100
  per commit; baseline: plain zenoh puts of the same payload to a subscriber process.
- the same with one commit per alert (publish() called alert by alert).
- publish -> stored-and-acknowledged latency, p50 and p99, at 200 alerts/s, and for breaks the p99
  against the 50 ms goal; baseline: a zenoh put -> reply round trip without outbox or store.
- outbox commit latency (synchronous=FULL, WAL) vs the same insert without fsync.
Ratios are "larger is better": throughput value / baseline, latency baseline / value.
"""

from __future__ import annotations

import os
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh
from benchrow import row

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

from alerts_helpers.edge import make_alert  # noqa: E402
from railfbg.alerts import LinkConfig, Outbox, Publisher, PublisherConfig  # noqa: E402

RAILFBG = [
    sys.executable,
    "-c",
    "import sys, railfbg.cli as c; c.COMMAND_MODULES = ('railfbg.alerts.commands',); "
    "sys.exit(c.main())",
]
N_BULK = int(os.environ.get("BENCH_ALERTS_N", "20000"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def zsession(connect: str) -> zenoh.Session:
    cfg = LinkConfig(connect=[connect]).to_zenoh()
    return zenoh.open(cfg)


PLAIN_SUB = r"""
import json, sys, zenoh
from railfbg.alerts import LinkConfig
n = int(sys.argv[2])
s = zenoh.open(LinkConfig(listen=[sys.argv[1]]).to_zenoh())
got = [0]
done = s.declare_publisher("bench/done")
def on(sample):
    got[0] += 1
    if got[0] == n:
        done.put(b"done")
sub = s.declare_subscriber("bench/plain", on)
q = s.declare_queryable("bench/echo", lambda q: q.reply("bench/echo", q.payload or b""))
print("ready", flush=True)
sys.stdin.read()
"""


def plain_baseline(n: int, payload: bytes) -> tuple[float, float]:
    """Plain zenoh puts/s to a subscriber process, and put->reply round trip p99 (s)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    p = subprocess.Popen(
        [sys.executable, "-c", PLAIN_SUB, ep, str(n)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        s = zsession(ep)
        done = threading.Event()
        s.declare_subscriber("bench/done", lambda _s: done.set())
        pub = s.declare_publisher(
            "bench/plain",
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        t0 = time.perf_counter()
        for _ in range(n):
            pub.put(payload)
        done.wait(60)
        rate = n / (time.perf_counter() - t0)
        rtts = []
        for _ in range(200):
            t = time.perf_counter()
            list(s.get("bench/echo", payload=payload, timeout=5))
            rtts.append(time.perf_counter() - t)
            time.sleep(0.005)
        s.close()
        return rate, pct(rtts, 0.99)
    finally:
        p.terminate()
        p.wait(10)


def outbox_commit(tmp: Path) -> tuple[float, float]:
    """p50 commit latency (s) of one alert, durable outbox vs the same insert without fsync."""
    ob = Outbox(tmp / "commit.db", capacity=1_000_000)
    alerts = [make_alert("f1", "vb", "c", i) for i in range(1000)]
    lat = []
    for a in alerts:
        t = time.perf_counter()
        ob.add([a])
        lat.append(time.perf_counter() - t)
    ob.close()
    con = sqlite3.connect(tmp / "nosync.db", isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("PRAGMA synchronous=OFF")
    con.execute("CREATE TABLE t (id TEXT PRIMARY KEY, payload BLOB)")
    base = []
    for a in alerts:
        t = time.perf_counter()
        con.execute("BEGIN")
        con.execute("INSERT INTO t VALUES (?, ?)", (a.id, a.to_json()))
        con.execute("COMMIT")
        base.append(time.perf_counter() - t)
    con.close()
    return pct(lat, 0.5), pct(base, 0.5)


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="bench_alerts_"))
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    coll = subprocess.Popen(
        [*RAILFBG, "collect", "--db", str(tmp / "wayside.db"), "--listen", ep, "--insecure"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert coll.stderr is not None and "ready" in coll.stderr.readline()
        pub = Publisher(
            PublisherConfig(
                fleet="f1",
                vehicle="vb",
                outbox_path=tmp / "outbox.db",
                link=LinkConfig(connect=[ep]),
                outbox_capacity=max(10_000, 2 * N_BULK),
                resend_interval_s=30.0,  # re-sends would only blur the figures
            )
        )
        deadline = time.monotonic() + 10
        while not pub.link_up() and time.monotonic() < deadline:
            time.sleep(0.01)
        sample = make_alert("f1", "vb", "p", 0).to_json()

        # Sustained, batched commits.
        alerts = [make_alert("f1", "vb", "bulk", i) for i in range(N_BULK)]
        t0 = time.perf_counter()
        for i in range(0, N_BULK, 100):
            pub.publish_many(alerts[i : i + 100])
        assert pub.flush(120), f"{len(pub.outbox)} alerts not acked"
        bulk_rate = N_BULK / (time.perf_counter() - t0)

        # One commit per alert.
        n1 = min(5000, N_BULK)
        singles = [make_alert("f1", "vb", "single", i) for i in range(n1)]
        t0 = time.perf_counter()
        for a in singles:
            pub.publish(a)
        assert pub.flush(120)
        single_rate = n1 / (time.perf_counter() - t0)

        # Latency at a steady 200 alerts/s, every fifth a break.
        sent: dict[str, float] = {}
        acked: dict[str, float] = {}

        def on_ack(ids: list[str]) -> None:
            now = time.perf_counter()
            for i in ids:
                acked.setdefault(i, now)

        pub.on_ack = on_ack
        lat_alerts = [make_alert("f1", "vb", "lat", i) for i in range(1000)]
        t_start = time.perf_counter()
        for k, a in enumerate(lat_alerts):
            delay = t_start + k / 200 - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent[a.id] = time.perf_counter()
            pub.publish(a)
        assert pub.flush(30)
        lats = [acked[i] - sent[i] for i in sent]
        break_lats = [acked[a.id] - sent[a.id] for a in lat_alerts if a.kind == "break"]
        pub.close()
    finally:
        coll.terminate()
        coll.wait(15)

    plain_rate, plain_rtt_p99 = plain_baseline(N_BULK, sample)
    commit_p50, nosync_p50 = outbox_commit(tmp)
    row(
        "alerts e2e sustained (batch 100/commit)",
        bulk_rate,
        "alerts/s",
        "plain zenoh put to a subscriber",
        plain_rate,
        ">= 5000 alerts/s",
        True,
    )
    row(
        "alerts e2e sustained (1 commit/alert)",
        single_rate,
        "alerts/s",
        "plain zenoh put to a subscriber",
        plain_rate,
        "bounded by one fsync per alert",
        True,
    )
    p99 = pct(lats, 0.99) * 1e3
    row(
        "alerts publish->stored+acked p50 @200/s",
        pct(lats, 0.5) * 1e3,
        "ms",
        "zenoh get round trip p99",
        plain_rtt_p99 * 1e3,
        "",
        False,
    )
    row(
        "alerts publish->stored+acked p99 @200/s",
        p99,
        "ms",
        "zenoh get round trip p99",
        plain_rtt_p99 * 1e3,
        "",
        False,
    )
    row(
        "alerts break publish->stored+acked p99",
        pct(break_lats, 0.99) * 1e3,
        "ms",
        "zenoh get round trip p99",
        plain_rtt_p99 * 1e3,
        "< 50 ms",
        False,
    )
    row(
        "alerts outbox commit p50 (WAL, sync=FULL)",
        commit_p50 * 1e6,
        "us",
        "same insert, synchronous=OFF",
        nosync_p50 * 1e6,
        "",
        False,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
