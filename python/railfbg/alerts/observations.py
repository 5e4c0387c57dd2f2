"""Site observations on the wire: what a car's run adds to its track map, sent to the wayside.

At the end of a run the car's track map learns every closed candidate of the run (its corrected
chainage, rail, the kind the detector decided, log10 peak per scale, speed), the span the run
covered and its alarms (railfbg.detect.memory). The car sends that same record to the wayside,
which folds it into the fleet's map (railfbg.alerts.fleetmap): one payload per part of the run,
through the outbox like the alerts (durable, signed, acknowledged by id).

Key: ``railfbg/alert/<fleet>/<vehicle>/sites`` (under the alerts' prefix, so the collector's
one subscriber, the car's signing and the ack path serve both). Payload (JSON, UTF-8, at most
:data:`~railfbg.alerts.bounds.MAX_PAYLOAD_BYTES`)::

    {"schema": "railfbg.sites", "version": 1, "id": "<id>", "fleet": "...", "vehicle": "...",
     "run": "<run id>", "part": 0, "parts": 3, "time_ns": <UTC ns of the run's end>,
     "span_m": [lo, hi] | null, "rails": ["left", "right"],
     "observations": [[position_m, rail, kind, speed_mps | null, [log10 peak per scale]], ...],
     "alarms": [[position_m, kind, rail], ...]}

``rails``: the rails the run covered (one per axle box of the car; optional, absent: [""],
unknown), for the map's coverage (railfbg.detect.TrackMap.passes_at).

Arrays rather than objects per observation: a part holds up to :data:`MAX_OBSERVATIONS` of them
and stays well under the payload bound. A run's parts split its chainage at midpoints between
observations; each part's ``span_m`` is its share of the run's span, so a site is counted as
passed by one part (give or take the matching tolerance at a boundary).

:func:`parse_site_batch` refuses anything else with an :class:`AlertError` (the alerts' reason
tags), whatever the bytes.
"""

from __future__ import annotations

import itertools
import json
import math
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from railfbg.alerts.bounds import (
    _SEGMENT,
    ID_PATTERN,
    MAX_ODOMETER_M,
    MAX_PAYLOAD_BYTES,
    MAX_SPEED_MPS,
    MAX_VERSION,
)
from railfbg.alerts.schema import (
    AlertError,
    _parse_constant,
    _parse_float,
    _parse_int,
)
from railfbg.detect.trackmap import Observation

SCHEMA = "railfbg.sites"
VERSION = 1
SITES_SEGMENT = "sites"
MAX_OBSERVATIONS = 250
"""Observations per part a car sends (the parser takes up to :data:`MAX_PARSE`)."""
MAX_PARSE = 2000
MAX_SCALES = 16
MAX_PEAK = 30.0
"""|log10 peak| bound (decades of g)."""
RAILS = ("left", "right", "")
OBS_KINDS = ("none", "crack", "break")
ALARM_KINDS = ("crack", "break")


def sites_key(fleet: str, vehicle: str) -> str:
    """The key expression a car's site observations are published on."""
    return f"railfbg/alert/{fleet}/{vehicle}/{SITES_SEGMENT}"


def is_sites_key(key: str) -> bool:
    return key.startswith("railfbg/alert/") and key.endswith("/" + SITES_SEGMENT)


def parse_sites_key(key: str) -> tuple[str, str]:
    """Fleet and vehicle of ``railfbg/alert/<fleet>/<vehicle>/sites``; AlertError(bad_key)."""
    parts = key.split("/")
    if len(parts) != 5 or parts[:2] != ["railfbg", "alert"] or parts[4] != SITES_SEGMENT:
        raise AlertError("bad_key", f"{key!r} is not railfbg/alert/<fleet>/<vehicle>/sites")
    for seg, what in ((parts[2], "fleet"), (parts[3], "vehicle")):
        if not _SEGMENT.match(seg):
            raise AlertError("bad_key", f"{key!r}: {what} segment {seg!r} is not allowed")
    return parts[2], parts[3]


