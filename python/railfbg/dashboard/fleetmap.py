"""The fleet's track maps as the Sites page shows them: known features apart from defects.

The collector keeps one map per fleet in its SQLite file (table ``fleet_maps``, written by the
collector and by ``railfbg trackmap import --db``; railfbg.detect.trackmap_commands holds the
rules). This module turns a fleet's row into what the page needs -- its benign sites (assets,
learned features, features people marked) and its defect sites, sorted by chainage so that an
alert site finds the map site it lies on by bisection (10 000 sites against 5 000 map sites
is 10 000 binary searches, not 50 million distance checks) -- and sorts the alert sites into
defects and known features (:func:`side_of`).

A row is parsed once per version: :class:`MapCache` keeps the last view of each fleet and
re-reads a row only when its version changed.
"""

from __future__ import annotations

import bisect
import math
import sqlite3
from dataclasses import dataclass, field
from typing import Any

from railfbg.dashboard.labels import KNOWN_STATUSES
from railfbg.detect.trackmap import Site as TrackSite
from railfbg.detect.trackmap import TrackMapError
from railfbg.detect.trackmap_commands import fleet_map_versions, read_fleet_map

__all__ = ["FleetMapView", "MapCache", "MapSite", "Side", "fleet_map_versions", "side_of"]

ORIGINS = ("asset", "learned", "marked")
"""Where a known feature comes from: the asset register, runs that saw it, or a person's mark
(a false alarm or known feature mark, whatever the site's first source)."""


@dataclass(frozen=True)
class MapSite:
    """One site of a fleet's map, as shown: ``chainage_m`` (m, the map's frame), ``rail``
    ("left", "right", "" unknown), ``kind``, ``origin`` (one of :data:`ORIGINS`, or "defect"),
    runs that saw it and passed it, ``confidence`` (0..1, railfbg.detect.TrackMap's), first and
    last sighting (UTC ns, None: never seen by a run)."""

    fleet: str
    chainage_m: float
    rail: str
    kind: str
    origin: str
    runs_seen: int
    runs_passed: int
    confidence: float
    first_seen_ns: int | None
    last_seen_ns: int | None

    @staticmethod
    def of(fleet: str, s: TrackSite) -> MapSite:
        origin = "defect" if s.is_defect else "marked" if s.marked_known else s.source
        return MapSite(
            fleet=fleet,
            chainage_m=s.chainage_m,
            rail=s.rail,
            kind=s.kind,
            origin=origin,
            runs_seen=s.runs_seen,
            runs_passed=s.runs_passed,
            confidence=round(s.confidence, 3),
            first_seen_ns=_ns(s.first_time),
            last_seen_ns=_ns(s.last_time),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "fleet": self.fleet,
            "chainage_m": self.chainage_m,
            "rail": self.rail,
            "kind": self.kind,
            "source": self.origin,
            "runs_seen": self.runs_seen,
            "runs_passed": self.runs_passed,
            "confidence": self.confidence,
            "first_seen_ns": self.first_seen_ns,
            "last_seen_ns": self.last_seen_ns,
        }


def _ns(t: float) -> int | None:
    return int(t * 1e9) if math.isfinite(t) else None


@dataclass
class FleetMapView:
    """A fleet's map: its row's ``version`` and ``updated_ns``, the map's ``runs`` and matching
    ``tolerance_m``, its benign sites and its defect sites (each by chainage). ``error`` says
    why a row could not be read (then there are no sites)."""

    fleet: str
    version: int
    updated_ns: int
    runs: int = 0
    tolerance_m: float = 0.0
    benign: list[MapSite] = field(default_factory=list)
    defects: list[MapSite] = field(default_factory=list)
    error: str | None = None
    _benign_m: list[float] = field(default_factory=list, repr=False)
    _defect_m: list[float] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        self._benign_m = [s.chainage_m for s in self.benign]
        self._defect_m = [s.chainage_m for s in self.defects]

    def nearest(self, position_m: float, defect: bool) -> MapSite | None:
        """The nearest benign (or defect) site within the map's tolerance of ``position_m``
        (m), whatever its rail: an alert site holds both axle boxes' alerts."""
        xs, sites = (self._defect_m, self.defects) if defect else (self._benign_m, self.benign)
        i = bisect.bisect_left(xs, position_m)
        best: MapSite | None = None
        for j in (i - 1, i):
            if 0 <= j < len(xs):
                d = abs(xs[j] - position_m)
                if d <= self.tolerance_m and (
                    best is None or d < abs(best.chainage_m - position_m)
                ):
                    best = sites[j]
        return best

    def summary(self) -> dict[str, Any]:
        """JSON-ready counts and state, without the sites."""
        origins = dict.fromkeys(ORIGINS, 0)
        for s in self.benign:
            origins[s.origin] += 1
        return {
            "fleet": self.fleet,
            "version": self.version,
            "updated_ns": self.updated_ns,
            "runs": self.runs,
            "tolerance_m": self.tolerance_m,
            "features": len(self.benign),
            "by_source": origins,
            "defects": len(self.defects),
            "error": self.error,
        }


