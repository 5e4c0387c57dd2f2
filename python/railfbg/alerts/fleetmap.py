"""The fleet's track map at the wayside: every car's site observations and the staff's marks.

One map per fleet (both rails, every car), in table ``fleet_maps`` of the collector's SQLite file
(the contract in docs/alerts.md, "Track memory"): ``version`` goes up by one at every change,
``updated_ns`` is the UTC ns of the change, ``map_json`` is ``TrackMap.to_dict()`` as JSON. Each
site-observation part a car sends (railfbg.alerts.observations) is stored once by id in
``site_batches`` (the collector acks it then), and folded later, off the alerts' path, into its
fleet's map with ``TrackMap.observe`` (a part is one call: its observations, its share of the
run's span, its alarms); a part is folded once (its ``folded`` flag changes in the fold's
commit), and one stored before a restart is folded after it. Dashboard marks (``site_labels``, railfbg.dashboard.labels) are folded by status, each
label once (``fleet_map_labels`` keeps the highest ``site_labels.n`` folded per fleet):
"false_alarm" and "known_feature" mark the site known, "repaired" clears a defect site.

Another writer (``railfbg trackmap`` importing into the collector file) may change a row between
two folds: every fold reads the row inside its write transaction, so it builds on the latest
version (a map object is kept only while its version is the row's).

What the car is served (:meth:`FleetMaps.reply`): ``{"schema": "railfbg.trackmap.reply",
"version": 1, "fleet", "map_version", "updated_ns", "map": <TrackMap dict>, "repaired":
[[odometer_m, labelled_ns], ...]}``: the repairs let a car clear a defect site it still holds
when the wayside's was cleared after the car last saw it (railfbg.edge.mapsync).
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from railfbg.alerts.db import open_durable
from railfbg.alerts.observations import SiteBatch
from railfbg.detect.trackmap import MAX_COVERAGE, TrackMap, TrackMapError

TRACKMAP_PREFIX = "railfbg/trackmap"
REPLY_SCHEMA = "railfbg.trackmap.reply"
NOTICE_SCHEMA = "railfbg.trackmap.version"


def trackmap_key(fleet: str) -> str:
    """The collector's queryable for ``fleet``'s map (``?vehicle=<id>``: signed for it)."""
    return f"{TRACKMAP_PREFIX}/{fleet}"


def version_key(fleet: str) -> str:
    """Where the collector puts a small notice when ``fleet``'s map changes."""
    return f"{TRACKMAP_PREFIX}/{fleet}/version"


