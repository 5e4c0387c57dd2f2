"""The wayside's alert store: SQLite on disk, one row per (fleet, vehicle, id), plus rejections.

An alert's identity is (fleet, vehicle, id): ids are unique per car only, so one car reusing
another's id (by bug or on purpose) stores its own row and is acked for its own alert; it can
never make the wayside acknowledge, or hide, another car's alert.

The collector acknowledges an alert only after the transaction holding it has committed with
``synchronous=FULL`` (WAL), so an acked alert survives the server's power cut too.

Lifecycle (schema version 2, docs/alerts.md): ``stage`` and ``revises`` are columns of their
own. Which alert concludes which (``revised_by``) is not stored but found when read, from the
``revises`` index: so it is the same whichever of an early alert and its conclusion arrived
first, and nothing has to be updated when the second one does. A file made before version 2 is
migrated in place when opened for writing (its rows are final alerts); read-only, it is read
as it is. A file whose key is the id alone (before store version 3, ``PRAGMA user_version``) is
rebuilt with the (fleet, vehicle, id) key when opened for writing.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from railfbg.alerts.history import HistoryFilter
from railfbg.alerts.schema import Alert, alert_from_dict

__all__ = ["AlertStore", "HistoryFilter", "StoredAlert"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS alerts (
    id TEXT NOT NULL,
    fleet TEXT NOT NULL,
    vehicle TEXT NOT NULL,
    side TEXT NOT NULL,
    kind TEXT NOT NULL,
    score REAL NOT NULL,
    detected_ns INTEGER NOT NULL,
    odometer_m REAL NOT NULL,
    lat_deg REAL,
    lon_deg REAL,
    speed_mps REAL NOT NULL,
    model_version TEXT NOT NULL,
    threshold_version TEXT NOT NULL,
    received_ns INTEGER NOT NULL,
    payload TEXT NOT NULL,
    stage TEXT NOT NULL DEFAULT 'final',
    revises TEXT,
    PRIMARY KEY (fleet, vehicle, id)
);
CREATE INDEX IF NOT EXISTS alerts_vehicle_time ON alerts (vehicle, detected_ns);
CREATE INDEX IF NOT EXISTS alerts_time ON alerts (detected_ns);
CREATE INDEX IF NOT EXISTS alerts_odometer ON alerts (odometer_m);
CREATE TABLE IF NOT EXISTS rejected (
    n INTEGER PRIMARY KEY AUTOINCREMENT,
    received_ns INTEGER NOT NULL,
    key TEXT NOT NULL,
    reason TEXT NOT NULL,
    detail TEXT NOT NULL,
    size INTEGER NOT NULL
);
"""
# PRAGMA user_version of a file with the (fleet, vehicle, id) key; older files have 0.
STORE_VERSION = 3
# Added by schema version 2; a file made before it gets them by ALTER TABLE (see _migrate).
_LIFECYCLE_COLUMNS = {"stage": "TEXT NOT NULL DEFAULT 'final'", "revises": "TEXT"}
_LIFECYCLE_INDEX = "CREATE INDEX IF NOT EXISTS alerts_revises ON alerts (revises)"
_COLUMNS = (
    "id, fleet, vehicle, side, kind, score, detected_ns, odometer_m, lat_deg, lon_deg, "
    "speed_mps, model_version, threshold_version, received_ns, payload, stage, revises"
)
# The alert (of the same fleet and vehicle: one car cannot conclude another's) concluding the
# row ``a``; the earliest if a sender ever sent two, so the answer does not depend on arrival.
# The unary "+" keeps SQLite off the (vehicle, detected_ns) index, which it would otherwise pick
# for the ORDER BY and then scan all of the vehicle's rows for each row (~1 ms a row at 10 000
# alerts instead of ~1 us through the revises index).
_REVISED_BY = (
    "(SELECT c.id FROM alerts AS c WHERE c.revises = a.id AND +c.fleet = a.fleet "
    "AND +c.vehicle = a.vehicle ORDER BY +c.detected_ns, c.id LIMIT 1)"
)

# Only the latest rejections are kept in detail (counts by reason are kept forever in memory and
# in the stats); a flood of garbage must not fill the server's disk.
MAX_REJECTED_ROWS = 10_000


@dataclass(frozen=True)
class StoredAlert:
    """A history row: the alert as stored and ``revised_by``, the id of the alert concluding it
    (None while nothing does)."""

    alert: Alert
    revised_by: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """The alert's wire form plus ``revised_by`` (a reader of alerts ignores the extra field)."""
        d = self.alert.to_dict()
        d["revised_by"] = self.revised_by
        return d

    def to_json(self) -> bytes:
        """UTF-8 JSON bytes, compact: what the collector's history queryable replies."""
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False).encode()


