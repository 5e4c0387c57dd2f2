"""The JSON API's requests and answers, without HTTP: parameter validation and the documents.

Every query parameter is checked here against a fixed list; a bad one raises :class:`ApiError`
(status 400) naming the parameter and what it accepts, an unknown id raises 404. Nothing from a
request reaches SQL: lists are filtered in memory from the :class:`~railfbg.dashboard.view.Snapshot`
and the one lookup by key is bound parameters.

Alerts and sites are named by the ``fleet/vehicle/id`` ref (railfbg.alerts.identity). A bare id
is still accepted where it names one alert; when two cars sent that id it is refused with 409
listing the refs to use instead (:func:`resolve`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from railfbg.alerts.bounds import KINDS, STAGES
from railfbg.alerts.history import HistoryFilter
from railfbg.dashboard.fleetmap import ORIGINS
from railfbg.dashboard.labels import STATUSES, validate_label
from railfbg.dashboard.view import AlertRow, FleetView, SiteView, Snapshot
from railfbg.errors import RailfbgError

MAX_LIMIT = 1000
DEFAULT_LIMIT = 100
MAX_BODY_BYTES = 16 * 1024
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
LABEL_FILTERS = (*STATUSES, "none")
SITE_SIDES = ("defect", "known")
MAX_FEATURES = 10_000
DEFAULT_FEATURES = 1000


class ApiError(RailfbgError):
    """A request the API refuses: ``status`` is the HTTP status, ``message`` says why."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _one(params: Mapping[str, list[str]], name: str) -> str | None:
    vals = params.get(name)
    if not vals:
        return None
    if len(vals) > 1:
        raise ApiError(400, f"parameter {name} given {len(vals)} times, expected once")
    return vals[0] if vals[0] != "" else None


def _int(params: Mapping[str, list[str]], name: str, lo: int, hi: int) -> int | None:
    v = _one(params, name)
    if v is None:
        return None
    if not re.fullmatch(r"-?[0-9]{1,20}", v):
        raise ApiError(400, f"parameter {name}={v!r} is not an integer")
    n = int(v)
    if not lo <= n <= hi:
        raise ApiError(400, f"parameter {name}={n} is out of range [{lo}, {hi}]")
    return n


def _float(params: Mapping[str, list[str]], name: str) -> float | None:
    v = _one(params, name)
    if v is None:
        return None
    try:
        f = float(v)
    except ValueError:
        raise ApiError(400, f"parameter {name}={v!r} is not a number") from None
    if not math.isfinite(f):
        raise ApiError(400, f"parameter {name}={v!r} must be finite")
    return f


def _choice(params: Mapping[str, list[str]], name: str, allowed: tuple[str, ...]) -> str | None:
    v = _one(params, name)
    if v is not None and v not in allowed:
        raise ApiError(400, f"parameter {name}={v!r} is not one of {list(allowed)}")
    return v


