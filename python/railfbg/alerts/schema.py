"""The alert schema: what an edge computer tells the wayside about a defect it detected.

JSON on the wire, UTF-8, one object per zenoh sample. ``schema`` and ``version`` come first so a
reader can tell what it holds; a reader accepts any version >= 1 and ignores fields it does not
know (a newer edge may add some), but rejects a message whose required fields are missing or
malformed, with an :class:`AlertError` naming the field and the reason.

Units: times are integer nanoseconds since the Unix epoch (UTC), positions metres, speeds m/s,
the excerpt is acceleration in m/s^2 sampled at ``fs_hz``.

Version 2 adds an alert's lifecycle (docs/alerts.md): ``stage`` is one of :data:`STAGES` and is
always written; ``revises`` (the id of the early alert a concluding alert concludes) is written
when set. A message without ``stage`` (every version-1 sender) is a ``"final"`` alert that
revises nothing, which is what every alert meant before version 2.

Version 3 sends the excerpt compressed (``excerpt.f32z``: base64 of zlib-deflated little-endian
float32 samples) instead of a JSON list: a 500-sample excerpt is ~3 kB instead of ~10 kB and
decodes without parsing 500 JSON numbers. float32 keeps 24 bits of mantissa, more than the
interrogator's 16-bit counts carry, so nothing measured is lost. A reader accepts either form.

Every number and string has a bound (:func:`alert_from_dict` documents each), and
:func:`parse_alert` refuses what it cannot decode with an :class:`AlertError`, whatever the
bytes: the edge runs the very same function before an alert enters its outbox, so a car can
never queue what the wayside would refuse.
"""

from __future__ import annotations

import json
import math
import re
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from railfbg.alerts.bounds import (
    _MAX_INT_DIGITS,
    _PRINTABLE,
    _SEGMENT,
    ID_PATTERN,
    INT64_MAX,
    INT64_MIN,
    KINDS,
    MAX_ACCEL_MPS2,
    MAX_DETECTED_NS,
    MAX_EXCERPT,
    MAX_EXTRA_DEPTH,
    MAX_EXTRA_FIELDS,
    MAX_FS_HZ,
    MAX_KNOWN_SITE_M,
    MAX_ODOMETER_M,
    MAX_PAYLOAD_BYTES,
    MAX_SPEED_MPS,
    MAX_TEXT,
    MAX_VERSION,
    MIN_DETECTED_NS,
    SCHEMA,
    SIDES,
    STAGES,
    VERSION,
)
from railfbg.alerts.excerpt_codec import decode_samples, encode_samples
from railfbg.errors import RailfbgError


