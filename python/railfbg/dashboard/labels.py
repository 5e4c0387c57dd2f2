"""Staff labels on sites (inspected / confirmed defect / false alarm / known feature /
repaired), kept beside the alerts.

The last three feed the fleet's track map (docs/dashboard.md, "Marks and the fleet map"): the
collector folds each new label into the map of its fleet at the label's ``odometer_m`` --
"false_alarm" and "known_feature" make the place a known feature (``TrackMap.mark_known``),
"repaired" clears a defect site there (``TrackMap.mark_repaired``); "inspected" and
"confirmed_defect" change nothing in the map (a confirmed defect is a defect site already).

Labels live in their own table, ``site_labels``, in the collector's SQLite file: one file holds
the record of what the fleet found and what people made of it, and a backup copies both. The
table is append-only (the history of decisions is itself training feedback); a site shows its
latest label.

A site has no stored identity: :func:`railfbg.alerts.sites.group_sites` recomputes sites from the
alerts, and a site's centre moves as alerts join it. A label is therefore anchored to the site's
*first alert* (its ``site_id``, the alert's ``fleet/vehicle/id`` ref) and also keeps a snapshot of
the site's alert refs and position at labelling time. Labels written before alerts were keyed per
car hold bare ids there; the dashboard reads such an anchor as the one alert of the label's fleet
with that id (railfbg.dashboard.view). A label applies to whichever current site holds its anchor alert, so it follows
the site as later alerts join it.
"""

from __future__ import annotations

import json
import re
import sqlite3
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from railfbg.alerts.db import open_durable

STATUSES = ("inspected", "confirmed_defect", "false_alarm", "known_feature", "repaired")
KNOWN_STATUSES = ("false_alarm", "known_feature")
"""Marks that say a site is a known feature (the map learns it; the Sites page shows it there)."""
MAX_NOTE = 500
MAX_BY = 64
# Names of who labelled: printable, no control characters (they end up in CSV exports).
_BY = re.compile(r"^[^\x00-\x1f\x7f]{0,64}$")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS site_labels (
    n INTEGER PRIMARY KEY AUTOINCREMENT,
    site_id TEXT NOT NULL,
    fleet TEXT NOT NULL,
    odometer_m REAL NOT NULL,
    lat_deg REAL,
    lon_deg REAL,
    status TEXT NOT NULL,
    note TEXT NOT NULL,
    by TEXT NOT NULL,
    labelled_ns INTEGER NOT NULL,
    alert_ids TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS site_labels_site ON site_labels (site_id, n);
"""


@dataclass(frozen=True)
class Label:
    """One decision about a site. ``labelled_ns`` is UTC ns; ``alert_ids`` the site's alert refs then."""

    n: int
    site_id: str
    fleet: str
    odometer_m: float
    lat_deg: float | None
    lon_deg: float | None
    status: str
    note: str
    by: str
    labelled_ns: int
    alert_ids: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = asdict(self)
        d["alert_ids"] = list(self.alert_ids)
        return d


def validate_label(status: Any, note: Any, by: Any) -> tuple[str, str, str]:
    """Check a posted label's fields; ValueError names the field and what is allowed."""
    if not isinstance(status, str) or status not in STATUSES:
        raise ValueError(f"status must be one of {list(STATUSES)}, got {status!r}")
    if note is None:
        note = ""
    if not isinstance(note, str) or len(note) > MAX_NOTE:
        raise ValueError(f"note must be a string of <= {MAX_NOTE} characters")
    if "\x00" in note:
        raise ValueError("note must not contain NUL characters")
    if by is None:
        by = ""
    if not isinstance(by, str) or not _BY.match(by):
        raise ValueError(f"by must be <= {MAX_BY} printable characters")
    return status, note.strip(), by.strip()


class LabelStore:
    """The ``site_labels`` table; thread-safe (one connection, one lock), durable commits."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            # Same durability as the alerts: a label someone walked the track for must not be
            # lost to a power cut. WAL is already the file's mode when the collector made it.
            self._db = open_durable(self.path, _SCHEMA)
        except sqlite3.Error as exc:
            raise OSError(f"label table in {self.path}: {exc}") from None
        self._lock = threading.Lock()

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._db.close()

    def add(
        self,
        *,
        site_id: str,
        fleet: str,
        odometer_m: float,
        lat_deg: float | None,
        lon_deg: float | None,
        alert_ids: list[str],
        status: str,
        note: str = "",
        by: str = "",
    ) -> Label:
        """Validate and store one label; returns it as stored."""
        status, note, by = validate_label(status, note, by)
        now = time.time_ns()
        ids = json.dumps(sorted(alert_ids))
        with self._lock:
            cur = self._db.execute(
                "INSERT INTO site_labels(site_id, fleet, odometer_m, lat_deg, lon_deg, status, "
                "note, by, labelled_ns, alert_ids) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (site_id, fleet, odometer_m, lat_deg, lon_deg, status, note, by, now, ids),
            )
            n = int(cur.lastrowid or 0)
        return Label(
            n=n,
            site_id=site_id,
            fleet=fleet,
            odometer_m=odometer_m,
            lat_deg=lat_deg,
            lon_deg=lon_deg,
            status=status,
            note=note,
            by=by,
            labelled_ns=now,
            alert_ids=tuple(sorted(alert_ids)),
        )

    def all(self, limit: int | None = None) -> list[Label]:
        """Labels, newest first (all of them when ``limit`` is None)."""
        sql = (
            "SELECT n, site_id, fleet, odometer_m, lat_deg, lon_deg, status, note, by, "
            "labelled_ns, alert_ids FROM site_labels ORDER BY n DESC"
        )
        with self._lock:
            if limit is None:
                rows = self._db.execute(sql).fetchall()
            else:
                rows = self._db.execute(sql + " LIMIT ?", (limit,)).fetchall()
        return [_from_row(r) for r in rows]

    def latest_n(self) -> int:
        """Number of the newest label (0 when none): a cheap change marker."""
        with self._lock:
            row = self._db.execute("SELECT MAX(n) FROM site_labels").fetchone()
        return int(row[0] or 0)


def _from_row(r: tuple[Any, ...]) -> Label:
    n, site_id, fleet, odo, lat, lon, status, note, by, when, ids = r
    return Label(
        int(n), site_id, fleet, float(odo), lat, lon, status, note, by, int(when),
        tuple(json.loads(ids)),
    )  # fmt: skip
