"""The edge side: commit to the outbox, publish over zenoh, forget only what the wayside acked.

Ack protocol: the collector, after committing alerts to its database, puts a JSON list of their
ids on ``railfbg/ack/<fleet>/<vehicle>`` (reliable, blocking, high priority, signed with the
vehicle's secret when one is configured). The edge subscribes there and deletes those ids from
the outbox. A pub/sub ack rather than a query/reply per alert because it batches (one ack per
collector commit, not per alert, which is what makes thousands per second possible), it goes
through zenohd routers like any other sample, and it needs no request state on the edge: a lost
ack only means the alert is sent again, and the collector stores an id once and acks it again.

Re-sending: a background thread sends outbox rows again, oldest first, when they are due, and
makes every row due at once when a wayside subscriber appears (zenoh's matching status going
true is our "link is back"). After its n-th send without an ack a row waits
``min(resend_max_s, resend_interval_s * 2**(n-1))``, of which the second half is random (equal
jitter: cars that lost the link together do not come back in step). What goes out is clocked
by the acks, like TCP's window: at most ``window`` alerts are in flight (sent, not yet acked);
the window grows by what is acked and halves when an ack does not come within the current
back-off, between ``resend_batch_min`` and ``resend_batch``; so a backlog drains at the rate the
link and the collector take, not in a storm of resends.

Refusals for good: an ack message may list ``rejected`` ids with a reason (see
:mod:`railfbg.alerts.collector`); those rows move to the outbox's dead letters. Only a signed
message is believed (when the edge has a secret), with one exception: ``unknown_vehicle`` comes
from a collector that has no key for this car and so cannot sign; believing it moves alerts
aside (kept, counted in health, requeued by ``railfbg alerts --requeue``), it never deletes one.
"""

from __future__ import annotations

import functools
import json
import random
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from railfbg.alerts.bounds import ID_PATTERN, PERMANENT_REASONS, SIDES
from railfbg.alerts.link import LinkConfig
from railfbg.alerts.observations import SITES_SEGMENT, SiteBatch, sites_key
from railfbg.alerts.outbox import POLICY, Outbox, Row
from railfbg.alerts.schema import (
    Alert,
    ack_key,
    alert_key,
    check_segment,
    health_key,
)
from railfbg.alerts.signing import sign, verify

HEALTH_SCHEMA = "railfbg.health"


@dataclass
class PublisherConfig:
    """Edge settings. Intervals in seconds; ``secret`` is the vehicle's HMAC key (None: unsigned).

    Back-off: the first resend after ``resend_interval_s``, doubling up to ``resend_max_s``.
    In flight at once: ``resend_batch_min`` .. ``resend_batch`` alerts (see the module doc).
    """

    fleet: str
    vehicle: str
    outbox_path: str | Path
    link: LinkConfig = field(default_factory=LinkConfig)
    outbox_capacity: int = 10_000
    resend_interval_s: float = 2.0
    resend_max_s: float = 60.0
    resend_batch: int = 2000
    resend_batch_min: int = 50
    heartbeat_interval_s: float = 1.0
    secret: bytes | None = None


@dataclass
class Counters:
    """What the publisher has done since it started (the outbox keeps its own dropped counts)."""

    published: int = 0
    resent: int = 0
    acked: int = 0
    acks_received: int = 0
    rejected_acks: int = 0
    send_errors: int = 0
    session_errors: int = 0
    dead_lettered: int = 0
    window: int = 0


def _refusals(raw: Any) -> list[tuple[str, str, str]]:
    """The ``rejected`` part of an ack message as (id, reason, detail); TypeError if malformed."""
    if not isinstance(raw, list):
        raise TypeError("rejected must be a list")
    out: list[tuple[str, str, str]] = []
    for r in raw:
        if not isinstance(r, dict):
            raise TypeError("rejected entries must be objects")
        alert_id, reason = r.get("id"), r.get("reason")
        if not isinstance(alert_id, str) or not ID_PATTERN.match(alert_id):
            raise TypeError("rejected id must be an alert id")
        if not isinstance(reason, str) or reason not in PERMANENT_REASONS:
            continue  # a reason this edge does not know as final: keep resending
        detail = r.get("detail")
        out.append((alert_id, reason, detail[:300] if isinstance(detail, str) else ""))
    return out


