"""The wayside collector: validate, store once, acknowledge, serve history.

zenoh delivers samples on its own threads; the subscriber callback only queues them. One worker
thread takes whatever has queued (up to ``batch_max``), validates each, stores the good ones and
the rejections in one SQLite commit, and only then acknowledges: so an ack always means "on
disk", and batching is what lets one fsync cover hundreds of alerts.

What is rejected and why (the reason tags, counted in :class:`CollectorStats` and kept on disk):
``bad_key`` (not ``railfbg/alert/<fleet>/<vehicle>/<left|right>``), ``oversized``, ``bad_json``,
``bad_type``, ``bad_schema``, ``missing_field``, ``bad_field``, ``key_mismatch`` (payload's
fleet/vehicle/side differ from its key), ``unknown_vehicle`` / ``bad_signature`` (when a key file
is configured), ``not_put`` (a delete on an alert key), ``overload`` (queue full, by count or by
bytes; not acked, so the edge sends it again), ``invalid`` (anything else a payload made the
validation or the store raise: the guard, so that no message can stop the worker).

Every message is handled on its own: whatever one payload raises is caught around that payload,
counted by reason and kept in the ``rejected`` table, and the next is stored. Rejections an edge
cannot fix by sending again (:data:`~railfbg.alerts.schema.PERMANENT_REASONS`) are told to it in
the ack message (``rejected``: id and reason) so it moves them to its dead letters instead of
resending them forever; that part is signed like the acks when the vehicle's key is known.

Early alerts and their conclusions (schema version 2) are stored like any other alert, each id
once; the history queryable replies each alert with ``revised_by`` (the id of the alert that
concludes it, or null), and sites are built from the alerts that stand
(``HistoryFilter(current=True)``), whichever of the pair arrived first.
"""

from __future__ import annotations

import collections
import contextlib
import json
import queue
import sqlite3
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import zenoh

from railfbg.alerts.bounds import _SEGMENT, ID_PATTERN, MAX_PAYLOAD_BYTES, PERMANENT_REASONS
from railfbg.alerts.fleetmap import (
    NOTICE_SCHEMA,
    TRACKMAP_PREFIX,
    FleetMaps,
    trackmap_key,
    version_key,
)
from railfbg.alerts.link import LinkConfig
from railfbg.alerts.observations import (
    SiteBatch,
    is_sites_key,
    parse_site_batch,
    parse_sites_key,
)
from railfbg.alerts.schema import (
    Alert,
    AlertError,
    ack_key,
    parse_alert,
    parse_alert_key,
)
from railfbg.alerts.signing import sign, verify
from railfbg.alerts.sites import group_sites
from railfbg.alerts.store import AlertStore, HistoryFilter

ACK_SCHEMA = "railfbg.ack"
HISTORY_PREFIX = "railfbg/history"
SITES_PREFIX = "railfbg/sites"
STATS_PREFIX = "railfbg/stats/collector"
# How long the first ack to a car waits for its subscriber to be matched (s).
ACK_MATCH_WAIT_S = 1.0
# Ack publishers kept (one per car); beyond, acks go by session.put.
MAX_ACK_PUBS = 10_000


@dataclass
class CollectorConfig:
    """Wayside settings. ``keys`` maps "<fleet>/<vehicle>" to its HMAC secret; None: unsigned.
    ``old_keys``: secrets still accepted during a rotation (an alert signed with one is acked
    with the same one, so a car not yet given its new secret still gets its acks).

    ``site_radius_m`` is the grouping distance of the fleet view (metres). The intake queue
    holds at most ``queue_max`` samples and ``queue_max_bytes`` of payload (32 MiB): beyond
    either a sample is dropped and counted (``overload``), so a flood cannot grow the memory.
    """

    db_path: str | Path
    link: LinkConfig = field(default_factory=LinkConfig)
    name: str = "wayside"
    keys: dict[str, bytes] | None = None
    old_keys: dict[str, list[bytes]] = field(default_factory=dict)
    batch_max: int = 2000
    queue_max: int = 200_000
    queue_max_bytes: int = 32 << 20
    site_radius_m: float = 5.0
    labels_interval_s: float = 1.0
    """How often (s) new dashboard labels are folded into the fleet maps."""