def view_of_row(db: sqlite3.Connection, fleet: str, where: str) -> FleetMapView | None:
    """Read one fleet's row (None: no row any more). A row that is no map gives a view with
    ``error`` set, so that the page says so rather than failing."""
    try:
        found = read_fleet_map(db, fleet, where)
    except TrackMapError as exc:
        return FleetMapView(fleet, -1, 0, error=str(exc))
    if found is None:
        return None
    tm = found.map
    benign = [MapSite.of(fleet, s) for s in tm.sites if not s.is_defect]
    defects = [MapSite.of(fleet, s) for s in tm.sites if s.is_defect]
    return FleetMapView(
        fleet,
        found.version,
        found.updated_ns,
        runs=tm.runs,
        tolerance_m=tm.tolerance_m,
        benign=sorted(benign, key=lambda s: s.chainage_m),
        defects=sorted(defects, key=lambda s: s.chainage_m),
    )


class MapCache:
    """The last view of each fleet's map, re-read only when the row's version changed."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.maps: dict[str, FleetMapView] = {}

    def refresh(self, db: sqlite3.Connection, versions: dict[str, int]) -> dict[str, FleetMapView]:
        """Bring the views up to ``versions`` (fleet -> version, :func:`fleet_map_versions`)."""
        out: dict[str, FleetMapView] = {}
        for fleet, version in versions.items():
            held = self.maps.get(fleet)
            if held is not None and held.version == version and held.error is None:
                out[fleet] = held
                continue
            fresh = view_of_row(db, fleet, self.where)
            if fresh is not None:
                if fresh.error is not None:
                    fresh.version = version  # the row's, though its map could not be read
                out[fleet] = fresh
        self.maps = out
        return out


@dataclass(frozen=True)
class Side:
    """Where an alert site is shown: ``side`` "defect" or "known"; ``by`` says why it is known
    ("mark": a false alarm or known feature mark, "map": it lies on a known feature of the
    fleet's map), None on the defect side; ``map_site`` the map site it lies on, if any (a
    defect site of the map is preferred on the defect side, a benign one on the known side);
    ``reopened``: the site was marked false alarm, known feature or repaired, and an alert was
    detected there after the mark (a car alarmed again: the mark no longer settles it)."""

    side: str
    by: str | None
    map_site: MapSite | None
    reopened: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "side": self.side,
            "known_by": self.by,
            "map_site": None if self.map_site is None else self.map_site.to_dict(),
            "reopened": self.reopened,
        }


DEFECT = Side("defect", None, None)


def side_of(
    odometer_m: float,
    status: str | None,
    fmap: FleetMapView | None,
    alerted_since_mark: bool = False,
) -> Side:
    """Sort an alert site (its centre ``odometer_m``, its latest mark ``status``, whether one of
    its alerts was detected after that mark) by the rules of docs/dashboard.md: a false alarm
    or known feature mark puts it on the known side, unless a car alarmed there after the mark
    (then it is a defect again, ``reopened``); a confirmed defect or repaired mark keeps it a
    defect; unmarked (or inspected), it is known when it lies on a benign site of its fleet's
    map and no defect site of the map is within reach (a defect site is never hidden by a
    feature beside it), else a defect."""
    defect = None if fmap is None else fmap.nearest(odometer_m, defect=True)
    benign = None if fmap is None else fmap.nearest(odometer_m, defect=False)
    settled = status in (*KNOWN_STATUSES, "repaired")
    if status in KNOWN_STATUSES and not alerted_since_mark:
        return Side("known", "mark", benign)
    if status in (*KNOWN_STATUSES, "confirmed_defect", "repaired") or defect is not None:
        return Side("defect", None, defect or benign, settled and alerted_since_mark)
    if benign is not None:
        return Side("known", "map", benign)
    return DEFECT