def _migrate(db: sqlite3.Connection) -> None:
    """Bring an older file up to date: the version-2 columns (rows keep stage 'final'), then
    the (fleet, vehicle, id) key, in one transaction."""
    if int(db.execute("PRAGMA user_version").fetchone()[0]) >= STORE_VERSION:
        return
    db.execute("BEGIN IMMEDIATE")
    try:
        info = list(db.execute("PRAGMA table_info(alerts)"))
        have = {str(r[1]) for r in info}
        for name, decl in _LIFECYCLE_COLUMNS.items():
            if name not in have:
                db.execute(f"ALTER TABLE alerts ADD COLUMN {name} {decl}")
        key = [str(r[1]) for r in sorted(info, key=lambda r: int(r[5])) if int(r[5]) > 0]
        if key != ["fleet", "vehicle", "id"]:
            # SQLite cannot change a primary key in place: copy into a table made by the
            # current schema, in the old insertion order (the dashboard follows rowid).
            db.execute("ALTER TABLE alerts RENAME TO alerts_before_v3")
            for idx in ("alerts_vehicle_time", "alerts_time", "alerts_odometer", "alerts_revises"):
                db.execute(f"DROP INDEX IF EXISTS {idx}")
            for stmt in _SCHEMA.split(";"):
                if "alerts (" in stmt or "ON alerts" in stmt:
                    db.execute(stmt)
            db.execute(
                f"INSERT INTO alerts ({_COLUMNS}) SELECT {_COLUMNS} FROM alerts_before_v3 "
                "ORDER BY rowid"
            )
            db.execute("DROP TABLE alerts_before_v3")
        db.execute(_LIFECYCLE_INDEX)
        db.execute(f"PRAGMA user_version = {STORE_VERSION}")
        db.execute("COMMIT")
    except BaseException:
        db.execute("ROLLBACK")
        raise


class AlertStore:
    """Alerts keyed by id; inserts are idempotent. Thread-safe (one connection, one lock)."""

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        self.path = Path(path)
        try:
            if readonly:
                if not self.path.exists():
                    raise FileNotFoundError(f"alert database {self.path} does not exist")
                uri = f"file:{self.path.resolve()}?mode=ro"
                self._db = sqlite3.connect(
                    uri, uri=True, isolation_level=None, check_same_thread=False
                )
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.executescript(_SCHEMA)
                _migrate(self._db)
            cols = {str(r[1]) for r in self._db.execute("PRAGMA table_info(alerts)")}
        except sqlite3.Error as exc:
            raise OSError(f"alert database {self.path}: {exc}") from None
        # False only for a pre-version-2 file opened read-only (nothing in it revises anything).
        self._lifecycle = set(_LIFECYCLE_COLUMNS) <= cols
        self._db.execute("PRAGMA busy_timeout=5000")
        self._lock = threading.Lock()

    def close(self) -> None:
        """Close the database."""
        with self._lock:
            self._db.close()

    def insert(
        self,
        alerts: Iterable[Alert],
        rejections: Iterable[tuple[str, str, str, int]] = (),
        payloads: Sequence[bytes] | None = None,
    ) -> list[bool]:
        """Store alerts and rejections (key, reason, detail, size) in one durable commit.

        ``payloads``: the bytes each alert was parsed from (the collector has them, validated;
        storing them saves encoding each alert again). Returns, per alert, True if it was new
        and False if its id was already stored.
        """
        now = time.time_ns()
        fresh: list[bool] = []
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for n, a in enumerate(alerts):
                    cur = self._db.execute(
                        f"INSERT OR IGNORE INTO alerts ({_COLUMNS}) VALUES "
                        "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            a.id,
                            a.fleet,
                            a.vehicle,
                            a.side,
                            a.kind,
                            a.score,
                            a.detected_ns,
                            a.position.odometer_m,
                            a.position.lat_deg,
                            a.position.lon_deg,
                            a.speed_mps,
                            a.model_version,
                            a.threshold_version,
                            now,
                            (a.to_json() if payloads is None else payloads[n]).decode(),
                            a.stage,
                            a.revises,
                        ),
                    )
                    fresh.append(cur.rowcount == 1)
                rej = [(now, k, r, d, s) for k, r, d, s in rejections]
                if rej:
                    self._db.executemany(
                        "INSERT INTO rejected(received_ns, key, reason, detail, size) "
                        "VALUES (?, ?, ?, ?, ?)",
                        rej,
                    )
                    self._db.execute(
                        "DELETE FROM rejected WHERE n <= (SELECT MAX(n) FROM rejected) - ?",
                        (MAX_REJECTED_ROWS,),
                    )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return fresh

    def query(self, flt: HistoryFilter) -> list[Alert]:
        """Stored alerts matching ``flt``, oldest detection first."""
        return [h.alert for h in self.history(flt)]

    def history(self, flt: HistoryFilter) -> list[StoredAlert]:
        """Stored alerts matching ``flt`` with what concludes each, oldest detection first."""
        where, args = flt.where(self._lifecycle)
        revised_by = _REVISED_BY if self._lifecycle else "NULL"
        with self._lock:
            rows = self._db.execute(
                f"SELECT a.payload, {revised_by} FROM alerts AS a{where} "
                "ORDER BY a.detected_ns, a.id LIMIT ?",
                [*args, flt.limit],
            ).fetchall()
        return [StoredAlert(alert_from_dict(json.loads(p), stored=True), by) for p, by in rows]

    def ids(self) -> list[str]:
        """All stored ids."""
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT id FROM alerts")]

    def count(self) -> int:
        """Number of stored alerts."""
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM alerts").fetchone()[0])

    def rejection_counts(self) -> dict[str, int]:
        """Rejections kept on disk, counted by reason."""
        with self._lock:
            rows = self._db.execute(
                "SELECT reason, COUNT(*) FROM rejected GROUP BY reason ORDER BY reason"
            ).fetchall()
        return {str(r): int(n) for r, n in rows}

    def rejections(self, limit: int = 100) -> list[dict[str, Any]]:
        """The latest rejections, newest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT received_ns, key, reason, detail, size FROM rejected "
                "ORDER BY n DESC LIMIT ?",
                (limit,),
            ).fetchall()
        return [
            {"received_ns": t, "key": k, "reason": r, "detail": d, "size": s}
            for t, k, r, d, s in rows
        ]