@dataclass
class CollectorStats:
    """Counts since start. ``rejected`` is by reason; ``duplicates`` were stored already."""

    received: int = 0
    stored: int = 0
    duplicates: int = 0
    acked: int = 0
    ack_messages: int = 0
    ack_errors: int = 0
    queries: int = 0
    query_errors: int = 0
    store_errors: int = 0
    worker_errors: int = 0
    nacked: int = 0
    sites_stored: int = 0
    """Site-observation parts stored (and acked)."""
    sites_folded: int = 0
    """Parts folded into their fleet's map."""
    sites_duplicates: int = 0
    trackmap_queries: int = 0
    trackmap_notices: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def rejected_total(self) -> int:
        """All rejections, whatever the reason."""
        return sum(self.rejected.values())


_Item = tuple[str, bytes, bytes | None, bool]
# (key, reason, detail, size) of a rejection, as the store keeps it.
_Rejection = tuple[str, str, str, int]


def _matched(pub: Any) -> bool:
    """Whether a publisher has a matching subscriber (the stub types matching_status as bool;
    it is a MatchingStatus)."""
    status = pub.matching_status
    return bool(getattr(status, "matching", status))


def _reason(exc: Exception) -> tuple[str, str]:
    """Reason tag and a one-line detail (at most 300 characters) of a rejected payload."""
    if isinstance(exc, AlertError):
        return exc.reason, exc.detail[:300]
    text = str(exc) if not isinstance(exc, RecursionError) else "nested too deeply"
    return "invalid", f"{type(exc).__name__}: {text}"[:300]