MAX_REPAIRS = 1000
"""Repairs a reply lists (the latest)."""
KNOWN_STATUSES = ("false_alarm", "known_feature")
REPAIRED = "repaired"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS fleet_maps (
    fleet TEXT PRIMARY KEY,
    version INTEGER NOT NULL,
    updated_ns INTEGER NOT NULL,
    map_json TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS site_batches (
    id TEXT PRIMARY KEY,
    fleet TEXT NOT NULL,
    vehicle TEXT NOT NULL,
    run TEXT NOT NULL,
    part INTEGER NOT NULL,
    parts INTEGER NOT NULL,
    time_ns INTEGER NOT NULL,
    received_ns INTEGER NOT NULL,
    observations INTEGER NOT NULL,
    payload BLOB NOT NULL,
    folded INTEGER NOT NULL DEFAULT 0  -- 0 waiting, 1 folded, 2 unreadable (never folded)
);
CREATE INDEX IF NOT EXISTS site_batches_folded ON site_batches (folded);
CREATE TABLE IF NOT EXISTS fleet_map_labels (fleet TEXT PRIMARY KEY, label_n INTEGER NOT NULL);
"""


MAX_MAP_SITES = 100_000
MAX_SCALES = 16


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_map(tm: TrackMap, where: str = "track map") -> TrackMap:
    """``tm`` if every number in it is one the detector can use (types, finiteness, bounds:
    what ``TrackMap.load`` does not check), else TrackMapError naming ``where`` and the site:
    a map from a file or the wire must not fail later inside a detector run."""
    if len(tm.sites) > MAX_MAP_SITES or not 1 <= tm.max_sites <= MAX_MAP_SITES:
        raise TrackMapError(f"{where}: more than {MAX_MAP_SITES} sites")
    if not 0 < tm.tolerance_m <= 100 or tm.runs < 0:
        raise TrackMapError(f"{where}: tolerance_m {tm.tolerance_m} or runs {tm.runs} out of range")
    for i, s in enumerate(tm.sites):
        ok = (
            _finite(s.chainage_m)
            and all(_finite(v) for v in (s.su, s.suu))
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= -1
                    for v in (s.n, s.runs_seen, s.runs_passed, s.first_run, s.last_run))
            and all(isinstance(v, float) for v in (s.first_time, s.last_time))
            and isinstance(s.kind, str) and len(s.kind) <= 64 and isinstance(s.was, str)
            and isinstance(s.marked_known, bool)
            and all(isinstance(x, list) and len(x) <= MAX_SCALES and all(_finite(v) for v in x)
                    for x in (s.sy, s.suy, s.syy))
        )  # fmt: skip
        if not ok:
            raise TrackMapError(f"{where}: site {i} at {s.chainage_m!r}: a field of the wrong kind")
    if any(len(c) > MAX_COVERAGE for c in tm.coverage.values()):
        raise TrackMapError(f"{where}: more than {MAX_COVERAGE} coverage stretches on a rail")
    return tm


def map_from_dict(d: Any, where: str = "track map") -> TrackMap:
    """A :class:`TrackMap` from ``TrackMap.to_dict()``'s layout (checked by :func:`check_map`);
    TrackMapError otherwise."""
    return check_map(TrackMap.parse(d, where), where)


class FleetMaps:
    """The fleet maps in one collector file; thread-safe (one connection, one lock)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._db = open_durable(self.path, _SCHEMA)
            # Reads (replies to the cars, counts) on their own connection: WAL lets them see
            # the last commit while a fold holds the writer (a fold takes ~0.2 s a part).
            self._rdb = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._rdb.execute("PRAGMA busy_timeout=5000")
        except sqlite3.Error as exc:
            raise OSError(f"fleet maps {self.path}: {exc}") from None
        self._lock = threading.Lock()
        self._rlock = threading.Lock()
        self._cache: dict[str, tuple[int, TrackMap]] = {}

    def close(self) -> None:
        with self._lock, self._rlock:
            self._db.close()
            self._rdb.close()

    # -- reading ---------------------------------------------------------------------------

    def row(self, fleet: str) -> tuple[int, int, str] | None:
        """(version, updated_ns, map_json) of ``fleet``, None: no map yet."""
        with self._rlock:
            r = self._rdb.execute(
                "SELECT version, updated_ns, map_json FROM fleet_maps WHERE fleet=?", (fleet,)
            ).fetchone()
        return None if r is None else (int(r[0]), int(r[1]), str(r[2]))

    def get(self, fleet: str) -> TrackMap | None:
        """The fleet's map (a copy), None: no map yet."""
        r = self.row(fleet)
        return None if r is None else map_from_dict(json.loads(r[2]), f"fleet map {fleet}")

    def versions(self) -> dict[str, int]:
        with self._rlock:
            rows = self._rdb.execute("SELECT fleet, version FROM fleet_maps").fetchall()
        return {str(f): int(v) for f, v in rows}

    def reply(self, fleet: str) -> bytes | None:
        """What a car is served for ``fleet`` (module doc), None: no map yet."""
        r = self.row(fleet)
        if r is None:
            return None
        version, updated, map_json = r
        repaired: list[list[float]] = []
        with self._rlock:
            if self._has_labels(self._rdb):
                rows = self._rdb.execute(
                    "SELECT odometer_m, labelled_ns FROM site_labels WHERE fleet=? AND status=? "
                    "ORDER BY n DESC LIMIT ?",
                    (fleet, REPAIRED, MAX_REPAIRS),
                ).fetchall()
                repaired = [[float(o), int(t)] for o, t in rows]
        head = json.dumps(
            {
                "schema": REPLY_SCHEMA,
                "version": 1,
                "fleet": fleet,
                "map_version": version,
                "updated_ns": updated,
                "repaired": repaired,
            },
            separators=(",", ":"),
        )
        # The stored JSON goes in as it is (no re-encoding of a large map).
        return (head[:-1] + ',"map":' + map_json + "}").encode()

    def batches(self, fleet: str | None = None) -> int:
        """Site-observation parts stored (of ``fleet``, or all)."""
        with self._rlock:
            q = "SELECT COUNT(*) FROM site_batches"
            args: tuple[str, ...] = ()
            if fleet is not None:
                q, args = q + " WHERE fleet=?", (fleet,)
            return int(self._rdb.execute(q, args).fetchone()[0])

    # -- writing ---------------------------------------------------------------------------

    def _load(self, fleet: str) -> tuple[int, TrackMap]:
        """The fleet's current map and version (inside the caller's transaction)."""
        r = self._db.execute(
            "SELECT version, map_json FROM fleet_maps WHERE fleet=?", (fleet,)
        ).fetchone()
        if r is None:
            return 0, TrackMap()
        version = int(r[0])
        cached = self._cache.get(fleet)
        if cached is not None and cached[0] == version:
            return cached
        return version, map_from_dict(json.loads(r[1]), f"{self.path}: fleet map {fleet}")

    def _save(self, fleet: str, version: int, tm: TrackMap) -> int:
        now = time.time_ns()
        self._db.execute(
            "INSERT INTO fleet_maps(fleet, version, updated_ns, map_json) VALUES(?, ?, ?, ?) "
            "ON CONFLICT(fleet) DO UPDATE SET version=excluded.version, "
            "updated_ns=excluded.updated_ns, map_json=excluded.map_json",
            (fleet, version + 1, now, json.dumps(tm.to_dict(), separators=(",", ":"))),
        )
        return version + 1

    def add(self, batches: Sequence[SiteBatch], payloads: Sequence[bytes]) -> list[bool]:
        """Store site-observation parts in one commit (the collector acks them after it);
        per part True (new) or False (stored already). :meth:`fold_pending` folds them."""
        fresh: list[bool] = []
        now = time.time_ns()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for b, payload in zip(batches, payloads, strict=True):
                    cur = self._db.execute(
                        "INSERT OR IGNORE INTO site_batches(id, fleet, vehicle, run, part, parts, "
                        "time_ns, received_ns, observations, payload) "
                        "VALUES(?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (b.id, b.fleet, b.vehicle, b.run, b.part, b.parts, b.time_ns, now,
                         len(b.observations), payload),
                    )  # fmt: skip
                    fresh.append(bool(cur.rowcount))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return fresh

    def pending(self) -> int:
        """Parts stored and not folded yet."""
        with self._rlock:
            (n,) = self._rdb.execute("SELECT COUNT(*) FROM site_batches WHERE folded=0").fetchone()
        return int(n)

    def fold_pending(self, max_parts: int = 8) -> tuple[int, list[str]]:
        """Fold up to ``max_parts`` of the oldest parts not folded yet into their fleets'
        maps, in one commit (each map is written once); returns (parts folded, fleets
        changed). A part is folded once: its flag changes in the same commit. A map that
        cannot be read raises (nothing committed: tried again later)."""
        # The import is here so that the store does not need the parser at import time.
        from railfbg.alerts.observations import parse_site_batch
        from railfbg.alerts.schema import AlertError

        maps: dict[str, tuple[int, TrackMap]] = {}
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                rows = self._db.execute(
                    "SELECT rowid, fleet, payload FROM site_batches WHERE folded=0 "
                    "ORDER BY rowid LIMIT ?",
                    (max_parts,),
                ).fetchall()
                for rowid, fleet, payload in rows:
                    try:
                        b = parse_site_batch(bytes(payload))  # checked when it came in
                    except AlertError:
                        self._db.execute("UPDATE site_batches SET folded=2 WHERE rowid=?", (rowid,))
                        continue
                    if fleet not in maps:
                        maps[fleet] = self._load(fleet)
                    tm = maps[fleet][1]
                    tm.observe(
                        list(b.observations), b.span_m, list(b.alarms), b.time_ns / 1e9, b.rails
                    )
                    self._db.execute("UPDATE site_batches SET folded=1 WHERE rowid=?", (rowid,))
                for fleet, (version, tm) in maps.items():
                    maps[fleet] = (self._save(fleet, version, tm), tm)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                self._cache.clear()  # the maps were changed in memory: read them again
                raise
            self._cache.update(maps)
        return len(rows), sorted(maps)

    def _has_labels(self, db: sqlite3.Connection | None = None) -> bool:
        r = (
            (db or self._db)
            .execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='site_labels'")
            .fetchone()
        )
        return r is not None

    def fold_labels(self) -> list[str]:
        """Fold the dashboard labels not folded yet into their fleets' maps (module doc);
        returns the fleets whose map changed."""
        with self._lock:
            if not self._has_labels():
                return []
            self._db.execute("BEGIN IMMEDIATE")
            try:
                done = dict(self._db.execute("SELECT fleet, label_n FROM fleet_map_labels"))
                # Row "" holds the highest n scanned of any fleet: only newer rows are read.
                rows = self._db.execute(
                    "SELECT n, fleet, odometer_m, status FROM site_labels WHERE n > ? ORDER BY n",
                    (done.get("", 0),),
                ).fetchall()
                maps: dict[str, tuple[int, TrackMap]] = {}
                changed: set[str] = set()
                last: dict[str, int] = {}
                for n, fleet, odo, status in rows:
                    if n <= done.get(fleet, 0) or not fleet:
                        continue
                    last[fleet] = last[""] = int(n)
                    if status not in (*KNOWN_STATUSES, REPAIRED):
                        continue  # inspected, confirmed_defect: nothing to change
                    if fleet not in maps:
                        maps[fleet] = self._load(fleet)
                    tm = maps[fleet][1]
                    if status == REPAIRED:
                        if tm.mark_repaired(float(odo), "") is not None:
                            changed.add(fleet)
                    else:
                        tm.mark_known(float(odo), "")
                        changed.add(fleet)
                for fleet in changed:
                    version, tm = maps[fleet]
                    maps[fleet] = (self._save(fleet, version, tm), tm)
                self._db.executemany(
                    "INSERT INTO fleet_map_labels(fleet, label_n) VALUES(?, ?) "
                    "ON CONFLICT(fleet) DO UPDATE SET label_n=excluded.label_n",
                    list(last.items()),
                )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                self._cache.clear()
                raise
            self._cache.update({f: maps[f] for f in changed})
        return sorted(changed)
