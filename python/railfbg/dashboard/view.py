"""What the dashboard shows, read from the collector's store: alert summaries, sites, labels.

The collector writes the ``alerts`` table from another connection (often another process), so
this module keeps its own read connection and an in-memory snapshot that is brought up to date
only when the table changed: new rows are read by ``rowid`` (SQLite's insertion order, which is
what "new since" means to a person watching), and sites are regrouped with the alerts part's own
:func:`~railfbg.alerts.sites.group_sites` over light :class:`Alert` objects built from the
indexed columns, so that the excerpts (up to ~25 kB of JSON each) are parsed only for the one
alert a page shows.

Early alerts and their conclusions (docs/alerts.md): every alert is a row of the list, with
``stage``, ``revises`` and ``revised_by`` (found from the rows, so it is the same whichever of a
pair was stored first); sites hold only the alerts that stand, as the alerts part's own rule
says, and a label anchored to an early alert follows it to the alert that concluded it.

Identity (docs/alerts.md): an alert is its (fleet, vehicle, id), not its id, since two cars may
send the same id. The snapshot keys everything by the ``fleet/vehicle/id`` ref
(:class:`~railfbg.alerts.identity.AlertKey`); ``by_id`` lists the alerts sharing each bare id, for
the old id-only routes.

Track memory (docs/dashboard.md, "Known features"): the snapshot also holds each fleet's map
from the ``fleet_maps`` table (railfbg.dashboard.fleetmap) and puts every site on the defect or
the known side. The snapshot is rebuilt when alerts, labels or a map's version change; only a
change of the alerts regroups the sites, and a map is parsed again only when its version moved.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from railfbg.alerts.identity import AlertKey
from railfbg.alerts.schema import Alert, Excerpt, Position, alert_from_dict
from railfbg.alerts.sites import Site, conclusions, group_sites
from railfbg.dashboard.fleetmap import (
    DEFECT,
    FleetMapView,
    MapCache,
    MapSite,
    Side,
    fleet_map_versions,
    side_of,
)
from railfbg.dashboard.labels import Label, LabelStore

MapVersions = tuple[tuple[str, int], ...]
"""(fleet, map version) of every fleet map, by fleet: changes when any map does."""

_COLUMNS = (
    "rowid, id, fleet, vehicle, side, kind, score, detected_ns, odometer_m, lat_deg, lon_deg, "
    "speed_mps, model_version, threshold_version, received_ns"
)
# A file the collector has not opened since schema version 2 lacks these columns; this side is
# read-only and cannot migrate it, so it reads every row as a final alert that revises nothing.
_LIFECYCLE = ", stage, revises"
_NO_LIFECYCLE = ", 'final', NULL"


@dataclass(frozen=True)
class AlertRow:
    """An alert without its excerpt. ``seq`` is its insertion number in the store (rowid)."""

    seq: int
    id: str
    fleet: str
    vehicle: str
    side: str
    kind: str
    score: float
    detected_ns: int
    odometer_m: float
    lat_deg: float | None
    lon_deg: float | None
    speed_mps: float
    model_version: str
    threshold_version: str
    received_ns: int
    stage: str = "final"
    revises: str | None = None
    # Its identity as ``fleet/vehicle/id`` (AlertKey.ref), made once: every list request and
    # snapshot rebuild looks rows up by it.
    ref: str = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ref", f"{self.fleet}/{self.vehicle}/{self.id}")

    @property
    def key(self) -> AlertKey:
        """Its identity: (fleet, vehicle, id)."""
        return AlertKey(self.fleet, self.vehicle, self.id)

    def light_alert(self) -> Alert:
        """An :class:`Alert` with an empty excerpt, enough for site grouping."""
        return Alert(
            id=self.id,
            fleet=self.fleet,
            vehicle=self.vehicle,
            side=self.side,
            kind=self.kind,
            score=self.score,
            detected_ns=self.detected_ns,
            position=Position(self.odometer_m, self.lat_deg, self.lon_deg),
            speed_mps=self.speed_mps,
            model_version=self.model_version,
            threshold_version=self.threshold_version,
            excerpt=Excerpt(fs_hz=1.0, t0_ns=0),
            stage=self.stage,
            revises=self.revises,
        )


@dataclass
class SiteView:
    """A site as the dashboard shows it: the grouped :class:`Site`, its id, vehicles, label.

    ``site_id`` is the ``fleet/vehicle/id`` ref of the site's earliest alert (see
    :mod:`railfbg.dashboard.labels`).
    """

    site_id: str
    site: Site
    vehicle_names: list[str]
    label: Label | None = None
    side: Side = DEFECT
    """Defect or known feature (railfbg.dashboard.fleetmap.side_of)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (times UTC ns, positions m / degrees)."""
        s = self.site
        return {
            "site_id": self.site_id,
            "fleet": s.fleet,
            "odometer_m": s.odometer_m,
            "lat_deg": s.lat_deg,
            "lon_deg": s.lon_deg,
            "kind": s.kind,
            "alerts": s.alerts,
            "vehicles": s.vehicles,
            "vehicle_names": self.vehicle_names,
            "passes": s.passes,
            "confirmed": s.confirmed,
            "max_score": s.max_score,
            "first_ns": s.first_ns,
            "last_ns": s.last_ns,
            "alert_ids": s.alert_ids,
            "alert_keys": s.alert_keys,
            "label": None if self.label is None else self.label.to_dict(),
            **self.side.to_dict(),
        }


@dataclass
class Snapshot:
    """Everything the list pages need, consistent with one state of the store."""

    rows: list[AlertRow] = field(default_factory=list)  # by seq, oldest first
    lights: list[Alert] = field(default_factory=list)  # rows[i].light_alert(), kept for reuse
    newest: list[AlertRow] = field(default_factory=list)  # by detection, newest first
    by_key: dict[str, AlertRow] = field(default_factory=dict)  # alert ref -> its row
    by_id: dict[str, list[AlertRow]] = field(default_factory=dict)  # bare id -> rows, by seq
    sites: list[SiteView] = field(default_factory=list)  # by fleet, then odometer
    site_of: dict[str, SiteView] = field(default_factory=dict)  # alert ref -> its site
    site_by_id: dict[str, SiteView] = field(default_factory=dict)  # site_id (a ref) -> site
    vehicles: list[str] = field(default_factory=list)  # every vehicle with an alert, sorted
    revised_by: dict[str, str] = field(default_factory=dict)  # alert ref -> ref concluding it
    seq: int = 0  # newest alert rowid included
    label_n: int = 0  # newest label included
    maps: dict[str, FleetMapView] = field(default_factory=dict)  # fleet -> its map
    map_versions: MapVersions = ()
    # Every fleet's known features (benign map sites, by fleet then chainage), each with the
    # site_ids of the alert sites on the known side that lie on it.
    features: list[tuple[MapSite, list[str]]] = field(default_factory=list)
    # Defect sites of the maps that no alert site lies on (e.g. alerts pruned from the file).
    map_defects: list[MapSite] = field(default_factory=list)


class FleetView:
    """Read side of the dashboard over one SQLite file (the collector's ``--db``)."""

    def __init__(self, path: str | Path, site_radius_m: float = 5.0) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(
                f"alert database {self.path} does not exist (railfbg collect --db creates it)"
            )
        if site_radius_m <= 0:
            raise ValueError(f"site radius must be > 0 m, got {site_radius_m}")
        self.site_radius_m = site_radius_m
        self.labels = LabelStore(self.path)
        try:
            self._db = sqlite3.connect(
                # as_uri() percent-encodes: a "?" or "#" in a file name must not end the path.
                self.path.resolve().as_uri() + "?mode=ro",
                uri=True,
                isolation_level=None,
                check_same_thread=False,
            )
            self._db.execute("PRAGMA busy_timeout=5000")
            self._db.execute("SELECT 1 FROM alerts LIMIT 1").fetchall()
            self._columns = _COLUMNS + self._lifecycle_columns()
        except sqlite3.Error as exc:
            raise OSError(f"alert database {self.path}: {exc}") from None
        self._lock = threading.Lock()  # the read connection
        self._build_lock = threading.Lock()  # one snapshot rebuild at a time
        self._snap = Snapshot()
        self._alert_count = 0
        self._maps = MapCache(str(self.path))

    def _lifecycle_columns(self) -> str:
        have = {str(r[1]) for r in self._db.execute("PRAGMA table_info(alerts)")}
        return _LIFECYCLE if {"stage", "revises"} <= have else _NO_LIFECYCLE

    def close(self) -> None:
        """Close both connections."""
        with self._lock:
            self._db.close()
        self.labels.close()

    def version(self) -> tuple[int, int, int, MapVersions]:
        """(newest alert rowid, alert count, newest label number, map versions): changes when
        anything does.

        The count is there because a rowid alone would miss a deletion followed by an insert.
        """
        with self._lock:
            seq, count = self._db.execute("SELECT MAX(rowid), COUNT(*) FROM alerts").fetchone()
            maps = tuple(fleet_map_versions(self._db).items())
        return int(seq or 0), int(count), self.labels.latest_n(), maps

    def snapshot(self) -> Snapshot:
        """The current snapshot, refreshed first if the store changed since the last one.

        One thread rebuilds at a time: the requests that arrive meanwhile (every open page
        refetches after a change) wait for that rebuild instead of each doing their own.
        """
        with self._build_lock:
            return self._refresh()

    def _refresh(self) -> Snapshot:
        seq, count, label_n, map_versions = self.version()
        with self._lock:
            snap = self._snap
            same_alerts = seq == snap.seq and count == self._alert_count
            if same_alerts and label_n == snap.label_n and map_versions == snap.map_versions:
                return snap
            maps = self._maps.refresh(self._db, dict(map_versions))
            if same_alerts:
                # Only a mark or a map changed: the sites stay grouped as they were.
                grouped = [v.site for v in snap.sites]
                new = self._build(
                    snap.rows, snap.lights, seq, label_n, maps, map_versions, grouped, snap
                )
                self._snap = new
                return new
            rows, lights = list(snap.rows), list(snap.lights)
            if count != len(rows) + self._new_rows(snap.seq, seq):
                # Rows went away (someone pruned the file): start over rather than guess.
                rows, lights = [], []
                start = 0
            else:
                start = snap.seq
            if self._columns.endswith(_NO_LIFECYCLE):
                # The collector may have migrated the file since we opened it.
                self._columns = _COLUMNS + self._lifecycle_columns()
            cur = self._db.execute(
                f"SELECT {self._columns} FROM alerts WHERE rowid > ? AND rowid <= ? ORDER BY rowid",
                (start, seq),
            )
            added = [AlertRow(*r) for r in cur]
        rows.extend(added)
        # Building an Alert costs more than grouping it: only the new rows get one.
        lights.extend(r.light_alert() for r in added)
        new = self._build(rows, lights, seq, label_n, maps, map_versions)
        with self._lock:
            self._snap = new
            self._alert_count = len(rows)
        return new

    def _new_rows(self, after: int, upto: int) -> int:
        row = self._db.execute(
            "SELECT COUNT(*) FROM alerts WHERE rowid > ? AND rowid <= ?", (after, upto)
        ).fetchone()
        return int(row[0])

    def _build(
        self,
        rows: list[AlertRow],
        lights: list[Alert],
        seq: int,
        label_n: int,
        maps: dict[str, FleetMapView],
        map_versions: MapVersions,
        grouped: list[Site] | None = None,
        same: Snapshot | None = None,
    ) -> Snapshot:
        """A snapshot of ``rows``; ``grouped`` and ``same`` (the snapshot whose alerts these
        are) save regrouping when only labels or maps changed."""
        if same is not None:
            by_key, by_id, revised_by = same.by_key, same.by_id, same.revised_by
        else:
            by_key = {r.ref: r for r in rows}
            by_id = {}
            for r in rows:
                by_id.setdefault(r.id, []).append(r)
            revised_by = {k.ref: v.ref for k, v in conclusions(lights).items()}
        if grouped is None:
            grouped = group_sites(lights, radius_m=self.site_radius_m)
        # Latest label per anchor alert ref; a site takes the newest among its alerts' anchors.
        latest: dict[str, Label] = {}
        for lab in reversed(self.labels.all()):
            anchor = lab.site_id
            if anchor not in by_key:
                # Written before alerts were keyed per car: the anchor is a bare id. It stands
                # for the one alert of the label's fleet with that id; if two cars of the fleet
                # sent it, which one was meant is unknown, and the label is left unattached.
                alike = [r for r in by_id.get(anchor, []) if r.fleet == lab.fleet]
                if len(alike) != 1:
                    continue
                anchor = alike[0].ref
            latest[anchor] = lab
        sites: list[SiteView] = []
        site_of: dict[str, SiteView] = {}
        for s in grouped:
            members = [by_key[k] for k in s.alert_keys if k in by_key]
            first = min(members, key=lambda r: (r.detected_ns, r.id, r.vehicle))
            # A label put on a site through an early alert stays with the alert concluding it.
            anchors = [*s.alert_keys]
            anchors += [
                f"{r.fleet}/{r.vehicle}/{r.revises}"
                for r in members
                if r.revises and revised_by.get(f"{r.fleet}/{r.vehicle}/{r.revises}") == r.ref
            ]
            found = [latest[k] for k in anchors if k in latest]
            label = max(found, key=lambda lab: lab.n) if found else None
            view = SiteView(
                site_id=first.ref,
                site=s,
                vehicle_names=sorted({r.vehicle for r in members}),
                label=label,
                side=side_of(
                    s.odometer_m,
                    None if label is None else label.status,
                    maps.get(s.fleet),
                    label is not None and s.last_ns > label.labelled_ns,
                ),
            )
            sites.append(view)
            for k in s.alert_keys:
                site_of[k] = view
        features, map_defects = _map_sides(sites, maps)
        return Snapshot(
            rows=rows,
            lights=lights,
            # Newest detection first; ties (one block's events) by insertion, newest first.
            newest=(
                same.newest
                if same is not None
                else sorted(rows, key=lambda r: (r.detected_ns, r.seq), reverse=True)
            ),
            by_key=by_key,
            by_id=by_id,
            sites=sites,
            site_of=site_of,
            site_by_id={v.site_id: v for v in sites},
            vehicles=sorted({r.vehicle for r in rows}),
            revised_by=revised_by,
            seq=seq,
            label_n=label_n,
            maps=maps,
            map_versions=map_versions,
            features=features,
            map_defects=map_defects,
        )

    def alert(self, key: AlertKey) -> tuple[AlertRow, Alert] | None:
        """The stored alert with this (fleet, vehicle, id), in full (excerpt included), or None."""
        snap = self.snapshot()
        row = snap.by_key.get(key.ref)
        if row is None:
            return None
        with self._lock:
            found = self._db.execute(
                "SELECT payload FROM alerts WHERE fleet = ? AND vehicle = ? AND id = ?",
                (key.fleet, key.vehicle, key.id),
            ).fetchone()
        if found is None:
            return None
        return row, alert_from_dict(json.loads(found[0]), stored=True)


def _map_sides(
    sites: list[SiteView], maps: dict[str, FleetMapView]
) -> tuple[list[tuple[MapSite, list[str]]], list[MapSite]]:
    """The maps' known features, each with the known alert sites lying on it, and the maps'
    defect sites that no alert site lies on."""
    on: dict[int, list[str]] = {}
    hit: set[int] = set()
    for v in sites:
        m = v.side.map_site
        if m is None:
            continue
        if v.side.side == "known" and m.origin != "defect":
            on.setdefault(id(m), []).append(v.site_id)
        hit.add(id(m))
    features = [(m, on.get(id(m), [])) for f in sorted(maps) for m in maps[f].benign]
    defects = [m for f in sorted(maps) for m in maps[f].defects if id(m) not in hit]
    return features, defects