class Collector:
    """Runs until :meth:`close`; everything happens on zenoh's and one worker thread."""

    def __init__(self, config: CollectorConfig) -> None:
        self.config = config
        self.stats = CollectorStats()
        self._rejected: Counter[str] = Counter()
        self._stats_lock = threading.Lock()
        self.last_error: str | None = None
        self.store = AlertStore(config.db_path)
        self.fleet_maps = FleetMaps(config.db_path)
        self._version_pubs: dict[str, zenoh.Publisher] = {}
        self._fold_wake = threading.Event()
        self._queue: queue.Queue[_Item] = queue.Queue(maxsize=config.queue_max)
        self._queued_bytes = 0
        # Rejections decided on zenoh's threads (oversized), for the worker to count and store;
        # bounded, so a flood of them is counted by the deque's drops (see _take_early).
        self._early: collections.deque[_Rejection] = collections.deque(maxlen=10_000)
        self._early_seen = 0
        self._stop = threading.Event()
        self._session = zenoh.open(config.link.to_zenoh())
        self._ack_pubs: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = [
            self._session.declare_subscriber("railfbg/alert/**", self._on_sample),
            self._session.declare_queryable(f"{HISTORY_PREFIX}/**", self._on_history),
            self._session.declare_queryable(f"{SITES_PREFIX}/**", self._on_sites),
            self._session.declare_queryable(f"{STATS_PREFIX}/{config.name}", self._on_stats),
            self._session.declare_queryable(f"{TRACKMAP_PREFIX}/*", self._on_trackmap),
        ]
        self._thread = threading.Thread(target=self._run, name="railfbg-collector", daemon=True)
        self._thread.start()
        self._folder = threading.Thread(target=self._fold_loop, name="railfbg-fold", daemon=True)
        self._folder.start()

    # -- intake --------------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # On zenoh's thread: nothing here may raise, and nothing big may be kept.
        try:
            size = len(sample.payload)
            if size > MAX_PAYLOAD_BYTES:
                # Refused before it is copied out of zenoh's buffer; the worker records it.
                self._early.append(
                    (
                        str(sample.key_expr)[:300],
                        "oversized",
                        f"{size} bytes > {MAX_PAYLOAD_BYTES}",
                        size,
                    )
                )
                self._wake_worker()
                return
            with self._stats_lock:
                if self._queued_bytes + size > self.config.queue_max_bytes:
                    self._rejected["overload"] += 1
                    self.stats.rejected = dict(self._rejected)
                    return
                self._queued_bytes += size
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            item = (
                str(sample.key_expr),
                sample.payload.to_bytes(),
                att[:256] if att is not None else None,  # a signature is 84 bytes
                sample.kind == zenoh.SampleKind.PUT,
            )
        except Exception:
            self._reject("invalid")
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._unqueued(size)
            self._reject("overload")

    def _wake_worker(self) -> None:
        # An empty marker item wakes the worker (which is waiting on the queue) to record the
        # early rejections; a full queue is busy anyway.
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait(("", b"", None, False))

    def _take_early(self) -> list[_Rejection]:
        out: list[_Rejection] = []
        while True:
            try:
                out.append(self._early.popleft())
            except IndexError:
                return out

    def _unqueued(self, size: int) -> None:
        with self._stats_lock:
            self._queued_bytes -= size

    def _reject(self, reason: str) -> None:
        # Called from zenoh's threads (overload) and the worker.
        with self._stats_lock:
            self._rejected[reason] += 1
            self.stats.rejected = dict(self._rejected)

    def _validate(
        self, key: str, payload: bytes, att: bytes | None, is_put: bool
    ) -> tuple[Alert, bytes | None]:
        """The alert and the secret that verified it (None: unsigned collector)."""
        if not is_put:
            raise AlertError("not_put", f"{key}: a delete is not an alert")
        fleet, vehicle, side = parse_alert_key(key)
        used = self._verify(key, fleet, vehicle, payload, att)
        alert = parse_alert(payload)
        if (alert.fleet, alert.vehicle, alert.side) != (fleet, vehicle, side):
            raise AlertError(
                "key_mismatch",
                f"alert {alert.id} says {alert.fleet}/{alert.vehicle}/{alert.side}, key {key}",
            )
        return alert, used

    def _validate_sites(
        self, key: str, payload: bytes, att: bytes | None, is_put: bool
    ) -> tuple[SiteBatch, bytes | None]:
        """Site observations (railfbg.alerts.observations), checked like an alert."""
        if not is_put:
            raise AlertError("not_put", f"{key}: a delete is not site observations")
        fleet, vehicle = parse_sites_key(key)
        used = self._verify(key, fleet, vehicle, payload, att)
        batch = parse_site_batch(payload)
        if (batch.fleet, batch.vehicle) != (fleet, vehicle):
            raise AlertError(
                "key_mismatch", f"sites {batch.id} say {batch.fleet}/{batch.vehicle}, key {key}"
            )
        return batch, used

    def _verify(
        self, key: str, fleet: str, vehicle: str, payload: bytes, att: bytes | None
    ) -> bytes | None:
        """The secret that signed ``payload`` on ``key`` (None: an unsigned collector)."""
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise AlertError("oversized", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
        keys = self.config.keys
        used: bytes | None = None
        if keys is not None:
            name = f"{fleet}/{vehicle}"
            secret = keys.get(name)
            if secret is None:
                raise AlertError("unknown_vehicle", f"no key for {name}")
            for s in (secret, *self.config.old_keys.get(name, ())):
                if verify(s, key, payload, att):
                    used = s
                    break
            else:
                raise AlertError("bad_signature", f"{key}: missing or wrong HMAC")
        return used

    def _process(self, items: list[_Item]) -> None:
        good: list[Alert] = []
        raw: list[bytes] = []
        signed_with: list[bytes | None] = []
        sites: list[SiteBatch] = []
        sites_raw: list[bytes] = []
        sites_signed: list[bytes | None] = []
        rejections: list[_Rejection] = []
        nacks: dict[tuple[str, str], list[dict[str, str]]] = {}
        rejections.extend(self._take_early())
        n_received = len(rejections)
        for key, payload, att, is_put in items:
            if not key:
                continue  # a wake-up marker
            n_received += 1
            if is_sites_key(key):
                try:
                    batch, used = self._validate_sites(key, payload, att, is_put)
                    sites.append(batch)
                    sites_raw.append(payload)
                    sites_signed.append(used)
                except Exception as exc:  # the guard, as for alerts
                    reason, detail = _reason(exc)
                    rejections.append((key, reason, detail, len(payload)))
                    self._nack_for(key, payload, reason, nacks)
                continue
            try:
                alert, used = self._validate(key, payload, att, is_put)
                good.append(alert)
                raw.append(payload)
                signed_with.append(used)
            except Exception as exc:  # the guard: whatever one payload raises stays with it
                reason, detail = _reason(exc)
                rejections.append((key, reason, detail, len(payload)))
                self._nack_for(key, payload, reason, nacks)
        fresh = self._insert(good, raw, rejections)
        self.stats.received += n_received
        for _, reason, _, _ in rejections:
            self._reject(reason)
        self.stats.stored += sum(f is True for f in fresh)
        self.stats.duplicates += sum(f is False for f in fresh)
        # Duplicates are acked again: their first ack may be what was lost. One ack message per
        # vehicle and secret (two only while a rotation is under way).
        acks: dict[tuple[str, str, bytes | None], list[str]] = {}
        for a, ok, used in zip(good, fresh, signed_with, strict=True):
            if ok is not None:
                acks.setdefault((a.fleet, a.vehicle, used), []).append(a.id)
        if sites:
            # Stored and folded in one commit before the ack, like the alerts; a store error
            # raises out of here (nothing acked: the cars send again).
            new = self.fleet_maps.add(sites, sites_raw)
            self.stats.sites_stored += sum(new)
            self.stats.sites_duplicates += len(new) - sum(new)
            for b, used in zip(sites, sites_signed, strict=True):
                acks.setdefault((b.fleet, b.vehicle, used), []).append(b.id)
            if any(new):
                self._fold_wake.set()  # folded on the folder's thread: alerts do not wait
        for (fleet, vehicle, used), ids in acks.items():
            self._ack(fleet, vehicle, ids, nacks.pop((fleet, vehicle), []), used)
        for (fleet, vehicle), refused in nacks.items():
            self._ack(fleet, vehicle, [], refused, None)

    def _insert(
        self, good: list[Alert], raw: list[bytes], rejections: list[_Rejection]
    ) -> list[bool | None]:
        """Store a batch in one commit; if something in it makes the store raise other than
        an I/O or lock error, store one by one and reject (``invalid``) what still raises.

        Returns per alert True (new), False (stored already) or None (refused by the store).
        """
        try:
            return list(self.store.insert(good, rejections, raw))
        except (sqlite3.OperationalError, OSError):
            raise  # disk full, locked: nothing acked, the edges resend (see _run)
        except Exception:
            pass
        out: list[bool | None] = []
        for a, p in zip(good, raw, strict=True):
            try:
                out.extend(self.store.insert([a], payloads=[p]))
            except (sqlite3.OperationalError, OSError):
                raise
            except Exception as exc:
                rejections.append((a.key, "invalid", f"{a.id}: {_reason(exc)[1]}", 0))
                out.append(None)
        self.store.insert([], rejections)
        return out

    def _nack_for(
        self,
        key: str,
        payload: bytes,
        reason: str,
        nacks: dict[tuple[str, str], list[dict[str, str]]],
    ) -> None:
        """Note a permanent rejection for the ack message, if it can be told to a vehicle."""
        if reason not in PERMANENT_REASONS:
            return
        try:
            if is_sites_key(key):
                fleet, vehicle = parse_sites_key(key)
            else:
                fleet, vehicle, _ = parse_alert_key(key)
            # The id, if the payload is JSON enough to say one (it was refused: parse again,
            # bounded by the size check, guarded like the first time).
            d = json.loads(payload) if len(payload) <= MAX_PAYLOAD_BYTES else None
            alert_id = d.get("id") if isinstance(d, dict) else None
        except Exception:
            return
        if isinstance(alert_id, str) and ID_PATTERN.match(alert_id):
            nacks.setdefault((fleet, vehicle), []).append({"id": alert_id, "reason": reason})

    def _ack(
        self,
        fleet: str,
        vehicle: str,
        ids: list[str],
        rejected: list[dict[str, str]],
        secret: bytes | None,
    ) -> None:
        """Ack ``ids`` and tell ``rejected``, signed with ``secret`` (None: the vehicle's
        current one, if it has one)."""
        key = ack_key(fleet, vehicle)
        keys = self.config.keys
        known = keys is not None and f"{fleet}/{vehicle}" in keys
        pub = self._ack_pubs.get(key)
        if pub is None and not known and (keys is not None or len(self._ack_pubs) >= MAX_ACK_PUBS):
            # A vehicle without a key (only refusals go to it) or, unsigned, beyond the cap:
            # no publisher kept and no wait, so a flood of invented names can neither grow
            # memory nor stall the worker.
            pub = None
        elif pub is None:
            pub = self._session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                reliability=zenoh.Reliability.RELIABLE,
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
            self._ack_pubs[key] = pub
            # Just after a (re)start the car's ack subscriber may not be known here yet: a put
            # now would go nowhere and, with the car's back-off, the alert would wait its next
            # resend (seconds to a minute) for an ack. Wait briefly for the match, once per
            # car with a key (unsigned, anyone could make the worker wait for invented cars).
            deadline = time.monotonic() + (ACK_MATCH_WAIT_S if known else 0.0)
            with contextlib.suppress(Exception):
                while not _matched(pub) and time.monotonic() < deadline:
                    time.sleep(0.01)
        msg: dict[str, Any] = {
            "schema": ACK_SCHEMA,
            "version": 2 if rejected else 1,
            "collector": self.config.name,
            "ids": ids,
        }
        if rejected:
            msg["rejected"] = rejected
        payload = json.dumps(msg, separators=(",", ":")).encode()
        if secret is None:
            secret = (self.config.keys or {}).get(f"{fleet}/{vehicle}")
        att = None if secret is None else sign(secret, key, payload)
        try:
            if pub is None:
                self._session.put(key, payload, attachment=att)
            else:
                pub.put(payload, attachment=att)
        except Exception:  # the edge re-sends and we ack again
            self.stats.ack_errors += 1
            return
        self.stats.acked += len(ids)
        self.stats.nacked += len(rejected)
        self.stats.ack_messages += 1

    def _notify(self, fleets: list[str]) -> None:
        """Put a version notice for each fleet whose map changed (best effort: a car that
        misses one fetches at its next start)."""
        versions = self.fleet_maps.versions()
        for fleet in fleets:
            key = version_key(fleet)
            msg = {"schema": NOTICE_SCHEMA, "fleet": fleet, "map_version": versions.get(fleet)}
            try:
                pub = self._version_pubs.get(key)
                if pub is None:
                    pub = self._session.declare_publisher(
                        key, reliability=zenoh.Reliability.RELIABLE
                    )
                    self._version_pubs[key] = pub
                pub.put(json.dumps(msg, separators=(",", ":")))
                self.stats.trackmap_notices += 1
            except Exception as exc:
                self._error(f"trackmap notice {key}: {exc}")

    def fold_labels(self) -> list[str]:
        """Fold new dashboard labels into the fleet maps now and notify the cars; the fleets
        changed. (The folder's thread does this every ``labels_interval_s``.)"""
        changed = self.fleet_maps.fold_labels()
        self._notify(changed)
        return changed

    def fold_now(self) -> list[str]:
        """Fold every stored site-observation part not folded yet, and new labels, now, and
        notify the cars; the fleets changed. (The folder's thread does this on its own.)"""
        changed: set[str] = set()
        while True:
            n, fleets = self.fleet_maps.fold_pending()
            self.stats.sites_folded += n
            changed.update(fleets)
            if n == 0:
                break
        changed.update(self.fleet_maps.fold_labels())
        self._notify(sorted(changed))
        return sorted(changed)

    def _fold_loop(self) -> None:
        """The folder's thread: site-observation parts and labels into the fleet maps, a few
        parts per commit, then the version notices; never in the alerts' worker."""
        next_labels = 0.0
        while not self._stop.is_set():
            self._fold_wake.wait(min(1.0, self.config.labels_interval_s))
            self._fold_wake.clear()
            changed: set[str] = set()
            try:
                while not self._stop.is_set():
                    n, fleets = self.fleet_maps.fold_pending()
                    self.stats.sites_folded += n
                    changed.update(fleets)
                    if n == 0:
                        break
                now = time.monotonic()
                if now >= next_labels:
                    next_labels = now + self.config.labels_interval_s
                    changed.update(self.fleet_maps.fold_labels())
            except (sqlite3.Error, OSError, ValueError) as exc:  # a bad map row, a locked file
                self.stats.store_errors += 1
                self._error(f"fold {self.config.db_path}: {exc}")
                self._stop.wait(1.0)
            except Exception as exc:  # a bug of ours: say so, keep folding
                self.stats.worker_errors += 1
                self._error(f"folder: {type(exc).__name__}: {exc}")
                self._stop.wait(1.0)
            if changed:
                self._notify(sorted(changed))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                first = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            items = [first]
            while len(items) < self.config.batch_max:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            self._unqueued(sum(len(it[1]) for it in items if it[0]))
            self._process_guarded(items)

    def _process_guarded(self, items: list[_Item]) -> None:
        try:
            self._process(items)
        except (sqlite3.Error, OSError) as exc:
            # Disk full, database locked by another tool...: nothing of this batch was
            # acked, so the edges send it again; keep serving and say why.
            self.stats.store_errors += 1
            self._error(f"store {self.config.db_path}: {exc}")
            self._stop.wait(0.5)
        except Exception as exc:  # a bug of ours: say so, keep the worker alive
            self.stats.worker_errors += 1
            self._error(f"worker: {type(exc).__name__}: {exc}")

    def _error(self, text: str) -> None:
        self.last_error = text
        print(f"railfbg collect: {text[:300]}", file=sys.stderr, flush=True)

    # -- queries -------------------------------------------------------------------------------

    @staticmethod
    def _key_filter(key: str, prefix: str) -> dict[str, str]:
        """Fleet and vehicle from a query key like ``railfbg/history/<fleet>/<vehicle>/**``."""
        parts = key[len(prefix) :].strip("/").split("/")
        out: dict[str, str] = {}
        for name, seg in zip(("fleet", "vehicle"), parts, strict=False):
            if seg and "*" not in seg and "$" not in seg:
                out[name] = seg
        return out

    def _filter(self, query: zenoh.Query, prefix: str) -> HistoryFilter:
        # The stub types Parameters.__iter__ as returning a list; it yields (key, value) pairs.
        params = dict(cast("Iterable[tuple[str, str]]", query.parameters))
        params.update(self._key_filter(str(query.key_expr), prefix))
        return HistoryFilter.from_params(params)

    def _on_history(self, query: zenoh.Query) -> None:
        self.stats.queries += 1
        try:
            flt = self._filter(query, HISTORY_PREFIX)
            rows = self.store.history(flt)
        except (ValueError, OSError) as exc:
            self.stats.query_errors += 1
            query.reply_err(f"{query.selector}: {exc}")
            return
        for h in rows:
            a = h.alert
            key = f"{HISTORY_PREFIX}/{a.fleet}/{a.vehicle}/{a.side}/{a.id}"
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, h.to_json())

    def _on_sites(self, query: zenoh.Query) -> None:
        self.stats.queries += 1
        try:
            # The store knows what concludes what even when the filter leaves the conclusion
            # out (kind=break would drop the crack that concluded an early break).
            flt = replace(self._filter(query, SITES_PREFIX), current=True)
            sites = group_sites(self.store.query(flt), radius_m=self.config.site_radius_m)
        except (ValueError, OSError) as exc:
            self.stats.query_errors += 1
            query.reply_err(f"{query.selector}: {exc}")
            return
        for n, s in enumerate(sites):
            key = f"{SITES_PREFIX}/{s.fleet}/{n}"
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, json.dumps(asdict(s), separators=(",", ":")))

    def _on_trackmap(self, query: zenoh.Query) -> None:
        """Reply the fleet's map (railfbg.alerts.fleetmap) on ``railfbg/trackmap/<fleet>``,
        signed with the vehicle's secret when the query says ``?vehicle=<id>`` and the
        collector has its key; no map yet: an error reply saying so."""
        self.stats.trackmap_queries += 1
        try:
            fleet = str(query.key_expr)[len(TRACKMAP_PREFIX) + 1 :]
            if not _SEGMENT.match(fleet):
                raise ValueError(f"{fleet!r} is not a fleet id")
            params = dict(cast("Iterable[tuple[str, str]]", query.parameters))
            vehicle = params.get("vehicle", "")
            # Nothing is folded here: zenoh's thread must not wait on a fold (the folder's
            # thread folds labels every labels_interval_s and tells the cars).
            payload = self.fleet_maps.reply(fleet)
        except (ValueError, OSError, sqlite3.Error) as exc:
            self.stats.query_errors += 1
            query.reply_err(f"{query.selector}: {exc}")
            return
        if payload is None:
            query.reply_err(f"no track map for fleet {fleet} yet")
            return
        key = trackmap_key(fleet)
        secret = (self.config.keys or {}).get(f"{fleet}/{vehicle}") if vehicle else None
        att = None if secret is None else sign(secret, key, payload)
        query.reply(key, payload, attachment=att)

    def _on_stats(self, query: zenoh.Query) -> None:
        key = f"{STATS_PREFIX}/{self.config.name}"
        query.reply(key, json.dumps(self.stats_dict(), separators=(",", ":")))

    def stats_dict(self) -> dict[str, Any]:
        """Counters plus what is on disk, as published on the stats key."""
        d = asdict(self.stats)
        d["rejected"] = dict(self._rejected)
        d["rejected_total"] = sum(self._rejected.values())
        d["queued"] = self._queue.qsize()
        d["stored_total"] = self.store.count()
        d["last_error"] = self.last_error
        return d

    # -- lifecycle -----------------------------------------------------------------------------

    def close(self, timeout_s: float = 3.0) -> None:
        """Stop intake, finish what is queued within ``timeout_s``, close session and database.

        What is still queued then is left: it was not acked, so the edges send it again.
        """
        deadline = time.monotonic() + timeout_s
        with contextlib.suppress(Exception):
            for e in self._entities[:1]:  # the subscriber: nothing more comes in
                e.undeclare()
        self._stop.set()
        self._fold_wake.set()
        self._thread.join(timeout=max(0.1, deadline - time.monotonic()))
        self._folder.join(timeout=max(0.1, deadline - time.monotonic()))
        while not self._thread.is_alive() and time.monotonic() < deadline:
            rest: list[_Item] = []
            while len(rest) < self.config.batch_max:
                try:
                    rest.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            if not rest:
                break
            self._process_guarded(rest)
        with contextlib.suppress(Exception):
            self._session.close()  # type: ignore[no-untyped-call]
        if not self._thread.is_alive():
            self.store.close()
        if not self._folder.is_alive():
            self.fleet_maps.close()  # what is not folded yet is folded after the next start

    def __enter__(self) -> Collector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