@dataclass(frozen=True)
class SiteBatch:
    """One part of a run's record (see the module doc). ``time_ns`` UTC ns; positions m."""

    id: str
    fleet: str
    vehicle: str
    run: str
    part: int
    parts: int
    time_ns: int
    span_m: tuple[float, float] | None
    observations: tuple[Observation, ...] = ()
    alarms: tuple[tuple[float, str, str], ...] = ()
    version: int = VERSION
    rails: tuple[str, ...] = ("",)
    """The rails the run covered (module doc)."""
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def key(self) -> str:
        return sites_key(self.fleet, self.vehicle)

    def to_dict(self) -> dict[str, Any]:
        obs = [
            [
                round(float(o.position_m), 3),
                o.rail,
                o.kind,
                round(float(o.speed), 3) if math.isfinite(o.speed) else None,
                [round(float(p), 4) for p in np.asarray(o.peaks, dtype=np.float64)],
            ]
            for o in self.observations
        ]
        return {
            "schema": SCHEMA,
            "version": self.version,
            "id": self.id,
            "fleet": self.fleet,
            "vehicle": self.vehicle,
            "run": self.run,
            "part": self.part,
            "parts": self.parts,
            "time_ns": self.time_ns,
            "span_m": None if self.span_m is None else [round(v, 3) for v in self.span_m],
            "rails": list(self.rails),
            "observations": obs,
            "alarms": [[round(p, 3), k, r] for p, k, r in self.alarms],
        }

    def to_json(self) -> bytes:
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False).encode()


def batches_of_run(
    fleet: str,
    vehicle: str,
    observations: Sequence[Observation],
    span_m: tuple[float, float] | None,
    alarms: Sequence[tuple[float, str, str]],
    time_ns: int,
    max_observations: int = MAX_OBSERVATIONS,
    rails: Sequence[str] = ("",),
) -> list[SiteBatch]:
    """A run's record as parts of at most ``max_observations`` observations, in chainage
    order; alarms go with the part whose share of the span holds them. Observations outside
    the bounds the wayside checks (no position, non-finite peaks) are left out."""
    obs = sorted(
        (
            o
            for o in observations
            if math.isfinite(o.position_m)
            and abs(o.position_m) <= MAX_ODOMETER_M
            and 0 < np.asarray(o.peaks).size <= MAX_SCALES
            and bool(np.all(np.abs(np.asarray(o.peaks, dtype=np.float64)) <= MAX_PEAK))
            and o.rail in RAILS
            and o.kind in OBS_KINDS
        ),
        key=lambda o: o.position_m,
    )
    chunks = [obs[i : i + max_observations] for i in range(0, len(obs), max_observations)] or [[]]
    lo, hi = (None, None) if span_m is None else (min(span_m), max(span_m))
    cuts: list[float] = []  # chainage between part k and k+1
    for a, b in itertools.pairwise(chunks):
        cuts.append((a[-1].position_m + b[0].position_m) / 2)
    run = uuid.uuid4().hex[:16]
    out = []
    for k, chunk in enumerate(chunks):
        first = -math.inf if k == 0 else cuts[k - 1]
        last = math.inf if k == len(chunks) - 1 else cuts[k]
        span = None
        if lo is not None and hi is not None:
            span = (max(lo, first), min(hi, last))
        part_alarms = tuple(
            (float(p), kd, r)
            for p, kd, r in alarms
            if first <= p < last and math.isfinite(p) and kd in ALARM_KINDS and r in RAILS
        )
        out.append(
            SiteBatch(
                id=f"sites-{run}-{k}",
                fleet=fleet,
                vehicle=vehicle,
                run=run,
                part=k,
                parts=len(chunks),
                time_ns=int(time_ns),
                span_m=span,
                observations=tuple(chunk),
                alarms=part_alarms,
                rails=tuple(r for r in rails if r in RAILS) or ("",),
            )
        )
    return out


# -- parsing -----------------------------------------------------------------------------------