class AlertError(RailfbgError, ValueError):
    """An alert (or its key) that cannot be accepted; ``reason`` is a short machine-readable tag."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def check_segment(value: str, what: str) -> str:
    """Return ``value`` if it is usable as one key-expression segment, else raise ValueError."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ValueError(f"{what} {value!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return value


def alert_key(fleet: str, vehicle: str, side: str) -> str:
    """Key expression an alert is published on."""
    return f"railfbg/alert/{fleet}/{vehicle}/{side}"


def health_key(fleet: str, vehicle: str) -> str:
    """Key expression of a vehicle's heartbeat."""
    return f"railfbg/health/{fleet}/{vehicle}"


def ack_key(fleet: str, vehicle: str) -> str:
    """Key expression the wayside acknowledges a vehicle's alerts on."""
    return f"railfbg/ack/{fleet}/{vehicle}"


def parse_alert_key(key: str) -> tuple[str, str, str]:
    """Split ``railfbg/alert/<fleet>/<vehicle>/<side>``; AlertError(``bad_key``) otherwise."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != "railfbg" or parts[1] != "alert":
        raise AlertError("bad_key", f"{key!r} is not railfbg/alert/<fleet>/<vehicle>/<side>")
    fleet, vehicle, side = parts[2:]
    if side not in SIDES:
        raise AlertError("bad_key", f"{key!r}: side {side!r} is not one of {SIDES}")
    for seg, what in ((fleet, "fleet"), (vehicle, "vehicle")):
        if not _SEGMENT.match(seg):
            raise AlertError("bad_key", f"{key!r}: {what} segment {seg!r} is not allowed")
    return fleet, vehicle, side


@dataclass(frozen=True)
class Position:
    """Where the defect is: odometer (line chainage) in metres, WGS84 degrees when known."""

    odometer_m: float
    lat_deg: float | None = None
    lon_deg: float | None = None


@dataclass(frozen=True)
class Excerpt:
    """A short piece of the decimated vertical acceleration (m/s^2) around the event."""

    fs_hz: float
    t0_ns: int
    samples: tuple[float, ...] = ()


@dataclass(frozen=True)
class Alert:
    """One detected defect, as published by the edge and stored by the wayside.

    ``id`` is unique per alert (a UUID4 hex by default) and is what makes re-sending safe: the
    collector stores an id once however many times it arrives. ``stage`` and ``revises`` are the
    lifecycle of version 2: an ``"early"`` alert is concluded by exactly one later alert (a new
    id, stage ``"final"`` or ``"withdrawn"``) whose ``revises`` is the early alert's id.
    """

    id: str
    fleet: str
    vehicle: str
    side: str
    kind: str
    score: float
    detected_ns: int
    position: Position
    speed_mps: float
    model_version: str
    threshold_version: str
    excerpt: Excerpt
    version: int = VERSION
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    stage: str = "final"
    revises: str | None = None
    known_site_m: float | None = None
    """Distance (m, >= 0) from the alert to the nearest benign site the car's track map held
    within its matching tolerance; None when there was none or the car has no map."""

    @staticmethod
    def new(
        *,
        fleet: str,
        vehicle: str,
        side: str,
        kind: str,
        score: float,
        odometer_m: float,
        speed_mps: float,
        model_version: str,
        threshold_version: str,
        detected_ns: int | None = None,
        lat_deg: float | None = None,
        lon_deg: float | None = None,
        excerpt: Excerpt | None = None,
        alert_id: str | None = None,
        stage: str = "final",
        revises: str | None = None,
        known_site_m: float | None = None,
    ) -> Alert:
        """Build and validate an alert; ``detected_ns`` defaults to now (UTC ns)."""
        alert = Alert(
            id=alert_id or uuid.uuid4().hex,
            fleet=fleet,
            vehicle=vehicle,
            side=side,
            kind=kind,
            score=float(score),
            detected_ns=time.time_ns() if detected_ns is None else int(detected_ns),
            position=Position(float(odometer_m), lat_deg, lon_deg),
            speed_mps=float(speed_mps),
            model_version=model_version,
            threshold_version=threshold_version,
            excerpt=excerpt or Excerpt(fs_hz=1000.0, t0_ns=0),
            stage=stage,
            revises=revises,
            known_site_m=None if known_site_m is None else float(known_site_m),
        )
        # Validate by the same code the collector runs, on the same bytes, so the edge never
        # queues what the wayside would refuse (and the excerpt is float32 as it will arrive).
        return validate_for_outbox(alert)

    @property
    def key(self) -> str:
        """The key expression this alert is published on."""
        return alert_key(self.fleet, self.vehicle, self.side)

    def to_dict(self, compact: bool = False) -> dict[str, Any]:
        """The alert as a dict (unknown fields read from a newer version are kept).

        ``compact``: the excerpt as ``f32z`` (the version-3 wire form) instead of a list of
        numbers (what history replies and the dashboard show).
        """
        d: dict[str, Any] = dict(self.extra)
        d.update(
            {
                "schema": SCHEMA,
                "version": self.version,
                "id": self.id,
                "fleet": self.fleet,
                "vehicle": self.vehicle,
                "side": self.side,
                "kind": self.kind,
                "score": self.score,
                "detected_ns": self.detected_ns,
                "position": {
                    "odometer_m": self.position.odometer_m,
                    "lat_deg": self.position.lat_deg,
                    "lon_deg": self.position.lon_deg,
                },
                "speed_mps": self.speed_mps,
                "model_version": self.model_version,
                "threshold_version": self.threshold_version,
                "excerpt": {
                    "fs_hz": self.excerpt.fs_hz,
                    "t0_ns": self.excerpt.t0_ns,
                    **(
                        {"f32z": encode_samples(self.excerpt.samples)}
                        if compact
                        else {"samples": list(self.excerpt.samples)}
                    ),
                },
                "stage": self.stage,
            }
        )
        if self.revises is not None:
            d["revises"] = self.revises
        if self.known_site_m is not None:
            d["known_site_m"] = self.known_site_m
        return d

    def to_json(self) -> bytes:
        """UTF-8 JSON bytes, compact (excerpt as ``f32z``), as published and stored."""
        return json.dumps(
            self.to_dict(compact=True), separators=(",", ":"), allow_nan=False
        ).encode()


def _req(d: dict[str, Any], name: str, where: str = "") -> Any:
    if name not in d or d[name] is None:
        raise AlertError("missing_field", f"{where}{name} is required")
    return d[name]


def _text(d: dict[str, Any], name: str, pattern: re.Pattern[str] = _PRINTABLE) -> str:
    v = _req(d, name)
    if not isinstance(v, str) or not pattern.match(v):
        shown = repr(v)[:40] if isinstance(v, str) else type(v).__name__
        what = "of A-Z a-z 0-9 _ . : -" if pattern is ID_PATTERN else "printable characters"
        raise AlertError("bad_field", f"{name} must be 1-{MAX_TEXT} {what}, got {shown}")
    try:
        v.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate from a JSON \ud800 escape
        raise AlertError("bad_field", f"{name} is not valid Unicode") from None
    return v


def _shown(v: Any) -> str:
    """A value for an error message, never more than a line (a huge int is not printed whole)."""
    if isinstance(v, int) and not isinstance(v, bool) and not INT64_MIN <= v <= INT64_MAX:
        return f"an integer of {v.bit_length()} bits"
    text = repr(v) if isinstance(v, (bool, int, float, type(None))) else type(v).__name__
    return text[:40]


def _number(
    d: dict[str, Any],
    name: str,
    where: str = "",
    optional: bool = False,
    bound: float = MAX_ODOMETER_M,
) -> float | None:
    """A finite number with ``|v| <= bound``."""
    if optional and d.get(name) is None:
        return None
    v = _req(d, name, where)
    # bool is an int in Python; a JSON true where a number belongs is a sender bug. A huge int
    # is refused before float() could raise OverflowError on it.
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float))
        or (isinstance(v, int) and not -bound <= v <= bound)
        or not math.isfinite(v)
    ):
        raise AlertError("bad_field", f"{where}{name} must be a finite number, got {_shown(v)}")
    f = float(v)
    if not -bound <= f <= bound:
        raise AlertError("bad_field", f"{where}{name} = {f} is beyond +-{bound:g}")
    return f


def _integer(
    d: dict[str, Any], name: str, where: str = "", lo: int = INT64_MIN, hi: int = INT64_MAX
) -> int:
    """An integer in ``lo..hi`` (within int64 unless narrower)."""
    v = _req(d, name, where)
    if isinstance(v, bool) or not isinstance(v, int):
        raise AlertError("bad_field", f"{where}{name} must be an integer, got {_shown(v)}")
    if not lo <= v <= hi:
        raise AlertError("bad_field", f"{where}{name} must be in {lo}..{hi}, got {_shown(v)}")
    return v


def _depth_ok(v: Any, limit: int) -> bool:
    """Whether ``v`` nests lists/objects no deeper than ``limit`` (iterative: no recursion)."""
    stack = [(v, 0)]
    while stack:
        x, depth = stack.pop()
        if isinstance(x, (dict, list)):
            if depth >= limit:
                return False
            stack.extend((y, depth + 1) for y in (x.values() if isinstance(x, dict) else x))
    return True


def _lifecycle(
    d: dict[str, Any], alert_id: str, id_pattern: re.Pattern[str] = ID_PATTERN
) -> tuple[str, str | None]:
    """``stage`` and ``revises`` of a decoded alert, checked against each other and the id."""
    stage = d.get("stage", "final")  # absent = a version-1 sender = an ordinary final alert
    if not isinstance(stage, str) or stage not in STAGES:
        raise AlertError("bad_field", f"stage must be one of {STAGES}, got {stage!r}")
    revises = d.get("revises")
    if revises is not None:
        if not isinstance(revises, str) or not id_pattern.match(revises):
            raise AlertError("bad_field", f"revises must be 1-{MAX_TEXT} of A-Z a-z 0-9 _ . : -")
        if revises == alert_id:
            raise AlertError("bad_field", f"revises {revises!r} is the alert's own id")
    if stage == "early" and revises is not None:
        raise AlertError("bad_field", f"revises must be absent on an early alert, got {revises!r}")
    if stage == "withdrawn" and revises is None:
        raise AlertError("missing_field", "revises is required on a withdrawn alert")
    return stage, revises


_KNOWN_FIELDS = frozenset(
    {"schema", "version", "id", "fleet", "vehicle", "side", "kind", "score", "detected_ns",
     "position", "speed_mps", "model_version", "threshold_version", "excerpt", "stage",
     "revises", "known_site_m"}
)  # fmt: skip


def _excerpt(d: dict[str, Any]) -> Excerpt:
    ex = _req(d, "excerpt")
    if not isinstance(ex, dict):
        raise AlertError("bad_field", "excerpt must be an object")
    fs = _number(ex, "fs_hz", "excerpt.", bound=MAX_FS_HZ)
    assert fs is not None
    if fs <= 0:
        raise AlertError("bad_field", f"excerpt.fs_hz must be > 0, got {fs}")
    t0 = _integer(ex, "t0_ns", "excerpt.")
    if "f32z" in ex:
        if "samples" in ex:
            raise AlertError("bad_field", "excerpt has both samples and f32z")
        try:
            samples: Any = decode_samples(ex["f32z"], MAX_EXCERPT)
        except ValueError as exc:
            raise AlertError("bad_field", f"excerpt.f32z {exc}") from None
    else:
        samples = ex.get("samples", [])
        if not isinstance(samples, list) or len(samples) > MAX_EXCERPT:
            raise AlertError("bad_field", f"excerpt.samples must be a list of <= {MAX_EXCERPT}")
    for i, s in enumerate(samples):
        if (
            isinstance(s, bool)
            or not isinstance(s, (int, float))
            or not -MAX_ACCEL_MPS2 <= s <= MAX_ACCEL_MPS2  # False for NaN too
        ):
            raise AlertError(
                "bad_field",
                f"excerpt.samples[{i}] must be a number within +-{MAX_ACCEL_MPS2:g} m/s^2, "
                f"got {_shown(s)}",
            )
    return Excerpt(fs, t0, tuple(float(s) for s in samples))


def alert_from_dict(d: Any, *, stored: bool = False) -> Alert:
    """Validate a decoded JSON object and build an :class:`Alert`; AlertError if it is not one.

    Bounds (SI units): ``version`` 1..1000; ``id`` and ``revises`` 1-128 of
    ``A-Z a-z 0-9 _ . : -``; ``fleet``/``vehicle`` key segments; ``model_version`` and
    ``threshold_version`` 1-128 printable characters; ``score`` 0..1; ``detected_ns``
    2000-01-01..2100-01-01 UTC; ``position.odometer_m`` +-1e9 m; lat/lon WGS84; ``speed_mps``
    0..200; ``excerpt.fs_hz`` 0..1e7 Hz; ``excerpt.t0_ns`` int64; <= 1024 samples within
    +-1e6 m/s^2; at most 32 unknown fields nested at most 8 deep. Raises only AlertError.

    ``stored``: reading back what a store holds, where a collector before version 3 may have
    kept ids of any 1-128 printable characters; those are accepted then, never on the wire.
    """
    id_pattern = _PRINTABLE if stored else ID_PATTERN
    if not isinstance(d, dict):
        raise AlertError("bad_type", f"alert must be a JSON object, got {type(d).__name__}")
    if d.get("schema") != SCHEMA:
        raise AlertError("bad_schema", f"schema must be {SCHEMA!r}, got {_shown(d.get('schema'))}")
    version = _integer(d, "version", lo=1, hi=MAX_VERSION)
    alert_id = _text(d, "id", id_pattern)
    fleet, vehicle = _text(d, "fleet", _SEGMENT), _text(d, "vehicle", _SEGMENT)
    side, kind = _text(d, "side"), _text(d, "kind")
    if side not in SIDES:
        raise AlertError("bad_field", f"side must be one of {SIDES}, got {side[:40]!r}")
    if kind not in KINDS:
        raise AlertError("bad_field", f"kind must be one of {KINDS}, got {kind[:40]!r}")
    score = _number(d, "score", bound=1.0)
    assert score is not None
    if not 0.0 <= score <= 1.0:
        raise AlertError("bad_field", f"score must be in [0, 1], got {score}")
    detected_ns = _integer(d, "detected_ns", lo=MIN_DETECTED_NS, hi=MAX_DETECTED_NS)
    pos = _req(d, "position")
    if not isinstance(pos, dict):
        raise AlertError("bad_field", "position must be an object")
    odo = _number(pos, "odometer_m", "position.")
    lat = _number(pos, "lat_deg", "position.", optional=True, bound=1e3)
    lon = _number(pos, "lon_deg", "position.", optional=True, bound=1e3)
    if (lat is None) != (lon is None):
        raise AlertError("bad_field", "position.lat_deg and lon_deg must be given together")
    if lat is not None and lon is not None and not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise AlertError("bad_field", f"position ({lat}, {lon}) is not a WGS84 lat/lon")
    speed = _number(d, "speed_mps", bound=MAX_SPEED_MPS)
    assert speed is not None and odo is not None
    if speed < 0:
        raise AlertError("bad_field", f"speed_mps must be >= 0, got {speed}")
    excerpt = _excerpt(d)
    stage, revises = _lifecycle(d, alert_id, id_pattern)
    known_site = _number(d, "known_site_m", optional=True, bound=MAX_KNOWN_SITE_M)
    if known_site is not None and known_site < 0:
        raise AlertError("bad_field", f"known_site_m must be >= 0, got {known_site}")
    extra = {k: v for k, v in d.items() if k not in _KNOWN_FIELDS}
    if len(extra) > MAX_EXTRA_FIELDS:
        raise AlertError("bad_field", f"{len(extra)} unknown fields > {MAX_EXTRA_FIELDS}")
    if not _depth_ok(extra, MAX_EXTRA_DEPTH):
        raise AlertError("bad_field", f"unknown fields nest deeper than {MAX_EXTRA_DEPTH}")
    return Alert(
        id=alert_id,
        fleet=fleet,
        vehicle=vehicle,
        side=side,
        kind=kind,
        score=score,
        detected_ns=detected_ns,
        position=Position(odo, lat, lon),
        speed_mps=speed,
        model_version=_text(d, "model_version"),
        threshold_version=_text(d, "threshold_version"),
        excerpt=excerpt,
        version=version,
        extra=extra,
        stage=stage,
        revises=revises,
        known_site_m=known_site,
    )


def _parse_int(text: str) -> int:
    if len(text) > _MAX_INT_DIGITS:
        raise AlertError("bad_json", f"an integer literal of {len(text)} digits")
    return int(text)


def _parse_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):  # 1e999: JSON has no infinity, and SQLite/JSON writers refuse it
        raise AlertError("bad_json", f"number {text[:20]}... is not finite")
    return v


def _parse_constant(text: str) -> float:
    raise AlertError("bad_json", f"{text} is not JSON")


def parse_alert(payload: bytes) -> Alert:
    """Decode and validate one wire payload; AlertError names what is wrong.

    Whatever the bytes, the only exception is AlertError: the size is checked before anything
    is parsed (so nesting is bounded too), integer literals are bounded while parsing, and a
    nesting too deep for the parser is ``bad_json``.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise AlertError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise AlertError("bad_json", f"not UTF-8 at byte {exc.start}") from None
    try:
        d = json.loads(
            text, parse_int=_parse_int, parse_float=_parse_float, parse_constant=_parse_constant
        )
    except json.JSONDecodeError as exc:
        raise AlertError("bad_json", f"{exc.msg} at line {exc.lineno} col {exc.colno}") from None
    except RecursionError:
        raise AlertError("bad_json", "nested too deeply") from None
    except (ValueError, OverflowError, MemoryError) as exc:  # AlertError is a ValueError
        if isinstance(exc, AlertError):
            raise
        raise AlertError("bad_json", f"{type(exc).__name__}: {str(exc)[:100]}") from None
    return alert_from_dict(d)


def validate_for_outbox(alert: Alert) -> Alert:
    """The alert as the wayside will read it, or AlertError: :func:`parse_alert` of its bytes.

    The edge calls this before an alert enters the outbox, so a bound the collector enforces
    can never be missed on the car (``Alert(...)`` built directly skips :meth:`Alert.new`).
    """
    try:
        payload = alert.to_json()
    except (TypeError, ValueError, OverflowError) as exc:  # NaN, a non-JSON extra value
        raise AlertError("bad_field", f"alert {alert.id!r} cannot be encoded: {exc}") from None
    return parse_alert(payload)
