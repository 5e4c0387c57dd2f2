#!/usr/bin/env python3
"""The dashboard's API on loopback over a store of BENCH_DASHBOARD_N alerts (10 000).

Figures (one JSON line each, see tools/bench), every loop bounded in time and count:
- GET /api/alerts?limit=100 requests/s on one keep-alive connection; baseline: the same 100
  alerts read in-process with the alerts part's AlertStore.query (what `railfbg alerts --db`
  does), no HTTP.
- GET /api/alerts/{id} (metadata plus the db3 cascade over a 512-sample excerpt) requests/s;
  baseline: the same alert read with AlertStore.query and serialised, no cascade, no HTTP.
- snapshot rebuild after one new alert (ms: regroup all sites, attach labels); baseline:
  group_sites over the same alerts alone.
- new alert stored -> `change` event on /api/events, p50 (ms); baseline: the feed's poll period.
- with a fleet map of BENCH_DASHBOARD_MAP sites (5 000) in ``fleet_maps``: the snapshot rebuild
  after a new map version (ms: parse the map, put every site on its side, no regrouping) and
  after a new alert (ms), baseline group_sites alone; GET /api/sites and GET
  /api/features?limit=1000 requests/s, baseline the sides found with TrackMap.near per alert
  site (the map's own linear lookup, timed on 200 sites and scaled to all of them).
Ratios are "larger is better": throughput value / baseline, time baseline / value.
"""

from __future__ import annotations

import http.client
import json
import os
import sqlite3
import statistics
import sys
import tempfile
import time
from pathlib import Path

from benchrow import row

from railfbg.alerts import Alert, AlertStore, HistoryFilter, group_sites
from railfbg.dashboard import DashboardConfig, DashboardServer
from railfbg.dashboard.demo import synthetic_excerpt
from railfbg.detect.trackmap import Site, TrackMap
from railfbg.detect.trackmap_commands import FLEET_MAPS_SCHEMA

N = int(os.environ.get("BENCH_DASHBOARD_N", "10000"))
MAP_SITES = int(os.environ.get("BENCH_DASHBOARD_MAP", "5000"))
SECONDS = float(os.environ.get("BENCH_DASHBOARD_S", "3"))
NOW = 1_797_000_000_000_000_000


def alerts(n: int, start: int = 0) -> list[Alert]:
    out = []
    for i in range(start, start + n):
        t = NOW + i * 10**9
        out.append(
            Alert.new(
                fleet="f1",
                vehicle=f"car-{i % 40:04d}",
                side="left" if i % 2 else "right",
                kind="break" if i % 7 == 0 else "crack",
                score=0.8,
                # ~2 500 sites over 50 km, several passes each
                odometer_m=(i * 7919 % 2500) * 20.0 + (i % 3),
                speed_mps=20.0,
                model_version="rbf-1",
                threshold_version="thr-1",
                detected_ns=t,
                excerpt=synthetic_excerpt(t, "crack", seed=i) if i % 100 == 0 else None,
                alert_id=f"b{i:07d}",
            )
        )
    return out