def _num(v: Any, what: str, bound: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise AlertError("bad_field", f"{what} must be a finite number")
    if isinstance(v, int) and not -bound <= v <= bound:
        raise AlertError("bad_field", f"{what} is beyond +-{bound:g}")
    f = float(v)
    if not -bound <= f <= bound:
        raise AlertError("bad_field", f"{what} = {f} is beyond +-{bound:g}")
    return f


def _int(v: Any, what: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise AlertError("bad_field", f"{what} must be an integer in {lo}..{hi}")
    return v


def _str(d: dict[str, Any], name: str, pattern: Any) -> str:
    if name not in d:
        raise AlertError("missing_field", f"{name} is missing")
    v = d[name]
    if not isinstance(v, str) or not pattern.match(v):
        raise AlertError("bad_field", f"{name} must be a string of the allowed characters")
    return v


def _list(v: Any, what: str, most: int) -> list[Any]:
    if not isinstance(v, list):
        raise AlertError("bad_field", f"{what} must be a list")
    if len(v) > most:
        raise AlertError("bad_field", f"{what} has {len(v)} entries > {most}")
    return v


def site_batch_from_dict(d: Any) -> SiteBatch:
    """Validate a decoded object; AlertError names the field (see the module doc)."""
    if not isinstance(d, dict):
        raise AlertError("bad_type", "site observations must be a JSON object")
    if d.get("schema") != SCHEMA:
        raise AlertError("bad_schema", f"schema must be {SCHEMA!r}")
    for name in ("version", "part", "parts", "time_ns", "span_m", "observations", "alarms"):
        if name not in d:
            raise AlertError("missing_field", f"{name} is missing")
    version = _int(d["version"], "version", 1, MAX_VERSION)
    batch_id = _str(d, "id", ID_PATTERN)
    fleet, vehicle = _str(d, "fleet", _SEGMENT), _str(d, "vehicle", _SEGMENT)
    run = _str(d, "run", ID_PATTERN)
    parts = _int(d["parts"], "parts", 1, 1_000_000)
    part = _int(d["part"], "part", 0, parts - 1)
    time_ns = _int(d["time_ns"], "time_ns", 0, 2**63 - 1)
    span = None
    if d["span_m"] is not None:
        raw = _list(d["span_m"], "span_m", 2)
        if len(raw) != 2:
            raise AlertError("bad_field", "span_m must be [lo, hi] or null")
        a, b = (_num(v, "span_m", MAX_ODOMETER_M) for v in raw)
        span = (min(a, b), max(a, b))
    rails = tuple(_list(d.get("rails", [""]), "rails", len(RAILS)))
    if not rails or any(r not in RAILS for r in rails):
        raise AlertError("bad_field", f"rails must be a non-empty list of {RAILS}")
    obs = []
    for i, o in enumerate(_list(d["observations"], "observations", MAX_PARSE)):
        where = f"observations[{i}]"
        if not isinstance(o, list) or len(o) != 5:
            raise AlertError("bad_field", f"{where} must be [position_m, rail, kind, speed, peaks]")
        pos = _num(o[0], f"{where} position_m", MAX_ODOMETER_M)
        rail, kind = o[1], o[2]
        if rail not in RAILS or kind not in OBS_KINDS:
            raise AlertError("bad_field", f"{where}: rail must be one of {RAILS}, kind {OBS_KINDS}")
        speed = math.nan if o[3] is None else _num(o[3], f"{where} speed", MAX_SPEED_MPS)
        if speed < 0:
            raise AlertError("bad_field", f"{where} speed must be >= 0")
        peaks = _list(o[4], f"{where} peaks", MAX_SCALES)
        if not peaks:
            raise AlertError("bad_field", f"{where} peaks is empty")
        vals = np.array([_num(p, f"{where} peaks", MAX_PEAK) for p in peaks], dtype=np.float64)
        obs.append(Observation(pos, vals, str(kind), str(rail), speed))
    alarms = []
    for i, a in enumerate(_list(d["alarms"], "alarms", MAX_PARSE)):
        where = f"alarms[{i}]"
        if not isinstance(a, list) or len(a) != 3:
            raise AlertError("bad_field", f"{where} must be [position_m, kind, rail]")
        pos = _num(a[0], f"{where} position_m", MAX_ODOMETER_M)
        if a[1] not in ALARM_KINDS or a[2] not in RAILS:
            raise AlertError("bad_field", f"{where}: kind must be one of {ALARM_KINDS}")
        alarms.append((pos, str(a[1]), str(a[2])))
    return SiteBatch(
        batch_id, fleet, vehicle, run, part, parts, time_ns, span, tuple(obs), tuple(alarms),
        version, rails=tuple(str(r) for r in rails),
    )  # fmt: skip


def parse_site_batch(payload: bytes) -> SiteBatch:
    """Decode and validate one wire payload; only AlertError, whatever the bytes."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise AlertError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        d = json.loads(
            payload.decode("utf-8"),
            parse_int=_parse_int,
            parse_float=_parse_float,
            parse_constant=_parse_constant,
        )
    except AlertError:
        raise
    except UnicodeDecodeError as exc:
        raise AlertError("bad_json", f"not UTF-8 at byte {exc.start}") from None
    except json.JSONDecodeError as exc:
        raise AlertError("bad_json", f"{exc.msg} at line {exc.lineno} col {exc.colno}") from None
    except RecursionError:
        raise AlertError("bad_json", "nested too deeply") from None
    except (ValueError, OverflowError, MemoryError) as exc:
        raise AlertError("bad_json", f"{type(exc).__name__}: {str(exc)[:100]}") from None
    return site_batch_from_dict(d)
