"""The edge's durable outbox: every alert is committed here before it is published.

SQLite on disk in WAL mode with ``synchronous=FULL``: in WAL mode FULL fsyncs the log on every
commit, so once :meth:`Outbox.add` returns the alert survives a power cut (NORMAL would only
guarantee the database is not corrupted, and could lose the last commits). A row leaves the
outbox only when the wayside acknowledges its id.

Bound and policy: at most ``capacity`` alerts. When a new alert arrives at a full outbox, the
oldest *crack* is evicted; if the outbox holds only breaks, a new crack is refused, and a new break
evicts the oldest break. So breaks are the last to go. Every eviction is counted per kind in a
table of the same database, survives restarts, and is reported in health.

Re-sends: each row has ``due_ns``, when it may be sent again; the publisher sets it after every
send with an exponential back-off (see :mod:`railfbg.alerts.publisher`).

Dead letters: an alert the wayside refused for good (it says why in its ack message, e.g.
``unknown_vehicle`` or a schema reason) moves to table ``dead_letters`` of the same file with the
reason: kept, counted in health, listed by ``railfbg alerts --dead-letters --outbox FILE`` and put
back by ``--requeue`` once the cause is fixed; never resent on its own. An ack of its id (some
wayside stored it after all) removes it from there too.

Site observations (railfbg.alerts.observations) share the outbox as rows of kind ``sites``: the
same durability, resends and acks; when the outbox is full they are the first to go (oldest
first, counted as ``dropped_sites``), before any crack.

Every alert is checked by :func:`~railfbg.alerts.schema.validate_for_outbox` (the collector's
own parser, on the alert's own bytes) before it is committed.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from railfbg.alerts.schema import Alert, validate_for_outbox

POLICY = (
    "full: evict oldest crack; when only breaks are held refuse a new crack, "
    "or evict the oldest break for a new break"
)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    key TEXT NOT NULL,
    payload BLOB NOT NULL,
    created_ns INTEGER NOT NULL,
    last_sent_ns INTEGER NOT NULL DEFAULT 0,
    attempts INTEGER NOT NULL DEFAULT 0,
    due_ns INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS outbox_kind_seq ON outbox (kind, seq);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS dead_letters (
    seq INTEGER PRIMARY KEY,
    id TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL,
    key TEXT NOT NULL,
    payload BLOB NOT NULL,
    created_ns INTEGER NOT NULL,
    attempts INTEGER NOT NULL,
    reason TEXT NOT NULL,
    detail TEXT NOT NULL,
    dead_ns INTEGER NOT NULL
);
"""
_DUE_INDEX = "CREATE INDEX IF NOT EXISTS outbox_due ON outbox (due_ns, seq)"


@dataclass(frozen=True)
class Pending:
    """An alert waiting for its acknowledgement."""

    seq: int
    id: str
    key: str
    payload: bytes
    attempts: int


@dataclass(frozen=True)
class Row:
    """A message to commit: its id, kind ("crack", "break" or "sites"), key and payload."""

    id: str
    kind: str
    key: str
    payload: bytes


@dataclass(frozen=True)
class OutboxStats:
    """What the outbox holds and has dropped (counts since the file was created)."""

    depth: int
    breaks: int
    capacity: int
    oldest_created_ns: int | None
    dropped_crack: int
    dropped_break: int
    refused_crack: int
    dead_letters: int = 0
    sites: int = 0
    """Site-observation rows held."""
    dropped_sites: int = 0


@dataclass(frozen=True)
class DeadLetter:
    """An alert the wayside refused for good, and why (its reason tag and detail)."""

    seq: int
    id: str
    kind: str
    key: str
    payload: bytes
    created_ns: int
    attempts: int
    reason: str
    detail: str
    dead_ns: int


