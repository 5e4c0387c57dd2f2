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
"""

from __future__ import annotations

import json
import math
import re
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from railfbg.errors import RailfbgError

SCHEMA = "railfbg.alert"
VERSION = 2
KINDS = ("crack", "break")
# "early": a large impact's first milliseconds look like ``kind``; a concluding alert follows.
# "final": the full classification (``revises`` = the early alert's id, or None if none was sent).
# "withdrawn": the early alert ``revises`` names was not a defect after all.
STAGES = ("early", "final", "withdrawn")
SIDES = ("left", "right")

# A sample larger than this is refused before it is parsed: an excerpt of MAX_EXCERPT float64 in
# JSON is ~25 kB, so 64 KiB leaves room for a newer version's extra fields without letting a
# broken or hostile sender make the collector parse megabytes.
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_EXCERPT = 1024
MAX_TEXT = 128

# Key-expression segments must not contain '/', wildcards or zenoh's reserved characters.
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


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
        )
        # Validate by the same code the collector runs, so the edge never queues what the
        # wayside would refuse.
        return alert_from_dict(alert.to_dict())

    @property
    def key(self) -> str:
        """The key expression this alert is published on."""
        return alert_key(self.fleet, self.vehicle, self.side)

    def to_dict(self) -> dict[str, Any]:
        """The wire form as a dict (unknown fields read from a newer version are kept)."""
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
                    "samples": list(self.excerpt.samples),
                },
                "stage": self.stage,
            }
        )
        if self.revises is not None:
            d["revises"] = self.revises
        return d

    def to_json(self) -> bytes:
        """UTF-8 JSON bytes, compact, as published."""
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False).encode()


def _req(d: dict[str, Any], name: str, where: str = "") -> Any:
    if name not in d or d[name] is None:
        raise AlertError("missing_field", f"{where}{name} is required")
    return d[name]


def _text(d: dict[str, Any], name: str) -> str:
    v = _req(d, name)
    if not isinstance(v, str) or not v or len(v) > MAX_TEXT:
        raise AlertError("bad_field", f"{name} must be a non-empty string of <= {MAX_TEXT} chars")
    return v


def _number(d: dict[str, Any], name: str, where: str = "", optional: bool = False) -> float | None:
    if optional and d.get(name) is None:
        return None
    v = _req(d, name, where)
    # bool is an int in Python; a JSON true where a number belongs is a sender bug.
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise AlertError("bad_field", f"{where}{name} must be a finite number, got {v!r}")
    return float(v)


def _integer(d: dict[str, Any], name: str, where: str = "") -> int:
    v = _req(d, name, where)
    if isinstance(v, bool) or not isinstance(v, int):
        raise AlertError("bad_field", f"{where}{name} must be an integer, got {v!r}")
    return v


def _lifecycle(d: dict[str, Any], alert_id: str) -> tuple[str, str | None]:
    """``stage`` and ``revises`` of a decoded alert, checked against each other and the id."""
    stage = d.get("stage", "final")  # absent = a version-1 sender = an ordinary final alert
    if not isinstance(stage, str) or stage not in STAGES:
        raise AlertError("bad_field", f"stage must be one of {STAGES}, got {stage!r}")
    revises = d.get("revises")
    if revises is not None:
        if not isinstance(revises, str) or not revises or len(revises) > MAX_TEXT:
            raise AlertError(
                "bad_field", f"revises must be a non-empty string of <= {MAX_TEXT} chars"
            )
        if revises == alert_id:
            raise AlertError("bad_field", f"revises {revises!r} is the alert's own id")
    if stage == "early" and revises is not None:
        raise AlertError("bad_field", f"revises must be absent on an early alert, got {revises!r}")
    if stage == "withdrawn" and revises is None:
        raise AlertError("missing_field", "revises is required on a withdrawn alert")
    return stage, revises


def alert_from_dict(d: Any) -> Alert:
    """Validate a decoded JSON object and build an :class:`Alert`; AlertError if it is not one."""
    if not isinstance(d, dict):
        raise AlertError("bad_type", f"alert must be a JSON object, got {type(d).__name__}")
    if d.get("schema") != SCHEMA:
        raise AlertError("bad_schema", f"schema must be {SCHEMA!r}, got {d.get('schema')!r}")
    version = _integer(d, "version")
    if version < 1:
        raise AlertError("bad_field", f"version must be >= 1, got {version}")
    alert_id = _text(d, "id")
    fleet, vehicle = _text(d, "fleet"), _text(d, "vehicle")
    for v, what in ((fleet, "fleet"), (vehicle, "vehicle")):
        if not _SEGMENT.match(v):
            raise AlertError("bad_field", f"{what} {v!r} is not usable in a key expression")
    side, kind = _text(d, "side"), _text(d, "kind")
    if side not in SIDES:
        raise AlertError("bad_field", f"side must be one of {SIDES}, got {side!r}")
    if kind not in KINDS:
        raise AlertError("bad_field", f"kind must be one of {KINDS}, got {kind!r}")
    score = _number(d, "score")
    assert score is not None
    if not 0.0 <= score <= 1.0:
        raise AlertError("bad_field", f"score must be in [0, 1], got {score}")
    detected_ns = _integer(d, "detected_ns")
    if detected_ns <= 0:
        raise AlertError("bad_field", f"detected_ns must be > 0 (UTC ns), got {detected_ns}")
    pos = _req(d, "position")
    if not isinstance(pos, dict):
        raise AlertError("bad_field", "position must be an object")
    odo = _number(pos, "odometer_m", "position.")
    lat = _number(pos, "lat_deg", "position.", optional=True)
    lon = _number(pos, "lon_deg", "position.", optional=True)
    if (lat is None) != (lon is None):
        raise AlertError("bad_field", "position.lat_deg and lon_deg must be given together")
    if lat is not None and lon is not None and not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise AlertError("bad_field", f"position ({lat}, {lon}) is not a WGS84 lat/lon")
    speed = _number(d, "speed_mps")
    assert speed is not None and odo is not None
    if speed < 0:
        raise AlertError("bad_field", f"speed_mps must be >= 0, got {speed}")
    ex = _req(d, "excerpt")
    if not isinstance(ex, dict):
        raise AlertError("bad_field", "excerpt must be an object")
    fs = _number(ex, "fs_hz", "excerpt.")
    assert fs is not None
    if fs <= 0:
        raise AlertError("bad_field", f"excerpt.fs_hz must be > 0, got {fs}")
    t0 = _integer(ex, "t0_ns", "excerpt.")
    samples = ex.get("samples", [])
    if not isinstance(samples, list) or len(samples) > MAX_EXCERPT:
        raise AlertError("bad_field", f"excerpt.samples must be a list of <= {MAX_EXCERPT}")
    for i, s in enumerate(samples):
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s):
            raise AlertError("bad_field", f"excerpt.samples[{i}] must be a finite number")
    stage, revises = _lifecycle(d, alert_id)
    known = {
        "schema",
        "version",
        "id",
        "fleet",
        "vehicle",
        "side",
        "kind",
        "score",
        "detected_ns",
        "position",
        "speed_mps",
        "model_version",
        "threshold_version",
        "excerpt",
        "stage",
        "revises",
    }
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
        excerpt=Excerpt(fs, t0, tuple(float(s) for s in samples)),
        version=version,
        extra={k: v for k, v in d.items() if k not in known},
        stage=stage,
        revises=revises,
    )


def parse_alert(payload: bytes) -> Alert:
    """Decode and validate one wire payload; AlertError names what is wrong."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise AlertError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        d = json.loads(payload.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise AlertError("bad_json", f"not UTF-8 at byte {exc.start}") from None
    except json.JSONDecodeError as exc:
        raise AlertError("bad_json", f"{exc.msg} at line {exc.lineno} col {exc.colno}") from None
    return alert_from_dict(d)
