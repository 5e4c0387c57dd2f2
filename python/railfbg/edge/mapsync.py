"""The car's track map and the fleet's: fetch from the wayside, merge into the car's own.

The collector serves the fleet's map on ``railfbg/trackmap/<fleet>`` (railfbg.alerts.fleetmap)
and puts a notice on ``railfbg/trackmap/<fleet>/version`` when it changes. :class:`FleetMapClient`
queries it over the publisher's zenoh session (``?vehicle=<id>``: the collector signs the reply
with this vehicle's secret, which the car checks when it has one; an unsigned or wrongly signed
reply is refused and counted), and on a notice fetches again on its own thread (and every
``retry_s`` while it has none yet), so the detector loop never waits on the link after start. The runtime merges what was fetched between blocks
(:func:`merge`).

Merging (:func:`merge`): the wayside's sites win where both maps have a site (its sites hold
every car's sightings, this car's too once they arrived, and the staff's marks); the car keeps
what it learned that the wayside does not have yet (sites with no wayside site within the
matching tolerance), and keeps its own defect sites over a benign wayside site, unless a person
marked the wayside's site known, or a repair was labelled there after the car last saw the
defect: nothing dangerous is learned away by a fetch.
"""

from __future__ import annotations

import copy
import json
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from railfbg.alerts.fleetmap import REPLY_SCHEMA, map_from_dict, trackmap_key, version_key
from railfbg.alerts.signing import verify
from railfbg.detect.trackmap import Site, TrackMap, TrackMapError, same_rail


@dataclass(frozen=True)
class FleetMap:
    """What the wayside served: its map, version, and repairs (odometer m, UTC ns)."""

    fleet: str
    version: int
    updated_ns: int
    map: TrackMap
    repaired: tuple[tuple[float, int], ...] = ()


def parse_reply(payload: bytes, fleet: str) -> FleetMap:
    """A collector's track-map reply; TrackMapError names what is wrong."""
    try:
        d = json.loads(payload)
    except (ValueError, RecursionError) as exc:
        raise TrackMapError(f"fleet map reply: not JSON ({exc})") from None
    if not isinstance(d, dict) or d.get("schema") != REPLY_SCHEMA:
        raise TrackMapError(f"fleet map reply: schema is not {REPLY_SCHEMA!r}")
    if d.get("fleet") != fleet:
        raise TrackMapError(f"fleet map reply for {d.get('fleet')!r}, not {fleet!r}")
    version, updated = d.get("map_version"), d.get("updated_ns")
    if not isinstance(version, int) or not isinstance(updated, int):
        raise TrackMapError("fleet map reply: map_version and updated_ns must be integers")
    repaired = []
    for r in d.get("repaired", []):
        if not (
            isinstance(r, list) and len(r) == 2 and all(isinstance(v, (int, float)) for v in r)
        ):
            raise TrackMapError("fleet map reply: repaired must be [odometer_m, labelled_ns]")
        repaired.append((float(r[0]), int(r[1])))
    return FleetMap(fleet, version, updated, map_from_dict(d.get("map"), "fleet map reply"),
                    tuple(repaired))  # fmt: skip


def merge(local: TrackMap, fleet: FleetMap) -> TrackMap:
    """The car's map after a fetch (module doc): a new map, neither input changed."""
    theirs = [copy.deepcopy(s) for s in fleet.map.sites]
    pos = np.array([s.chainage_m for s in theirs], dtype=np.float64)
    tol = local.tolerance_m
    kept: list[Site] = []
    replaced: set[int] = set()  # indices of wayside sites a local defect site overrides
    for s in local.sites:
        lo, hi = np.searchsorted(pos, [s.chainage_m - tol, s.chainage_m + tol], side="left")
        near = [i for i in range(int(lo), int(hi) + 1)
                if i < len(theirs) and abs(theirs[i].chainage_m - s.chainage_m) <= tol
                and same_rail(theirs[i].rail, s.rail)]  # fmt: skip
        if not s.is_defect:
            if not near:
                kept.append(copy.deepcopy(s))  # learned here, not at the wayside yet
            continue
        if any(theirs[i].is_defect for i in near):
            continue  # the wayside has the defect site
        if any(theirs[i].marked_known for i in near):
            continue  # a person said it is benign
        seen = s.last_time if math.isfinite(s.last_time) else -math.inf
        if any(abs(p - s.chainage_m) <= tol and t / 1e9 > seen for p, t in fleet.repaired):
            continue  # repaired after the car last saw it
        kept.append(copy.deepcopy(s))
        replaced.update(near)
    sites = [s for i, s in enumerate(theirs) if i not in replaced] + kept
    out = TrackMap(
        sites,
        runs=max(local.runs, fleet.map.runs),
        max_sites=local.max_sites,
        tolerance_m=local.tolerance_m,
    )
    # Coverage: the wayside's counts every car's folded runs; a rail it has none of yet keeps
    # the car's own.
    out.coverage = {**copy.deepcopy(local.coverage), **copy.deepcopy(fleet.map.coverage)}
    return out


