"""Identity per car, dead letters, back-off, key rotation: real Publishers and a real Collector
over zenoh on loopback, real SQLite files."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from alerts_helpers.edge import make_alert
from alerts_helpers.harness import endpoint, free_port, session, wait_until
from alerts_helpers.legacy import old_database
from railfbg.alerts import (
    Collector,
    CollectorConfig,
    LinkConfig,
    Outbox,
    Publisher,
    PublisherConfig,
)
from railfbg.alerts.keys import add, retire, rotate
from railfbg.alerts.signing import load_key_ring, load_secret, sign
from railfbg.alerts.store import STORE_VERSION, AlertStore, HistoryFilter

S1, S2 = bytes(range(32)), bytes(range(32, 64))


@pytest.fixture
def wayside(tmp_path: Path) -> Iterator[tuple[Collector, str]]:
    ep = endpoint(free_port())
    col = Collector(
        CollectorConfig(tmp_path / "w.db", LinkConfig(listen=[ep]), keys={"f1/v1": S1, "f1/v2": S2})
    )
    try:
        yield col, ep
    finally:
        col.close()


def publisher(tmp: Path, ep: str, vehicle: str, secret: bytes | None, **kw: Any) -> Publisher:
    return Publisher(
        PublisherConfig("f1", vehicle, tmp / f"{vehicle}-{id(kw)}.db",
                        link=LinkConfig(connect=[ep], retry_max_ms=300), secret=secret, **kw)
    )  # fmt: skip


def test_a_car_reusing_another_cars_id_gets_its_own_row_and_only_its_own_ack(
    tmp_path: Path, wayside: tuple[Collector, str]
) -> None:
    col, ep = wayside
    a1 = make_alert("f1", "v1", "shared", 1)
    a2 = dataclasses.replace(make_alert("f1", "v2", "shared", 1), position=a1.position.__class__(
        odometer_m=777.0))  # fmt: skip
    assert a1.id == a2.id
    p1 = publisher(tmp_path, ep, "v1", S1)
    p2 = publisher(tmp_path, ep, "v2", S2)
    try:
        p1.publish(a1)
        assert p1.flush(10)
        p2.publish(a2)
        assert p2.flush(10)  # acked because ITS alert is stored, not because v1's was
    finally:
        p1.close()
        p2.close()
    rows = {(a.vehicle, a.id): a for a in col.store.query(HistoryFilter())}
    assert set(rows) == {("v1", a1.id), ("v2", a1.id)}
    assert rows[("v2", a1.id)].position.odometer_m == 777.0
    assert col.stats.stored == 2 and col.stats.duplicates == 0


def test_an_id_keyed_store_is_migrated_to_per_vehicle_identity(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    old = [make_alert("f1", "v1", "m", i) for i in range(3)]
    old_database(db, old)
    store = AlertStore(db)
    try:
        con = sqlite3.connect(db)
        pk = [r[1] for r in sorted(con.execute("PRAGMA table_info(alerts)"), key=lambda r: r[5])
              if r[5]]  # fmt: skip
        version = con.execute("PRAGMA user_version").fetchone()[0]
        con.close()
        assert pk == ["fleet", "vehicle", "id"] and version == STORE_VERSION
        assert [a.id for a in store.query(HistoryFilter())] == [a.id for a in old]
        # The same id from another car is a new row now; from the same car, a duplicate.
        other = dataclasses.replace(old[0], vehicle="v2")
        assert store.insert([other, old[0]]) == [True, False]
    finally:
        store.close()
    # Opening again changes nothing.
    store = AlertStore(db)
    assert store.count() == 4
    store.close()


def test_refused_for_good_goes_to_dead_letters_not_resent(tmp_path: Path) -> None:
    ep = endpoint(free_port())
    col = Collector(CollectorConfig(tmp_path / "w.db", LinkConfig(listen=[ep]), keys={"f1/v1": S1}))
    unknown = publisher(tmp_path, ep, "v3", bytes(32), resend_interval_s=0.2)
    known = publisher(tmp_path, ep, "v1", S1, resend_interval_s=0.2)
    try:
        unknown.publish(make_alert("f1", "v3", "u", 1))
        # An older edge's alert the collector now refuses (put in the outbox directly, as a
        # version without today's bounds would have): a signed refusal.
        bad = make_alert("f1", "v1", "bad", 1)
        payload = json.loads(bad.to_json())
        payload["score"] = 7.0
        db = sqlite3.connect(known.outbox.path)
        db.execute(
            "INSERT INTO outbox(id, kind, key, payload, created_ns) VALUES(?,?,?,?,?)",
            (bad.id, bad.kind, bad.key, json.dumps(payload).encode(), time.time_ns()),
        )
        db.commit()
        db.close()
        known.outbox._depth += 1
        known._wake.set()
        wait_until(lambda: unknown.health()["outbox"]["dead_letters"] == 1, 10, "dead letter")
        wait_until(lambda: known.health()["outbox"]["dead_letters"] == 1, 10, "dead letter")
        sent = unknown.counters.published + unknown.counters.resent
        time.sleep(1.0)  # several resend intervals: nothing more goes out
        assert unknown.counters.published + unknown.counters.resent == sent
        assert len(unknown.outbox) == 0 and len(known.outbox) == 0
        assert known.counters.dead_lettered == 1
    finally:
        unknown.close()
        known.close()
        col.close()
    # Listed with the reason, and put back on request.
    out = tmp_path / "v1-dead.db"
    Path(known.outbox.path).rename(out)
    for suffix in ("-wal", "-shm"):
        Path(str(known.outbox.path) + suffix).unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "railfbg.cli", "alerts", "--dead-letters", "--outbox", str(out)]
    r = subprocess.run([*cmd, "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(x) for x in r.stdout.splitlines()]
    assert [(d["id"], d["reason"]) for d in rows] == [(bad.id, "bad_field")]
    r = subprocess.run([*cmd, "--requeue"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "1 dead letter" in r.stdout
    ob = Outbox(out)
    assert ob.ids() == [bad.id] and ob.stats().dead_letters == 0
    ob.close()


def test_an_unsigned_refusal_other_than_unknown_vehicle_is_not_believed(tmp_path: Path) -> None:
    # A rogue peer tells a signing car its alert is refused for good: it must keep it.
    port = free_port()
    pub = Publisher(
        PublisherConfig("f1", "v1", tmp_path / "o.db", link=LinkConfig(listen=[endpoint(port)]),
                        secret=S1, resend_interval_s=30)
    )  # fmt: skip
    try:
        a = make_alert("f1", "v1", "keep", 1)
        pub.publish(a)
        with session(endpoint(port)) as s:
            msg = json.dumps(
                {
                    "schema": "railfbg.ack",
                    "version": 2,
                    "collector": "rogue",
                    "ids": [],
                    "rejected": [{"id": a.id, "reason": "bad_field"}],
                }
            )
            wait_until(lambda: bool(s.declare_publisher("railfbg/ack/f1/v1").matching_status
                                    .matching), 10, "the car")  # fmt: skip
            s.put("railfbg/ack/f1/v1", msg)
            wait_until(lambda: pub.counters.rejected_acks >= 1, 10, "the forged refusal seen")
        assert pub.outbox.ids() == [a.id] and pub.outbox.stats().dead_letters == 0
    finally:
        pub.close()


def test_backoff_doubles_to_the_cap_with_jitter_in_the_upper_half(tmp_path: Path) -> None:
    pub = Publisher(
        PublisherConfig("f1", "v1", tmp_path / "o.db", resend_interval_s=2.0, resend_max_s=60.0)
    )
    try:
        for attempts, b in [(1, 2.0), (2, 4.0), (3, 8.0), (5, 32.0), (6, 60.0), (40, 60.0)]:
            waits = [pub._backoff_ns(attempts) / 1e9 for _ in range(300)]
            assert b / 2 <= min(waits) and max(waits) <= b
            assert max(waits) - min(waits) > b / 4  # jittered, not in step
        # A send records the back-off in the outbox: the row is not due before it.
        t0 = time.time_ns()
        pub.publish(make_alert("f1", "v1", "b", 1))
        (due,) = pub.outbox._db.execute("SELECT due_ns FROM outbox").fetchone()
        assert t0 + 1.0e9 <= due <= time.time_ns() + 2.0e9
        assert pub.outbox.due(t0 + 10**9 // 2, 10) == []
    finally:
        pub.close()


def test_keys_rotation_keeps_the_old_car_delivering_until_retired(tmp_path: Path) -> None:
    keys, old_file, new_file = tmp_path / "keys.json", tmp_path / "old.key", tmp_path / "new.key"
    add(keys, "f1", "v1", old_file)
    old_secret = load_secret(old_file)
    with pytest.raises(ValueError, match="has a key already"):
        add(keys, "f1", "v1", tmp_path / "x.key")
    rotate(keys, "f1", "v1", new_file)
    new_secret = load_secret(new_file)
    assert load_key_ring(keys)["f1/v1"] == [new_secret, old_secret]
    assert oct(keys.stat().st_mode & 0o777) == "0o600"
    ep = endpoint(free_port())
    col = Collector(
        CollectorConfig(tmp_path / "w.db", LinkConfig(listen=[ep]), keys={"f1/v1": new_secret},
                        old_keys={"f1/v1": [old_secret]})
    )  # fmt: skip
    try:
        for secret, prefix in ((old_secret, "old"), (new_secret, "new")):
            pub = publisher(tmp_path, ep, "v1", secret)
            try:
                pub.publish(make_alert("f1", "v1", prefix, 1))
                assert pub.flush(10), f"the car with the {prefix} secret got no verified ack"
            finally:
                pub.close()
        assert col.stats.stored == 2 and col.stats.rejected == {}
    finally:
        col.close()
    assert retire(keys, "f1", "v1") == 1
    assert load_key_ring(keys)["f1/v1"] == [new_secret]
    # The collector signs with the secret that verified; a forged one does not verify at all.
    assert sign(old_secret, "k", b"p") != sign(new_secret, "k", b"p")


def test_keys_command_lists_fingerprints_never_secrets_and_refuses_overwrites(
    tmp_path: Path,
) -> None:
    def keys(*args: str | Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "railfbg.cli", "keys", *map(str, args)],
                              capture_output=True, text=True, timeout=60)  # fmt: skip

    kf, car = tmp_path / "keys.json", tmp_path / "car.key"
    r = keys("add", "--keys", kf, "--fleet", "f1", "--vehicle", "v1", "--secret-out", car)
    assert r.returncode == 0, r.stderr
    secret = car.read_text().strip()
    r = keys("add", "--keys", kf, "--fleet", "f1", "--vehicle", "v1", "--secret-out", car)
    assert r.returncode == 1 and "has a key already" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = keys("add", "--keys", kf, "--fleet", "f1", "--vehicle", "bad/name", "--secret-out", car)
    assert r.returncode == 1 and "vehicle" in r.stderr
    r = keys("rotate", "--keys", kf, "--fleet", "f1", "--vehicle", "v1", "--secret-out", car)
    assert r.returncode == 0 and car.read_text().strip() != secret
    r = keys("list", "--keys", kf)
    assert r.returncode == 0 and "f1/v1" in r.stdout and "rotating" in r.stdout
    assert secret not in r.stdout and car.read_text().strip() not in r.stdout
    assert keys("token", "--out", tmp_path / "t").returncode == 0
    assert oct((tmp_path / "t").stat().st_mode & 0o777) == "0o600"
    assert keys("token", "--out", tmp_path / "t").returncode == 1
    (tmp_path / "broken.json").write_text('{"f1/v1": "zz"}')
    r = keys("list", "--keys", tmp_path / "broken.json")
    assert r.returncode == 1 and "not hex" in r.stderr