class Publisher:
    """Publishes alerts of one vehicle; see the module docstring for the protocol.

    The session is opened in the constructor; if that fails (client mode with the router out of
    reach, e.g. in a tunnel) the publisher still accepts alerts into the outbox and keeps trying
    to open the session in the background.
    """

    def __init__(self, config: PublisherConfig) -> None:
        check_segment(config.fleet, "fleet")
        check_segment(config.vehicle, "vehicle")
        self.config = config
        self.counters = Counters()
        self.outbox = Outbox(config.outbox_path, config.outbox_capacity)
        self._zconfig = config.link.to_zenoh()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._session: zenoh.Session | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._health_pub: zenoh.Publisher | None = None
        self._entities: list[Any] = []
        self._matching = False  # a wayside subscriber matches one of our alert keys
        self._side_matching: dict[str, bool] = {}
        self._force_resend = True  # whatever a previous run left in the outbox goes first
        # Ack-clocked window (module doc): ids sent and not yet acked -> when each times out.
        self._inflight: dict[str, float] = {}
        self._window = max(config.resend_batch_min, min(config.resend_batch, 200))
        self._rng = random.Random()
        self.last_error: str | None = None
        # Called on zenoh's thread with the ids of every verified ack (e.g. for latency figures).
        self.on_ack: Callable[[list[str]], None] | None = None
        # Called on the publisher's thread for each heartbeat: more to report (the edge's
        # engine, vehicle-bus and detector counters), under "edge".
        self.health_extra: Callable[[], dict[str, Any]] | None = None
        # More subscriptions on the session (the track map's version notices), declared again
        # whenever the session is (re)opened.
        self._subscriptions: list[tuple[str, Callable[[zenoh.Sample], None]]] = []
        self._try_open()
        self._thread = threading.Thread(target=self._run, name="railfbg-publisher", daemon=True)
        self._thread.start()

    # -- session -------------------------------------------------------------------------------

    def _try_open(self) -> bool:
        try:
            session = zenoh.open(self._zconfig)
        except Exception as exc:  # zenoh.ZError: unreachable router, refused credentials
            self.counters.session_errors += 1
            self.last_error = f"zenoh open: {exc}"
            return False
        cfg = self.config
        # Subscribe to acks before the first put, so no ack can come back before we listen.
        self._entities.append(
            session.declare_subscriber(ack_key(cfg.fleet, cfg.vehicle), self._on_ack)
        )
        pubs = {
            side: session.declare_publisher(
                alert_key(cfg.fleet, cfg.vehicle, side),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                reliability=zenoh.Reliability.RELIABLE,
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
            for side in SIDES
        }
        for side, pub in pubs.items():
            self._entities.append(
                pub.declare_matching_listener(functools.partial(self._on_matching, side))
            )
        # Site observations (railfbg.alerts.observations): same path, their own key.
        pubs[SITES_SEGMENT] = session.declare_publisher(
            sites_key(cfg.fleet, cfg.vehicle),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA,
            reliability=zenoh.Reliability.RELIABLE,
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )
        self._health_pub = session.declare_publisher(
            health_key(cfg.fleet, cfg.vehicle),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_LOW,
            reliability=zenoh.Reliability.BEST_EFFORT,
            encoding=zenoh.Encoding.APPLICATION_JSON,
        )
        for key, callback in list(self._subscriptions):
            self._entities.append(session.declare_subscriber(key, callback))
        with self._lock:
            self._session, self._pubs = session, pubs
        return True

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        """Subscribe ``callback`` to ``key`` on the publisher's session, now if it is open and
        again whenever it opens (called on zenoh's threads: it must not block or raise)."""
        with self._lock:
            self._subscriptions.append((key, callback))
            session = self._session
        if session is not None:
            self._entities.append(session.declare_subscriber(key, callback))

    def query(self, selector: str, timeout_s: float) -> list[tuple[str, bytes, bytes | None]]:
        """The replies to a zenoh query on the session (key, payload, attachment), error
        replies left out; OSError if there is no session (the wayside out of reach)."""
        session = self._session
        if session is None:
            raise OSError(self.last_error or "no zenoh session")
        out: list[tuple[str, bytes, bytes | None]] = []
        try:
            for reply in session.get(selector, timeout=timeout_s):
                ok = reply.ok
                if ok is None:
                    continue
                att = ok.attachment.to_bytes() if ok.attachment is not None else None
                out.append((str(ok.key_expr), ok.payload.to_bytes(), att))
        except Exception as exc:  # zenoh.ZError: the session closed under us
            raise OSError(f"zenoh get {selector}: {exc}") from None
        return out

    def _on_matching(self, side: str, status: zenoh.MatchingStatus) -> None:
        self._side_matching[side] = bool(status.matching)
        matching = any(self._side_matching.values())
        if matching and not self._matching:
            self._force_resend = True
            self._wake.set()
        self._matching = matching

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            self._handle_ack(sample.payload.to_bytes(), sample.attachment, str(sample.key_expr))
        except Exception as exc:  # on zenoh's thread: one odd message must not stop the acks
            self.counters.rejected_acks += 1
            self.last_error = f"ack: {type(exc).__name__}: {exc}"

    def _handle_ack(self, payload: bytes, attachment: Any, key: str) -> None:
        att = attachment.to_bytes() if attachment is not None else None
        secret = self.config.secret
        signed = secret is None or verify(secret, key, payload, att)
        try:
            msg = json.loads(payload) if len(payload) <= 1 << 20 else None
            ids = msg["ids"] if isinstance(msg, dict) else None
            if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
                raise TypeError("ids must be a list of strings")
            refused = _refusals(msg.get("rejected", []) if isinstance(msg, dict) else [])
        except (ValueError, KeyError, TypeError, RecursionError):
            self.counters.rejected_acks += 1
            return
        if not signed:
            # A forged ack would make us delete an alert the wayside never stored; only an
            # unknown_vehicle refusal may come unsigned (module doc).
            refused = [r for r in refused if r[1] == "unknown_vehicle"]
            if not refused or ids:
                self.counters.rejected_acks += 1
            if not refused:
                return
            ids = []
        self.counters.acks_received += 1
        try:
            if ids:
                self.counters.acked += self.outbox.ack(ids)
            if refused:
                self.counters.dead_lettered += self.outbox.dead_letter(refused)
        except sqlite3.Error as exc:  # the ids stay; a later ack of the re-send removes them
            self.last_error = f"outbox {self.outbox.path}: ack: {exc}"
            return
        with self._lock:
            for i in ids:
                self._inflight.pop(i, None)
            for r in refused:
                self._inflight.pop(r[0], None)
            # Additive growth by what came back (TCP's slow start): the link takes this much.
            self._window = min(self.config.resend_batch, self._window + len(ids))
        self._wake.set()  # room in the window: the resend loop may send more
        hook = self.on_ack
        if hook is not None and ids:
            hook(ids)

    # -- publishing ----------------------------------------------------------------------------

    def _check(self, alert: Alert) -> None:
        if alert.fleet != self.config.fleet or alert.vehicle != self.config.vehicle:
            raise ValueError(
                f"alert {alert.id} is for {alert.fleet}/{alert.vehicle}, this publisher is "
                f"{self.config.fleet}/{self.config.vehicle}"
            )

    def _send(self, key: str, payload: bytes) -> bool:
        pub = self._pubs.get(key.rsplit("/", 1)[-1])
        if pub is None:
            return False
        secret = self.config.secret
        try:
            if secret is None:
                pub.put(payload)
            else:
                pub.put(payload, attachment=sign(secret, key, payload))
        except Exception as exc:  # session closed under us; the outbox still holds the alert
            self.counters.send_errors += 1
            self.last_error = f"zenoh put {key}: {exc}"
            return False
        return True

    def publish(self, alert: Alert) -> bool:
        """Commit ``alert`` to the outbox (durably), then publish it.

        Returns False if the outbox policy refused it (a crack when the outbox is full of breaks).
        """
        return bool(self.publish_many([alert]))

    def publish_many(self, alerts: Sequence[Alert]) -> int:
        """Commit several alerts in one transaction (one fsync), then publish each; count held.

        AlertError (nothing committed) if one is not a valid alert: the collector's own check.
        """
        for a in alerts:
            self._check(a)
        now = time.time_ns()
        held = self.outbox.add(alerts, sent_ns=now, due_ns=now + self._backoff_ns(1))
        timeout = time.monotonic() + self.config.resend_interval_s
        for a in held:
            if self._send(a.key, a.to_json()):
                self.counters.published += 1
                with self._lock:
                    self._inflight[a.id] = timeout
        return len(held)

    def publish_sites(self, batches: Sequence[SiteBatch]) -> int:
        """Commit a run's site observations (one transaction), then publish each part; count
        held. They are acked, resent and dead-lettered like alerts (module doc)."""
        for b in batches:
            if b.fleet != self.config.fleet or b.vehicle != self.config.vehicle:
                raise ValueError(f"site observations {b.id} are for {b.fleet}/{b.vehicle}")
        rows = [Row(b.id, "sites", b.key, b.to_json()) for b in batches]
        now = time.time_ns()
        held = self.outbox.add_rows(rows, sent_ns=now, due_ns=now + self._backoff_ns(1))
        timeout = time.monotonic() + self.config.resend_interval_s
        for r in held:
            if self._send(r.key, r.payload):
                with self._lock:
                    self._inflight[r.id] = timeout
        return len(held)

    def _backoff_ns(self, attempts: int) -> int:
        """Wait after the ``attempts``-th send: capped doubling, second half random (ns)."""
        cfg = self.config
        b = min(cfg.resend_max_s, cfg.resend_interval_s * 2.0 ** min(max(attempts - 1, 0), 30))
        return int((b / 2 + self._rng.random() * b / 2) * 1e9)

    def _room(self) -> int:
        """How many more may go now: the window less what is in flight (expiring the late)."""
        now = time.monotonic()
        with self._lock:
            late = [i for i, t in self._inflight.items() if t < now]
            for i in late:
                del self._inflight[i]
            if late:  # losses: the link (or the collector) takes less than we sent
                self._window = max(self.config.resend_batch_min, self._window // 2)
            self.counters.window = self._window
            return max(0, self._window - len(self._inflight))

    def resend_due(self) -> int:
        """Send what is due (all of it after a reconnect), as far as the window allows."""
        now = time.time_ns()
        if self._force_resend:
            self._force_resend = False
            self.outbox.make_due(now)
        if not self._matching and self._inflight:
            # No wayside is listening: puts would be dropped. The matching edge makes all due
            # when one appears; a trickle (the back-off's own pace, one batch in flight) still
            # covers a matching status that a router topology might not report.
            return 0
        room = self._room()
        if room <= 0:
            return 0
        rows = self.outbox.due(now, room)
        if not rows:
            return 0
        sent_ns = time.time_ns()
        ok: list[tuple[int, int]] = []
        timeout = time.monotonic()
        for r in rows:
            if self._stop.is_set() or not self._send(r.key, r.payload):
                break
            wait = self._backoff_ns(r.attempts + 1)
            ok.append((r.seq, sent_ns + wait))
            with self._lock:
                self._inflight[r.id] = timeout + wait / 1e9
        self.outbox.mark_sent(ok, sent_ns)
        self.counters.resent += len(ok)
        return len(ok)

    # -- health --------------------------------------------------------------------------------

    def link_up(self) -> bool:
        """True when a wayside subscriber matches our alert keys."""
        return self._session is not None and self._matching

    def health(self) -> dict[str, Any]:
        """The heartbeat as a dict (also what is published on the health key)."""
        st = self.outbox.stats()
        return {
            "schema": HEALTH_SCHEMA,
            "version": 1,
            "fleet": self.config.fleet,
            "vehicle": self.config.vehicle,
            "time_ns": time.time_ns(),
            "link": "up" if self.link_up() else "down",
            "session": self._session is not None,
            "counters": asdict(self.counters),
            "outbox": {
                "depth": st.depth,
                "breaks": st.breaks,
                "capacity": st.capacity,
                "oldest_created_ns": st.oldest_created_ns,
                "dropped_crack": st.dropped_crack,
                "dropped_break": st.dropped_break,
                "refused_crack": st.refused_crack,
                "dead_letters": st.dead_letters,
                "sites": st.sites,
                "dropped_sites": st.dropped_sites,
                "policy": POLICY,
            },
            "last_error": self.last_error,
            **self._extra(),
        }

    def _extra(self) -> dict[str, Any]:
        if self.health_extra is None:
            return {}
        try:
            return {"edge": self.health_extra()}
        except Exception as exc:  # a failing reporter must not stop the heartbeat
            return {"edge": {"error": str(exc)}}

    def _beat(self) -> None:
        pub = self._health_pub
        if pub is None:
            return
        try:
            pub.put(json.dumps(self.health(), separators=(",", ":")))
        except Exception as exc:  # best effort by design
            self.last_error = f"health put: {exc}"

    # -- lifecycle -----------------------------------------------------------------------------

    def _run(self) -> None:
        tick = min(0.1, self.config.resend_interval_s / 4)
        next_beat = 0.0
        next_open = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self._session is None and now >= next_open and not self._try_open():
                next_open = now + self.config.link.retry_max_s
                self._wake.wait(tick)
                self._wake.clear()
                continue
            if self._session is not None:
                self.resend_due()
            if now >= next_beat:
                self._beat()
                next_beat = now + self.config.heartbeat_interval_s
            self._wake.wait(tick)
            self._wake.clear()

    def flush(self, timeout_s: float) -> bool:
        """Wait until every alert in the outbox is acknowledged; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while len(self.outbox):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> None:
        """Stop the background thread and close the session; the outbox keeps unacked alerts."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        with self._lock:
            session, self._session = self._session, None
            self._pubs = {}
        if session is not None:
            session.close()  # type: ignore[no-untyped-call]
        self.outbox.close()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