class FleetMapClient:
    """Fetches the fleet map (module doc). ``link`` is the edge's Publisher (its session);
    ``secret`` the vehicle's (None: replies believed unsigned)."""

    def __init__(
        self,
        link: Any,
        fleet: str,
        vehicle: str,
        secret: bytes | None,
        timeout_s: float = 5.0,
        retry_s: float = 30.0,
    ) -> None:
        self.link = link
        self.retry_s = float(retry_s)
        """Seconds between fetches while no map was fetched yet."""
        self.fleet = fleet
        self.vehicle = vehicle
        self.secret = secret
        self.timeout_s = float(timeout_s)
        self.latest: FleetMap | None = None
        """The newest map fetched (None: none yet)."""
        self.fetches = 0
        self.refused = 0
        """Replies refused (unsigned, bad signature, unreadable)."""
        self.notices = 0
        self.last_error: str | None = None
        self.fetched = threading.Event()
        """Set after every fetch that got a newer map (tests and the runtime wait on it)."""
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def fetch(self) -> FleetMap | None:
        """Query the wayside now; the map if it served a newer one than :attr:`latest`, else
        None (no reply, no map yet, or not newer). Errors are counted, never raised."""
        self.fetches += 1
        key = trackmap_key(self.fleet)
        try:
            replies = self.link.query(f"{key}?vehicle={self.vehicle}", self.timeout_s)
        except OSError as exc:
            self.last_error = str(exc)
            return None
        if not replies:
            self.last_error = f"{key}: no reply (wayside out of reach, or no map yet)"
            return None
        best: FleetMap | None = None
        for rkey, payload, att in replies:
            if self.secret is not None and not verify(self.secret, rkey, payload, att):
                self.refused += 1
                self.last_error = f"{rkey}: reply not signed with this vehicle's secret"
                continue
            try:
                fm = parse_reply(payload, self.fleet)
            except TrackMapError as exc:
                self.refused += 1
                self.last_error = str(exc)
                continue
            if best is None or fm.version > best.version:
                best = fm
        with self._lock:
            if best is None or (self.latest is not None and best.version <= self.latest.version):
                return None
            self.latest = best
        self.fetched.set()
        return best

    def start(self) -> None:
        """Listen for version notices; each wakes a fetch on the client's thread."""
        self.link.subscribe(version_key(self.fleet), self._on_notice)
        self._thread = threading.Thread(target=self._run, name="railfbg-mapsync", daemon=True)
        self._thread.start()

    def _on_notice(self, sample: Any) -> None:
        # On zenoh's thread: only note it. The notice is not signed (one put serves every car);
        # what it triggers is a fetch, whose reply is checked.
        try:
            d = json.loads(sample.payload.to_bytes()[:4096])
            v = d.get("map_version") if isinstance(d, dict) else None
            latest = self.latest
            if isinstance(v, int) and latest is not None and v <= latest.version:
                return
        except Exception:
            pass
        self.notices += 1
        self._wake.set()

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(1.0)
            if self._stop.is_set():
                return
            # No map yet (the wayside was out of reach at start): ask again now and then, as
            # a notice comes only when the map changes.
            retry = self.latest is None and time.monotonic() - last >= self.retry_s
            if self._wake.is_set() or retry:
                self._wake.clear()
                last = time.monotonic()
                self.fetch()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=self.timeout_s + 1)

    def take(self, after: int) -> FleetMap | None:
        """The latest map if its version is above ``after``, else None."""
        with self._lock:
            fm = self.latest
        return fm if fm is not None and fm.version > after else None
