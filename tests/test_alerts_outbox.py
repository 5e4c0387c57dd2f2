"""The durable outbox on a real SQLite file: order, acks, bounds and policy, reopen."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from alerts_helpers.edge import make_alert
from railfbg.alerts import Alert, Outbox


def alerts(kinds: str, start: int = 0) -> list[Alert]:
    """One alert per letter: c = crack, b = break."""
    out = []
    for n, k in enumerate(kinds):
        a = make_alert("f1", "v1", k, start + n)
        out.append(Alert(**{**a.__dict__, "kind": "crack" if k == "c" else "break"}))
    return out


def test_pragmas_make_commits_durable(tmp_path: Path) -> None:
    ob = Outbox(tmp_path / "o.db")
    mode = ob._db.execute("PRAGMA journal_mode").fetchone()[0]
    sync = ob._db.execute("PRAGMA synchronous").fetchone()[0]
    assert (mode, sync) == ("wal", 2)  # 2 = FULL: the WAL is fsynced at every commit


def test_oldest_first_ack_removes_and_reopen_keeps(tmp_path: Path) -> None:
    path = tmp_path / "o.db"
    ob = Outbox(path)
    batch = alerts("cbcbc")
    assert ob.add(batch) == batch
    assert ob.add(batch[:2]) == []  # an id is held once
    assert [p.id for p in ob.due(now_ns=1, limit=10)] == [a.id for a in batch]
    assert ob.ack([batch[1].id, "never-sent"]) == 1
    ob.close()
    ob = Outbox(path)
    assert ob.ids() == [batch[i].id for i in (0, 2, 3, 4)]
    st = ob.stats()
    assert (st.depth, st.breaks) == (4, 1)


def test_committed_alert_survives_sigkill_of_the_writer(tmp_path: Path) -> None:
    path = tmp_path / "o.db"
    code = (
        "import os, signal, sys\n"
        "sys.path.insert(0, sys.argv[2])\n"
        "from alerts_helpers.edge import make_alert\n"
        "from railfbg.alerts import Outbox\n"
        "ob = Outbox(sys.argv[1])\n"
        "ob.add([make_alert('f1', 'v1', 'k', i) for i in range(10)])\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    tests_dir = str(Path(__file__).parent)
    p = subprocess.run([sys.executable, "-c", code, str(path), tests_dir], timeout=30)
    assert p.returncode == -9
    assert len(Outbox(path).ids()) == 10


def test_full_outbox_evicts_cracks_first_and_breaks_last(tmp_path: Path) -> None:
    ob = Outbox(tmp_path / "o.db", capacity=4)
    first = alerts("cbcb")
    ob.add(first)
    # A break into a full outbox evicts the oldest crack.
    (b1,) = alerts("b", 10)
    assert ob.add([b1]) == [b1]
    assert first[0].id not in ob.ids()
    # Another crack evicts the remaining crack: cracks go before any break.
    (c1,) = alerts("c", 11)
    assert ob.add([c1]) == [c1]
    assert first[2].id not in ob.ids()
    (b2,) = alerts("b", 12)
    ob.add([b2])  # evicts c1, the last crack
    assert all(k == "break" for k in ob._db.execute("SELECT kind FROM outbox").fetchall()[0])
    # Only breaks held: a new crack is refused, a new break evicts the oldest break.
    (c2,) = alerts("c", 13)
    assert ob.add([c2]) == []
    (b3,) = alerts("b", 14)
    assert ob.add([b3]) == [b3]
    assert first[1].id not in ob.ids()
    assert ob.ids() == [first[3].id, b1.id, b2.id, b3.id]
    st = ob.stats()
    assert (st.depth, st.breaks, st.capacity) == (4, 4, 4)
    assert (st.dropped_crack, st.dropped_break, st.refused_crack) == (3, 1, 1)


def test_counts_of_dropped_alerts_survive_a_restart(tmp_path: Path) -> None:
    ob = Outbox(tmp_path / "o.db", capacity=1)
    ob.add(alerts("cc"))
    ob.close()
    assert Outbox(tmp_path / "o.db", capacity=1).stats().dropped_crack == 1


def test_unopenable_outbox_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "not-a-db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(OSError, match=r"outbox .*not-a-db: cannot open"):
        Outbox(bad)
