"""The collector's SQLite file as its stores open it."""

from __future__ import annotations

import sqlite3
from pathlib import Path


def open_durable(path: str | Path, schema: str) -> sqlite3.Connection:
    """A connection for one thread-safe store of the collector's file: autocommit (the store
    runs its own transactions), a 5 s wait on a busy file, WAL (readers see the last commit
    while a writer works) and a full sync per commit (what the wayside acknowledged, or
    someone walked the track to label, survives a power cut); ``schema`` run on it.
    sqlite3.Error if the file cannot be opened or is not a database."""
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    db.execute("PRAGMA busy_timeout=5000")
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    db.executescript(schema)
    return db
