"""A wayside database file as the schema-version-1 collector wrote it (before early alerts)."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable
from pathlib import Path

from railfbg.alerts import Alert

# The alerts table exactly as schema version 1 created it.
OLD_SCHEMA = """
CREATE TABLE alerts (
    id TEXT PRIMARY KEY,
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
    payload TEXT NOT NULL
);
CREATE INDEX alerts_vehicle_time ON alerts (vehicle, detected_ns);
CREATE INDEX alerts_time ON alerts (detected_ns);
CREATE INDEX alerts_odometer ON alerts (odometer_m);
CREATE TABLE rejected (
    n INTEGER PRIMARY KEY AUTOINCREMENT,
    received_ns INTEGER NOT NULL,
    key TEXT NOT NULL,
    reason TEXT NOT NULL,
    detail TEXT NOT NULL,
    size INTEGER NOT NULL
);
"""


def old_database(path: Path, alerts: Iterable[Alert]) -> None:
    """Write ``alerts`` as the version-1 collector did: v1 payloads, no stage or revises."""
    con = sqlite3.connect(path)
    con.executescript(OLD_SCHEMA)
    for i, a in enumerate(alerts):
        d = a.to_dict()
        d["version"] = 1
        del d["stage"]
        con.execute(
            "INSERT INTO alerts VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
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
                a.detected_ns + i,
                json.dumps(d),
            ),
        )
    con.commit()
    con.close()