def _segment(params: Mapping[str, list[str]], name: str) -> str | None:
    v = _one(params, name)
    if v is not None and not _SEGMENT.match(v):
        raise ApiError(400, f"parameter {name}={v!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return v


def _bool(params: Mapping[str, list[str]], name: str) -> bool | None:
    v = _one(params, name)
    if v is None:
        return None
    if v in ("true", "1", "yes"):
        return True
    if v in ("false", "0", "no"):
        return False
    raise ApiError(400, f"parameter {name}={v!r} must be true or false")


def _only(params: Mapping[str, list[str]], known: set[str]) -> None:
    for k in params:
        if k not in known:
            raise ApiError(400, f"unknown parameter {k!r} (known: {sorted(known)})")


_NS_MAX = 2**63 - 1


@dataclass(frozen=True)
class AlertQuery:
    """Filters of ``GET /api/alerts`` (times UTC ns inclusive, odometer m inclusive)."""

    fleet: str | None = None
    vehicle: str | None = None
    kind: str | None = None
    since_ns: int | None = None
    until_ns: int | None = None
    from_m: float | None = None
    to_m: float | None = None
    confirmed: bool | None = None
    label: str | None = None
    stage: str | None = None
    current: bool | None = None
    before_seq: int | None = None
    after_seq: int | None = None
    limit: int = DEFAULT_LIMIT

    @staticmethod
    def parse(params: Mapping[str, list[str]]) -> AlertQuery:
        """Validate query parameters; ApiError(400) names the first bad one."""
        _only(params, {f for f in AlertQuery.__dataclass_fields__})
        q = AlertQuery(
            fleet=_segment(params, "fleet"),
            vehicle=_segment(params, "vehicle"),
            kind=_choice(params, "kind", KINDS),
            since_ns=_int(params, "since_ns", 0, _NS_MAX),
            until_ns=_int(params, "until_ns", 0, _NS_MAX),
            from_m=_float(params, "from_m"),
            to_m=_float(params, "to_m"),
            confirmed=_bool(params, "confirmed"),
            label=_choice(params, "label", LABEL_FILTERS),
            stage=_choice(params, "stage", STAGES),
            current=_bool(params, "current"),
            before_seq=_int(params, "before_seq", 0, _NS_MAX),
            after_seq=_int(params, "after_seq", 0, _NS_MAX),
            limit=_int(params, "limit", 1, MAX_LIMIT) or DEFAULT_LIMIT,
        )
        if q.since_ns is not None and q.until_ns is not None and q.since_ns > q.until_ns:
            raise ApiError(400, f"since_ns={q.since_ns} is after until_ns={q.until_ns}")
        if q.from_m is not None and q.to_m is not None and q.from_m > q.to_m:
            raise ApiError(400, f"from_m={q.from_m} is beyond to_m={q.to_m}")
        return q

    def history_filter(self) -> HistoryFilter:
        """The filters the store has too (fleet, vehicle, kind, stage, current, time and
        odometer bounds): one set of rules for both (railfbg.alerts.history)."""
        return HistoryFilter(
            fleet=self.fleet,
            vehicle=self.vehicle,
            kind=self.kind,
            since_ns=self.since_ns,
            until_ns=self.until_ns,
            from_m=self.from_m,
            to_m=self.to_m,
            stage=self.stage,
            current=self.current,
        )

    def matches(self, r: AlertRow, site: SiteView | None, revised_by: str | None = None) -> bool:
        """Whether alert ``r`` (in ``site``, concluded by ``revised_by``) passes every filter:
        the store's rules (:meth:`history_filter`), then the dashboard's own (sequence numbers,
        site confirmation and label).

        ``current``: the alert stands now (not concluded by another alert, not withdrawn).
        """
        if not self.history_filter().matches(r, revised_by):
            return False
        if self.before_seq is not None and r.seq >= self.before_seq:
            return False
        if self.after_seq is not None and r.seq <= self.after_seq:
            return False
        if self.confirmed is not None and (site is not None and site.site.confirmed) != (
            self.confirmed
        ):
            return False
        if self.label is not None:
            status = site.label.status if site is not None and site.label is not None else "none"
            if status != self.label:
                return False
        return True


def alert_summary(
    r: AlertRow, site: SiteView | None, revised_by: str | None = None
) -> dict[str, Any]:
    """An alert as the list shows it: its ``key`` (``fleet/vehicle/id``), its columns (``stage``
    and ``revises`` among them), the alert concluding it (``revised_by``, the argument, is its
    ref; the document gives its id as ``revised_by`` and its ref as ``revised_by_key``), its
    site's id, confirmation and label."""
    d = dict(vars(r))  # flat dataclass: a copy of its fields, without asdict's deep copy
    d["key"] = d.pop("ref")
    # The same car's: the ref's id is what follows fleet/vehicle/ (railfbg.alerts.identity).
    d["revised_by"] = None if revised_by is None else revised_by.split("/", 2)[2]
    d["revised_by_key"] = revised_by
    d["site_id"] = None if site is None else site.site_id
    d["confirmed"] = site is not None and site.site.confirmed
    d["label"] = None if site is None or site.label is None else site.label.status
    return d


def list_alerts(snap: Snapshot, params: Mapping[str, list[str]]) -> dict[str, Any]:
    """``GET /api/alerts``: newest detection first."""
    q = AlertQuery.parse(params)
    if q == AlertQuery(limit=q.limit):
        page, matched = snap.newest[: q.limit], len(snap.newest)
    else:
        page, matched = [], 0
        for r in snap.newest:
            if q.matches(r, snap.site_of.get(r.ref), snap.revised_by.get(r.ref)):
                matched += 1
                if len(page) < q.limit:
                    page.append(r)
    return {
        "seq": snap.seq,
        "total": len(snap.rows),
        "matched": matched,
        "alerts": [
            alert_summary(r, snap.site_of.get(r.ref), snap.revised_by.get(r.ref)) for r in page
        ],
        "vehicles": snap.vehicles,
    }


def list_sites(snap: Snapshot, params: Mapping[str, list[str]]) -> dict[str, Any]:
    """``GET /api/sites``: by fleet, then position along the line. ``side`` keeps the defect
    sites or the known features only (docs/dashboard.md); the answer also has the fleet maps'
    summaries and the maps' defect sites that no alert site lies on."""
    _only(params, {"fleet", "vehicle", "kind", "confirmed", "label", "side"})
    fleet = _segment(params, "fleet")
    vehicle = _segment(params, "vehicle")
    kind = _choice(params, "kind", KINDS)
    confirmed = _bool(params, "confirmed")
    label = _choice(params, "label", LABEL_FILTERS)
    side = _choice(params, "side", SITE_SIDES)
    out = []
    for v in snap.sites:
        if fleet is not None and v.site.fleet != fleet:
            continue
        if vehicle is not None and vehicle not in v.vehicle_names:
            continue
        if kind is not None and v.site.kind != kind:
            continue
        if confirmed is not None and v.site.confirmed != confirmed:
            continue
        if label is not None and (v.label.status if v.label else "none") != label:
            continue
        if side is not None and v.side.side != side:
            continue
        out.append(v.to_dict())
    # Map-only defect sites have no alerts, vehicles or marks: only fleet and kind apply.
    plain = vehicle is None and confirmed is None and label is None and side != "known"
    map_defects = [
        m.to_dict()
        for m in snap.map_defects
        if plain and (fleet is None or m.fleet == fleet) and (kind is None or m.kind == kind)
    ]
    return {
        "seq": snap.seq,
        "total": len(snap.sites),
        "sites": out,
        "maps": _maps(snap, fleet),
        "map_defects": map_defects,
    }


def _maps(snap: Snapshot, fleet: str | None) -> list[dict[str, Any]]:
    return [m.summary() for f, m in sorted(snap.maps.items()) if fleet is None or f == fleet]


def list_features(snap: Snapshot, params: Mapping[str, list[str]]) -> dict[str, Any]:
    """``GET /api/features``: the known features of the fleet maps (assets, learned, marked),
    by fleet and chainage, each with ``alert_sites`` (the site_ids of the alert sites shown as
    known because they lie on it)."""
    _only(params, {"fleet", "source", "kind", "from_m", "to_m", "limit"})
    fleet = _segment(params, "fleet")
    source = _choice(params, "source", ORIGINS)
    kind = _one(params, "kind")  # an asset register's kind: any name, compared exactly
    if kind is not None and len(kind) > 64:
        raise ApiError(400, "parameter kind must be at most 64 characters")
    from_m, to_m = _float(params, "from_m"), _float(params, "to_m")
    if from_m is not None and to_m is not None and from_m > to_m:
        raise ApiError(400, f"from_m={from_m} is beyond to_m={to_m}")
    limit = _int(params, "limit", 1, MAX_FEATURES) or DEFAULT_FEATURES
    out: list[dict[str, Any]] = []
    matched = 0
    for m, on in snap.features:
        if (
            (fleet is not None and m.fleet != fleet)
            or (source is not None and m.origin != source)
            or (kind is not None and m.kind != kind)
            or (from_m is not None and m.chainage_m < from_m)
            or (to_m is not None and m.chainage_m > to_m)
        ):
            continue
        matched += 1
        if len(out) < limit:
            d = m.to_dict()
            d["alert_sites"] = on
            out.append(d)
    return {
        "maps": _maps(snap, fleet),
        "total": len(snap.features),
        "matched": matched,
        "features": out,
    }


def get_site(snap: Snapshot, site_id: str) -> dict[str, Any]:
    """``GET /api/sites/{site_id}``."""
    v = _site(snap, site_id)
    d = v.to_dict()
    d["alerts_detail"] = [
        alert_summary(snap.by_key[k], v, snap.revised_by.get(k))
        for k in v.site.alert_keys
        if k in snap.by_key
    ]
    return d


def resolve(snap: Snapshot, ident: str) -> AlertRow:
    """The alert named by ``ident``: its ``fleet/vehicle/id`` ref, or a bare id only one car
    sent. ApiError 404 (no such alert) or 409 (several cars sent that id: use a ref)."""
    row = snap.by_key.get(ident)
    if row is not None:
        return row
    rows = snap.by_id.get(ident, [])
    if not rows:
        raise ApiError(404, f"no alert {ident!r}")
    if len(rows) > 1:
        refs = ", ".join(r.ref for r in rows)
        raise ApiError(
            409,
            f"alert id {ident!r} was sent by {len(rows)} vehicles ({refs}): "
            "name one as fleet/vehicle/id",
        )
    return rows[0]


def _site(snap: Snapshot, site_id: str) -> SiteView:
    # A site is named by one of its alerts (its first one's ref is its site_id); a bare id,
    # from links and labels made before per-car keys, works while only one car sent it.
    try:
        site_id = resolve(snap, site_id).ref
    except ApiError as exc:
        if exc.status != 404:
            raise
        raise ApiError(404, f"no site {site_id!r}") from None
    v = snap.site_by_id.get(site_id)
    if v is None:
        # A label's anchor may since have become a later member of a site: find that site.
        v = snap.site_of.get(site_id)
    if v is None and site_id in snap.revised_by:
        # An early alert's site is now its conclusion's (none if that was a withdrawal).
        v = snap.site_of.get(snap.revised_by[site_id])
    if v is None:
        raise ApiError(404, f"no site {site_id!r}")
    return v


def get_alert(view: FleetView, ident: str) -> dict[str, Any]:
    """``GET /api/alerts/{fleet}/{vehicle}/{id}`` (or ``/api/alerts/{id}`` when one car sent
    that id, see :func:`resolve`): the stored alert in full, its site and the plot data."""
    from railfbg.dashboard.signal import signal_of

    snap = view.snapshot()
    key = resolve(snap, ident).key
    found = view.alert(key)
    if found is None:
        raise ApiError(404, f"no alert {key.ref!r}")
    row, alert = found
    site = snap.site_of.get(row.ref)
    d = alert_summary(row, site, snap.revised_by.get(row.ref))
    # What this alert concludes and what concludes it, as the list shows them (None if absent).
    revises = None if row.revises is None else f"{row.fleet}/{row.vehicle}/{row.revises}"
    for name, other_ref in (("revises_alert", revises), ("revised_by_alert", d["revised_by_key"])):
        other = snap.by_key.get(other_ref) if other_ref is not None else None
        d[name] = (
            None
            if other is None
            else alert_summary(other, snap.site_of.get(other.ref), snap.revised_by.get(other.ref))
        )
    d["alert"] = alert.to_dict()
    d["alert"]["excerpt"].pop("samples", None)  # they are in "signal", once
    d["site"] = None if site is None else site.to_dict()
    d["signal"] = signal_of(alert)
    return d


def post_label(view: FleetView, site_id: str, body: bytes) -> dict[str, Any]:
    """``POST /api/sites/{site_id}/label`` with ``{"status", "note", "by"}``."""
    try:
        doc = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ApiError(400, f"body is not UTF-8 JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ApiError(400, "body must be a JSON object")
    unknown = set(doc) - {"status", "note", "by"}
    if unknown:
        raise ApiError(400, f"unknown field(s) {sorted(unknown)} (known: by, note, status)")
    try:
        status, note, by = validate_label(doc.get("status"), doc.get("note"), doc.get("by"))
    except ValueError as exc:
        raise ApiError(400, str(exc)) from None
    v = _site(view.snapshot(), site_id)
    s = v.site
    lab = view.labels.add(
        site_id=v.site_id,
        fleet=s.fleet,
        odometer_m=s.odometer_m,
        lat_deg=s.lat_deg,
        lon_deg=s.lon_deg,
        alert_ids=list(s.alert_keys),
        status=status,
        note=note,
        by=by,
    )
    return lab.to_dict()


def list_labels(view: FleetView, params: Mapping[str, list[str]]) -> dict[str, Any]:
    """``GET /api/labels``: label history, newest first."""
    _only(params, {"limit"})
    limit = _int(params, "limit", 1, 100_000) or 1000
    return {"labels": [lab.to_dict() for lab in view.labels.all(limit)]}


EXPORT_FIELDS = (
    "alert_id",
    "label",
    "site_id",
    "labelled_ns",
    "by",
    "note",
    "fleet",
    "vehicle",
    "side",
    "kind",
    "stage",
    "score",
    "detected_ns",
    "odometer_m",
    "lat_deg",
    "lon_deg",
    "speed_mps",
    "model_version",
    "threshold_version",
)


def export_rows(snap: Snapshot) -> list[dict[str, Any]]:
    """Training feedback: one row per alert of every labelled site, with the site's current label.

    A site's current alerts are used (not the snapshot at labelling time), so alerts that joined
    a site after it was marked carry the mark too; alerts are by detection time.
    """
    out: list[dict[str, Any]] = []
    for v in snap.sites:
        if v.label is None:
            continue
        rows = sorted(
            (snap.by_key[k] for k in v.site.alert_keys if k in snap.by_key),
            key=lambda r: (r.detected_ns, r.id, r.vehicle),
        )
        for r in rows:
            out.append(
                {
                    "alert_id": r.id,
                    "label": v.label.status,
                    "site_id": v.site_id,
                    "labelled_ns": v.label.labelled_ns,
                    "by": v.label.by,
                    "note": v.label.note,
                    "fleet": r.fleet,
                    "vehicle": r.vehicle,
                    "side": r.side,
                    "kind": r.kind,
                    "stage": r.stage,
                    "score": r.score,
                    "detected_ns": r.detected_ns,
                    "odometer_m": r.odometer_m,
                    "lat_deg": r.lat_deg,
                    "lon_deg": r.lon_deg,
                    "speed_mps": r.speed_mps,
                    "model_version": r.model_version,
                    "threshold_version": r.threshold_version,
                }
            )
    return out


def _csv_cell(v: Any) -> Any:
    # A cell starting with = + - @ is a formula to a spreadsheet; notes and names come from
    # people and alert fields from the field, so quote those (OWASP "CSV injection").
    if isinstance(v, str) and v[:1] in ("=", "+", "-", "@", "\t", "\r"):
        return "'" + v
    return "" if v is None else v


def export_labels(snap: Snapshot, params: Mapping[str, list[str]]) -> tuple[str, bytes, str]:
    """``GET /api/labels/export?format=csv|jsonl``: (content type, body, file name)."""
    _only(params, {"format"})
    fmt = _choice(params, "format", ("csv", "jsonl")) or "jsonl"
    rows = export_rows(snap)
    if fmt == "jsonl":
        body = "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in rows)
        return "application/x-ndjson; charset=utf-8", body.encode(), "railfbg-labels.jsonl"
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=EXPORT_FIELDS, lineterminator="\r\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_cell(v) for k, v in r.items()})
    return "text/csv; charset=utf-8", buf.getvalue().encode(), "railfbg-labels.csv"