class Outbox:
    """A bounded, durable FIFO of alerts keyed by id; safe to share between threads."""

    def __init__(self, path: str | Path, capacity: int = 10_000) -> None:
        if capacity < 1:
            raise ValueError(f"outbox capacity must be >= 1, got {capacity}")
        self.path = Path(path)
        self.capacity = capacity
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            # `railfbg alerts --dead-letters --requeue` may open the file of a running edge.
            self._db.execute("PRAGMA busy_timeout=5000")
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            cols = {str(r[1]) for r in self._db.execute("PRAGMA table_info(outbox)")}
            if "due_ns" not in cols:  # a file from before back-off: every row due now
                self._db.execute("ALTER TABLE outbox ADD COLUMN due_ns INTEGER NOT NULL DEFAULT 0")
            self._db.execute(_DUE_INDEX)
            self._depth: int = self._db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0]
            self._breaks: int = self._db.execute(
                "SELECT COUNT(*) FROM outbox WHERE kind='break'"
            ).fetchone()[0]
            self._sites: int = self._db.execute(
                "SELECT COUNT(*) FROM outbox WHERE kind='sites'"
            ).fetchone()[0]
        except sqlite3.Error as exc:
            raise OSError(f"outbox {self.path}: cannot open: {exc}") from None
        self._lock = threading.Lock()

    def close(self) -> None:
        """Close the database (committed rows stay on disk)."""
        with self._lock:
            self._db.close()

    def __len__(self) -> int:
        return self._depth

    def _bump(self, name: str, n: int = 1) -> None:
        self._db.execute(
            "INSERT INTO counters(name, value) VALUES(?, ?) "
            "ON CONFLICT(name) DO UPDATE SET value = value + excluded.value",
            (name, n),
        )

    def _make_room(self, kind: str) -> bool:
        """Evict one row per the policy; False if the new alert itself must be refused."""
        if self._sites:
            (seq,) = self._db.execute(
                "SELECT seq FROM outbox WHERE kind='sites' ORDER BY seq LIMIT 1"
            ).fetchone()
            self._db.execute("DELETE FROM outbox WHERE seq=?", (seq,))
            self._bump("dropped_sites")
            self._depth -= 1
            self._sites -= 1
            return True
        if kind == "sites":
            self._bump("dropped_sites")
            return False  # observations never push out an alert
        if self._breaks < self._depth:
            (seq,) = self._db.execute(
                "SELECT seq FROM outbox WHERE kind='crack' ORDER BY seq LIMIT 1"
            ).fetchone()
            self._db.execute("DELETE FROM outbox WHERE seq=?", (seq,))
            self._bump("dropped_crack")
            self._depth -= 1
            return True
        if kind == "crack":
            self._bump("refused_crack")
            return False
        (seq,) = self._db.execute("SELECT MIN(seq) FROM outbox").fetchone()
        self._db.execute("DELETE FROM outbox WHERE seq=?", (seq,))
        self._bump("dropped_break")
        self._depth -= 1
        self._breaks -= 1
        return True

    def add(
        self, alerts: Sequence[Alert], sent_ns: int | None = None, due_ns: int = 0
    ) -> list[Alert]:
        """Commit ``alerts`` durably in one transaction; return those now held.

        An id already in the outbox is not added twice. ``sent_ns`` marks the rows as sent at that
        time (the caller publishes right after the commit) and ``due_ns`` is when they may be sent
        again. AlertError (nothing committed) if one of them is not a valid alert.
        """
        for a in alerts:
            validate_for_outbox(a)
        rows = [Row(a.id, a.kind, a.key, a.to_json()) for a in alerts]
        held = {id(r) for r in self.add_rows(rows, sent_ns, due_ns)}
        return [a for a, r in zip(alerts, rows, strict=True) if id(r) in held]

    def add_rows(
        self, rows: Sequence[Row], sent_ns: int | None = None, due_ns: int = 0
    ) -> list[Row]:
        """:meth:`add` for rows already encoded (site observations: kind ``sites``); the
        caller has validated them. Returns those now held."""
        now = time.time_ns()
        held: list[Row] = []
        with self._lock:
            depth, breaks, sites = self._depth, self._breaks, self._sites
            try:
                self._db.execute("BEGIN IMMEDIATE")
                for a in rows:
                    if self._depth >= self.capacity and not self._make_room(a.kind):
                        continue
                    cur = self._db.execute(
                        "INSERT OR IGNORE INTO outbox(id, kind, key, payload, created_ns, "
                        "last_sent_ns, attempts, due_ns) VALUES(?, ?, ?, ?, ?, ?, ?, ?)",
                        (
                            a.id,
                            a.kind,
                            a.key,
                            a.payload,
                            now,
                            sent_ns or 0,
                            int(bool(sent_ns)),
                            due_ns,
                        ),
                    )
                    if cur.rowcount:
                        self._depth += 1
                        self._breaks += a.kind == "break"
                        self._sites += a.kind == "sites"
                        held.append(a)
                self._db.execute("COMMIT")
            except BaseException as exc:
                # Keep the in-memory counts equal to what is on disk.
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                self._depth, self._breaks, self._sites = depth, breaks, sites
                if isinstance(exc, sqlite3.Error):
                    # The caller must know these alerts are NOT durable (disk full, I/O error).
                    raise OSError(f"outbox {self.path}: cannot commit: {exc}") from None
                raise
        return held

    def ack(self, ids: Sequence[str]) -> int:
        """Remove acknowledged ids (from the dead letters too); return how many the outbox held
        (unknown ids are ignored)."""
        if not ids:
            return 0
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                removed = breaks = sites = 0
                for i in ids:
                    row = self._db.execute("DELETE FROM outbox WHERE id=? RETURNING kind", (i,))
                    for (kind,) in row.fetchall():
                        removed += 1
                        breaks += kind == "break"
                        sites += kind == "sites"
                self._db.executemany("DELETE FROM dead_letters WHERE id=?", [(i,) for i in ids])
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._depth -= removed
            self._breaks -= breaks
            self._sites -= sites
        return removed

    def due(self, now_ns: int, limit: int) -> list[Pending]:
        """Oldest-first rows due at ``now_ns`` (``due_ns <= now_ns``; never-sent rows are due
        at once)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT seq, id, key, payload, attempts FROM outbox WHERE due_ns <= ? "
                "ORDER BY seq LIMIT ?",
                (now_ns, limit),
            ).fetchall()
        return [Pending(int(s), str(i), str(k), bytes(p), int(n)) for s, i, k, p, n in rows]

    def mark_sent(self, sent: Sequence[tuple[int, int]], sent_ns: int) -> None:
        """Record (re-)sends as (seq, due_ns): when each may go again. Losing this on a crash is
        fine (the row is sent again sooner)."""
        if not sent:
            return
        with self._lock:
            self._db.execute("BEGIN")
            self._db.executemany(
                "UPDATE outbox SET last_sent_ns=?, attempts=attempts+1, due_ns=? WHERE seq=?",
                [(sent_ns, due, s) for s, due in sent],
            )
            self._db.execute("COMMIT")

    def make_due(self, now_ns: int = 0) -> int:
        """Every row due at ``now_ns`` (the link is back: no reason to wait out a back-off)."""
        with self._lock:
            cur = self._db.execute("UPDATE outbox SET due_ns=? WHERE due_ns > ?", (now_ns, now_ns))
            return int(cur.rowcount)

    def dead_letter(self, refused: Sequence[tuple[str, str, str]]) -> int:
        """Move (id, reason, detail) rows to the dead letters; return how many were held."""
        if not refused:
            return 0
        now = time.time_ns()
        moved = breaks = sites = 0
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for alert_id, reason, detail in refused:
                    row = self._db.execute(
                        "DELETE FROM outbox WHERE id=? RETURNING seq, id, kind, key, payload, "
                        "created_ns, attempts",
                        (alert_id,),
                    ).fetchone()
                    if row is None:
                        continue
                    self._db.execute(
                        "INSERT OR REPLACE INTO dead_letters(seq, id, kind, key, payload, "
                        "created_ns, attempts, reason, detail, dead_ns) "
                        "VALUES(?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                        (*row, reason[:64], detail[:300], now),
                    )
                    moved += 1
                    breaks += row[2] == "break"
                    sites += row[2] == "sites"
                self._bump("dead_lettered", moved)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._depth -= moved
            self._breaks -= breaks
            self._sites -= sites
        return moved

    def dead_letters(self, limit: int = 10_000) -> list[DeadLetter]:
        """The dead letters, oldest alert first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT seq, id, kind, key, payload, created_ns, attempts, reason, detail, "
                "dead_ns FROM dead_letters ORDER BY seq LIMIT ?",
                (limit,),
            ).fetchall()
        return [
            DeadLetter(int(s), str(i), str(k), str(key), bytes(p), int(c), int(a), str(r),
                       str(d), int(t))
            for s, i, k, key, p, c, a, r, d, t in rows
        ]  # fmt: skip

    def requeue(self, ids: Sequence[str] | None = None) -> int:
        """Put dead letters (all, or these ids) back into the outbox, due now; return how many.

        They keep their place in the order (their original seq) and count against the
        capacity like any alert (the policy may evict cracks to make room).
        """
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                where, args = ("", []) if ids is None else (
                    f" WHERE id IN ({','.join('?' * len(ids))})", list(ids)
                )  # fmt: skip
                rows = self._db.execute(
                    "SELECT seq, id, kind, key, payload, created_ns FROM dead_letters"
                    + where
                    + " ORDER BY seq",
                    args,
                ).fetchall()
                n = 0
                for seq, alert_id, kind, key, payload, created in rows:
                    if self._depth >= self.capacity and not self._make_room(kind):
                        continue
                    cur = self._db.execute(
                        "INSERT OR IGNORE INTO outbox(seq, id, kind, key, payload, created_ns, "
                        "due_ns) VALUES(?, ?, ?, ?, ?, ?, 0)",
                        (seq, alert_id, kind, key, payload, created),
                    )
                    self._db.execute("DELETE FROM dead_letters WHERE seq=?", (seq,))
                    if cur.rowcount:  # else the outbox holds that id already
                        self._depth += 1
                        self._breaks += kind == "break"
                        self._sites += kind == "sites"
                        n += 1
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return n

    def ids(self) -> list[str]:
        """Ids held, oldest first."""
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT id FROM outbox ORDER BY seq")]

    def stats(self) -> OutboxStats:
        """Depth, breaks held and the dropped counters."""
        with self._lock:
            counters = dict(self._db.execute("SELECT name, value FROM counters").fetchall())
            (oldest,) = self._db.execute("SELECT MIN(created_ns) FROM outbox").fetchone()
            (dead,) = self._db.execute("SELECT COUNT(*) FROM dead_letters").fetchone()
        return OutboxStats(
            depth=self._depth,
            breaks=self._breaks,
            capacity=self.capacity,
            oldest_created_ns=oldest,
            dropped_crack=int(counters.get("dropped_crack", 0)),
            dropped_break=int(counters.get("dropped_break", 0)),
            refused_crack=int(counters.get("refused_crack", 0)),
            dead_letters=int(dead),
            sites=self._sites,
            dropped_sites=int(counters.get("dropped_sites", 0)),
        )
