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

import base64
import binascii
import json
import math
import re
import sys
import time
import uuid
import zlib
from array import array
from dataclasses import dataclass, field
from typing import Any

SCHEMA = "railfbg.alert"
VERSION = 3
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
# Bounds of the numbers (SI units). Integers must fit SQLite's signed 64-bit INTEGER; a detection
# time outside 2000..2100 is a broken clock, not a defect to file.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
MIN_DETECTED_NS = 946_684_800 * 10**9  # 2000-01-01T00:00:00Z
MAX_DETECTED_NS = 4_102_444_800 * 10**9  # 2100-01-01T00:00:00Z
MAX_ODOMETER_M = 1e9
MAX_SPEED_MPS = 200.0
MAX_FS_HZ = 1e7
MAX_ACCEL_MPS2 = 1e6
MAX_VERSION = 1000
# A newer writer's extra fields are kept, within reason: how many, and how deeply nested.
MAX_EXTRA_FIELDS = 32
MAX_EXTRA_DEPTH = 8
# An integer literal longer than this is refused while parsing (int64 has 19 digits): Python
# would otherwise spend quadratic time on, or refuse with a bare ValueError, a 5000-digit number.
_MAX_INT_DIGITS = 20
# Rejections an edge should not retry: the same bytes will be refused again (see docs/alerts.md).
PERMANENT_REASONS = frozenset(
    {"bad_json", "bad_type", "bad_schema", "missing_field", "bad_field", "oversized",
     "key_mismatch", "unknown_vehicle", "invalid"}
)  # fmt: skip

# Key-expression segments must not contain '/', wildcards or zenoh's reserved characters.
_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
# Ids appear in key expressions (history replies), URLs and file names: a safe alphabet.
_ID = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")
# Free text (model and threshold versions): printable, no control characters.
_PRINTABLE = re.compile(r"^[^\x00-\x1f\x7f]{1,128}$")


class AlertError(ValueError):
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
        return d

    def to_json(self) -> bytes:
        """UTF-8 JSON bytes, compact (excerpt as ``f32z``), as published and stored."""
        return json.dumps(
            self.to_dict(compact=True), separators=(",", ":"), allow_nan=False
        ).encode()


def encode_samples(samples: tuple[float, ...] | list[float]) -> str:
    """Samples as version 3 sends them: base64 of zlib-deflated little-endian float32."""
    arr = array("f", samples)
    if sys.byteorder == "big":  # pragma: no cover - the wire is little-endian
        arr.byteswap()
    return base64.b64encode(zlib.compress(arr.tobytes(), 1)).decode("ascii")


def decode_samples(text: Any) -> tuple[float, ...]:
    """Inverse of :func:`encode_samples`; AlertError(``bad_field``) if it is not one."""
    if not isinstance(text, str) or len(text) > MAX_PAYLOAD_BYTES:
        raise AlertError("bad_field", "excerpt.f32z must be a base64 string")
    try:
        raw = base64.b64decode(text, validate=True)
        # max_length: a small deflate stream must not inflate to gigabytes.
        d = zlib.decompressobj()
        data = d.decompress(raw, MAX_EXCERPT * 4 + 1)
    except (binascii.Error, ValueError, zlib.error) as exc:
        raise AlertError("bad_field", f"excerpt.f32z is not base64 zlib data ({exc})") from None
    if len(data) > MAX_EXCERPT * 4 or d.unconsumed_tail:
        raise AlertError("bad_field", f"excerpt.f32z holds more than {MAX_EXCERPT} samples")
    if len(data) % 4 or not d.eof:
        raise AlertError("bad_field", "excerpt.f32z is truncated (not whole float32 samples)")
    arr = array("f")
    arr.frombytes(data)
    if sys.byteorder == "big":  # pragma: no cover
        arr.byteswap()
    return tuple(arr.tolist())


def _req(d: dict[str, Any], name: str, where: str = "") -> Any:
    if name not in d or d[name] is None:
        raise AlertError("missing_field", f"{where}{name} is required")
    return d[name]


def _text(d: dict[str, Any], name: str, pattern: re.Pattern[str] = _PRINTABLE) -> str:
    v = _req(d, name)
    if not isinstance(v, str) or not pattern.match(v):
        shown = repr(v)[:40] if isinstance(v, str) else type(v).__name__
        what = "of A-Z a-z 0-9 _ . : -" if pattern is _ID else "printable characters"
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
    d: dict[str, Any], alert_id: str, id_pattern: re.Pattern[str] = _ID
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
     "revises"}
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
        samples: Any = decode_samples(ex["f32z"])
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
    id_pattern = _PRINTABLE if stored else _ID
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