def rate(fn: object, max_n: int = 100_000) -> float:
    """Calls per second of ``fn`` over at most SECONDS or ``max_n`` calls."""
    assert callable(fn)
    n = 0
    t0 = time.perf_counter()
    while n < max_n and time.perf_counter() - t0 < SECONDS:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "alerts.sqlite"
        store = AlertStore(db)
        store.insert(alerts(N))
        srv = DashboardServer(DashboardConfig(db, port=0, poll_s=0.1)).start()
        try:
            conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)

            def get(path: str) -> bytes:
                conn.request("GET", path)
                r = conn.getresponse()
                body = r.read()
                assert r.status == 200, (path, r.status, body[:200])
                return body

            get("/api/alerts?limit=100")  # first snapshot
            newest = N - 1
            since = NOW + (newest - 99) * 10**9

            def baseline_list() -> None:
                for a in store.query(HistoryFilter(since_ns=since, limit=100)):
                    a.to_json()

            row(
                "dashboard GET /api/alerts?limit=100",
                rate(lambda: get("/api/alerts?limit=100")),
                "requests/s",
                "AlertStore.query, same 100 alerts, in-process",
                rate(baseline_list),
                "fast enough for a page refresh per change (>= 20/s)",
                True,
            )
            one = f"b{(N // 100 - 1) * 100:07d}"  # one with a 512-sample excerpt
            t_one = NOW + int(one[1:]) * 10**9

            def baseline_one() -> None:
                for a in store.query(HistoryFilter(since_ns=t_one, until_ns=t_one)):
                    a.to_json()

            row(
                "dashboard GET /api/alerts/{id} with the cascade",
                rate(lambda: get("/api/alerts/" + one)),
                "requests/s",
                "AlertStore.query of the same alert, no cascade",
                rate(baseline_one),
                ">= 20/s",
                True,
            )
            # Snapshot rebuild: one more alert, then time the first request that sees it.
            rebuild = []
            for k in range(5):
                store.insert(alerts(1, N + k))
                t0 = time.perf_counter()
                srv.view.snapshot()
                rebuild.append(time.perf_counter() - t0)
            light = [r.light_alert() for r in srv.view.snapshot().rows]
            t0 = time.perf_counter()
            group_sites(light)
            base = time.perf_counter() - t0
            row(
                f"dashboard snapshot rebuild, {N} alerts",
                statistics.median(rebuild) * 1e3,
                "ms",
                "group_sites over the same alerts",
                base * 1e3,
                "< 1000 ms",
                False,
            )
            # A fleet map: a site every 10 m; those at multiples of 40 m hold a quarter of the
            # alert sites (site centres are ~1 m past multiples of 20 m), the rest are beside.
            tm = TrackMap(
                [
                    Site(k * 10.0 + (0.5 if k % 4 == 0 else 5.0), "", "bolted_joint", "asset")
                    for k in range(MAP_SITES)
                ],
                max_sites=max(MAP_SITES, 1),
            )
            sql = sqlite3.connect(db, isolation_level=None)
            sql.execute(FLEET_MAPS_SCHEMA)
            map_rebuild = []
            for k in range(5):
                sql.execute(
                    "INSERT INTO fleet_maps VALUES ('f1', ?, ?, ?) ON CONFLICT(fleet) DO UPDATE "
                    "SET version = excluded.version, map_json = excluded.map_json",
                    (k + 1, time.time_ns(), json.dumps(tm.to_dict())),
                )
                t0 = time.perf_counter()
                snap = srv.view.snapshot()
                map_rebuild.append(time.perf_counter() - t0)
            sql.close()
            known = sum(v.side.side == "known" for v in snap.sites)
            row(
                f"dashboard snapshot rebuild on a new map version, {MAP_SITES} map sites, "
                f"{len(snap.sites)} sites ({known} known)",
                statistics.median(map_rebuild) * 1e3,
                "ms",
                "group_sites over the same alerts",
                base * 1e3,
                "< 1000 ms",
                False,
            )
            alert_rebuild = []
            for k in range(5):
                store.insert(alerts(1, N + 50 + k))
                t0 = time.perf_counter()
                srv.view.snapshot()
                alert_rebuild.append(time.perf_counter() - t0)
            row(
                f"dashboard snapshot rebuild after one new alert, with the {MAP_SITES}-site map",
                statistics.median(alert_rebuild) * 1e3,
                "ms",
                "group_sites over the same alerts",
                base * 1e3,
                "< 1000 ms",
                False,
            )
            sample = snap.sites[:200]
            t0 = time.perf_counter()
            for v in sample:
                tm.near(v.site.odometer_m)
            near_all = (time.perf_counter() - t0) * len(snap.sites) / max(len(sample), 1)
            for path in ("/api/sites", "/api/features?limit=1000"):
                row(
                    f"dashboard GET {path}, {MAP_SITES} map sites",
                    rate(lambda path=path: get(path), max_n=2000),
                    "requests/s",
                    "sides by TrackMap.near per alert site (scaled from 200), per second",
                    1.0 / near_all,
                    ">= 5/s",
                    True,
                )
            # New alert -> change event.
            ev = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
            ev.request("GET", "/api/events")
            resp = ev.getresponse()

            def next_event() -> None:
                while resp.fp.readline().strip() != b"":
                    pass

            next_event()
            lat = []
            for k in range(10):
                t0 = time.perf_counter()
                store.insert(alerts(1, N + 100 + k))
                next_event()
                lat.append(time.perf_counter() - t0)
            ev.close()
            row(
                "dashboard new alert -> SSE change event, p50",
                statistics.median(lat) * 1e3,
                "ms",
                "feed poll period",
                srv.config.poll_s * 1e3,
                "< 1000 ms (seen without a reload)",
                False,
            )
            conn.close()
        finally:
            srv.close()
            store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
