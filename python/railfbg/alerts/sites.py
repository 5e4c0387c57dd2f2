"""Fleet view: alerts from different passes within a few metres of each other are one site.

Distance: great-circle metres when both alerts carry latitude/longitude, otherwise the difference
of ``odometer_m``. Comparing odometers across vehicles assumes they are line chainage (the
vehicle part resets odometry at known track references); alerts of different fleets are never
grouped together.

A *pass* is one vehicle going over the site: its alerts there separated by less than
``pass_gap_s`` are the same pass (left and right axle boxes, or a few wheelsets of one car, see
the same defect within seconds). A site is *confirmed* when at least ``confirm_vehicles``
distinct vehicles saw it, since one vehicle's repeated alerts may be its own fault (a flat
wheel) rather than the rail's.

Sites are built from the alerts that *stand* (:func:`standing`): an early alert that has been
concluded is replaced by its conclusion, a withdrawn conclusion and the early alert it revises add
nothing, and an early alert whose conclusion has not arrived yet counts, so that nothing is missed
while the conclusion is in flight. The rule looks only at the alerts given, whatever order they
came in; :class:`~railfbg.alerts.store.AlertStore` applies the same rule in SQL
(``HistoryFilter(current=True)``), which is what to use when the alerts given are a filtered part
of the store.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from railfbg.alerts.identity import AlertKey
from railfbg.alerts.schema import Alert

EARTH_RADIUS_M = 6_371_008.8


def conclusions(alerts: Iterable[Alert]) -> dict[AlertKey, AlertKey]:
    """Map the key of each of ``alerts`` that another of them concludes to that one's key.

    A conclusion counts only for an alert of its own fleet and vehicle (one car cannot withdraw
    another's alert), so both keys share fleet and vehicle. Should a sender ever conclude one
    alert twice, the earliest conclusion (by detection time, then id) is the one, so the answer
    does not depend on arrival order. This is the store's ``revised_by``
    (:meth:`~railfbg.alerts.store.AlertStore.history`), which gives the concluding id.
    """
    items = list(alerts)
    # Plain tuples while scanning (this runs over every alert on each regrouping); AlertKeys
    # only for the few conclusions found.
    present = {(a.fleet, a.vehicle, a.id) for a in items}
    best: dict[tuple[str, str, str], Alert] = {}
    for a in items:
        if a.revises is None:
            continue
        k = (a.fleet, a.vehicle, a.revises)
        if k not in present:
            continue
        held = best.get(k)
        if held is None or (a.detected_ns, a.id) < (held.detected_ns, held.id):
            best[k] = a
    return {AlertKey(*revised): AlertKey.of(a) for revised, a in best.items()}


def standing(alerts: Sequence[Alert]) -> list[Alert]:
    """The alerts that stand now: not concluded by another of ``alerts`` and not withdrawn."""
    revised: set[tuple[str, str, str]] = set()
    for a in alerts:
        if a.revises is not None:
            revised.add((a.fleet, a.vehicle, a.revises))
    return [
        a for a in alerts if a.stage != "withdrawn" and (a.fleet, a.vehicle, a.id) not in revised
    ]


def distance_m(a: Alert, b_odometer_m: float, b_lat: float | None, b_lon: float | None) -> float:
    """Distance from alert ``a`` to a point, in metres (see the module docstring)."""
    p = a.position
    if p.lat_deg is not None and p.lon_deg is not None and b_lat is not None and b_lon is not None:
        phi1, phi2 = math.radians(p.lat_deg), math.radians(b_lat)
        dphi = phi2 - phi1
        dlmb = math.radians(b_lon - p.lon_deg)
        h = math.sin(dphi / 2) ** 2 + math.cos(phi1) * math.cos(phi2) * math.sin(dlmb / 2) ** 2
        return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))
    return abs(p.odometer_m - b_odometer_m)


@dataclass
class Site:
    """A place on the line with alerts from one or more passes.

    ``odometer_m``/``lat_deg``/``lon_deg`` are the means of its alerts (lat/lon over those that
    have them); times are UTC ns.
    """

    fleet: str
    odometer_m: float
    lat_deg: float | None
    lon_deg: float | None
    kind: str
    alerts: int
    vehicles: int
    passes: int
    confirmed: bool
    max_score: float
    first_ns: int
    last_ns: int
    alert_ids: list[str] = field(default_factory=list, repr=False)
    # The same alerts as ``fleet/vehicle/id`` (railfbg.alerts.identity): ids alone are per car,
    # so two cars' alerts in one site may share an id.
    alert_keys: list[str] = field(default_factory=list, repr=False)


@dataclass
class _Acc:
    fleet: str
    members: list[Alert] = field(default_factory=list)
    odo_sum: float = 0.0
    lat_sum: float = 0.0
    lon_sum: float = 0.0
    n_geo: int = 0

    def centre(self) -> tuple[float, float | None, float | None]:
        n = len(self.members)
        if self.n_geo:
            return self.odo_sum / n, self.lat_sum / self.n_geo, self.lon_sum / self.n_geo
        return self.odo_sum / n, None, None

    def add(self, a: Alert) -> None:
        self.members.append(a)
        self.odo_sum += a.position.odometer_m
        if a.position.lat_deg is not None and a.position.lon_deg is not None:
            self.lat_sum += a.position.lat_deg
            self.lon_sum += a.position.lon_deg
            self.n_geo += 1


def group_sites(
    alerts: Iterable[Alert],
    radius_m: float = 5.0,
    pass_gap_s: float = 60.0,
    confirm_vehicles: int = 2,
) -> list[Site]:
    """Group the alerts that stand (:func:`standing`) into sites: each alert joins the nearest
    site whose centre is within ``radius_m`` (alerts taken in detection order, so the result does
    not depend on the order they were stored in), else starts a new one. Sites are returned by
    position."""
    if radius_m <= 0:
        raise ValueError(f"site radius must be > 0 m, got {radius_m}")
    alerts = standing(list(alerts))
    accs: list[_Acc] = []
    # Grid indexes so that each alert looks only at sites that can be within radius_m: all
    # sites by odometer cell (odometer distance), sites with lat/lon also by latitude band
    # (great-circle distance cannot be below the latitude difference). Both are exact.
    band_deg = math.degrees(radius_m / EARTH_RADIUS_M)
    by_cell: dict[tuple[str, int], set[int]] = {}
    by_band: dict[tuple[str, int], set[int]] = {}
    where: list[tuple[int, int | None]] = []

    def cells(acc: _Acc) -> tuple[int, int | None]:
        odo, lat, _ = acc.centre()
        return math.floor(odo / radius_m), None if lat is None else math.floor(lat / band_deg)

    for a in sorted(alerts, key=lambda x: (x.detected_ns, x.id, x.fleet, x.vehicle)):
        cell = math.floor(a.position.odometer_m / radius_m)
        geo = a.position.lat_deg is not None and a.position.lon_deg is not None
        candidates: set[int] = set()
        for c in (cell - 1, cell, cell + 1):
            candidates |= by_cell.get((a.fleet, c), set())
        if geo:
            assert a.position.lat_deg is not None
            band = math.floor(a.position.lat_deg / band_deg)
            # A geo alert measures geo sites by great circle, so odometer neighbours with a
            # lat/lon centre are not the right candidates; those come from the bands.
            candidates = {k for k in candidates if accs[k].n_geo == 0}
            for b in (band - 1, band, band + 1):
                candidates |= by_band.get((a.fleet, b), set())
        best: int | None = None
        best_d = radius_m
        for k in sorted(candidates):
            d = distance_m(a, *accs[k].centre())
            if d <= best_d:
                best, best_d = k, d
        if best is None:
            accs.append(_Acc(a.fleet))
            where.append((0, None))
            best = len(accs) - 1
        else:
            old_cell, old_band = where[best]
            by_cell[(a.fleet, old_cell)].discard(best)
            if old_band is not None:
                by_band[(a.fleet, old_band)].discard(best)
        acc = accs[best]
        acc.add(a)
        new_cell, new_band = cells(acc)
        where[best] = (new_cell, new_band)
        by_cell.setdefault((a.fleet, new_cell), set()).add(best)
        if new_band is not None:
            by_band.setdefault((a.fleet, new_band), set()).add(best)
    gap_ns = int(pass_gap_s * 1e9)
    sites: list[Site] = []
    for acc in accs:
        passes = 0
        by_vehicle: dict[str, list[int]] = {}
        for a in acc.members:
            by_vehicle.setdefault(a.vehicle, []).append(a.detected_ns)
        for times in by_vehicle.values():
            times.sort()
            passes += 1 + sum(1 for t0, t1 in itertools.pairwise(times) if t1 - t0 >= gap_ns)
        odo, lat, lon = acc.centre()
        sites.append(
            Site(
                fleet=acc.fleet,
                odometer_m=odo,
                lat_deg=lat,
                lon_deg=lon,
                kind="break" if any(a.kind == "break" for a in acc.members) else "crack",
                alerts=len(acc.members),
                vehicles=len(by_vehicle),
                passes=passes,
                confirmed=len(by_vehicle) >= confirm_vehicles,
                max_score=max(a.score for a in acc.members),
                first_ns=min(a.detected_ns for a in acc.members),
                last_ns=max(a.detected_ns for a in acc.members),
                alert_ids=sorted(a.id for a in acc.members),
                # AlertKey.ref, spelled out: this runs for every alert on each regrouping.
                alert_keys=sorted(f"{a.fleet}/{a.vehicle}/{a.id}" for a in acc.members),
            )
        )
    sites.sort(key=lambda s: (s.fleet, s.odometer_m))
    return sites
