"""Nothing spoofed, nothing poisoned: bad input is refused and counted, good input still stored.

The collector runs as ``railfbg collect`` in its own process; the test process is a second zenoh
peer that plays the hostile or broken sender.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import zenoh

from alerts_helpers.edge import make_alert
from alerts_helpers.harness import (
    collector_stats,
    endpoint,
    free_port,
    session,
    start_collector,
    start_edge,
    stored_ids,
    wait_until,
)
from railfbg.alerts import LinkConfig, Publisher, PublisherConfig
from railfbg.alerts.schema import MAX_PAYLOAD_BYTES, ack_key
from railfbg.alerts.signing import sign


def query_stats(s: zenoh.Session, name: str = "wayside") -> dict[str, Any]:
    replies = list(s.get(f"railfbg/stats/collector/{name}", timeout=5))
    assert replies and replies[0].ok is not None, "collector stats queryable did not answer"
    return dict(json.loads(replies[0].ok.payload.to_bytes()))


def wait_matching(s: zenoh.Session, key: str) -> zenoh.Publisher:
    pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: bool(pub.matching_status.matching), 10, f"a subscriber on {key}")
    return pub


def good(i: int, vehicle: str = "v1") -> tuple[str, bytes]:
    a = make_alert("f1", vehicle, "good", i)
    return a.key, a.to_json()


def test_bad_payloads_and_keys_are_rejected_and_counted(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port)
    base = json.loads(make_alert("f1", "v1", "x", 1).to_json())

    def variant(**changes: Any) -> bytes:
        d = dict(base)
        for k, v in changes.items():
            if v is None:
                d.pop(k)
            else:
                d[k] = v
        return json.dumps(d).encode()

    key = "railfbg/alert/f1/v1/right"
    bad: list[tuple[str, str, bytes]] = [
        ("bad_json", key, b"{not json"),
        ("bad_json", key, b"\xff\xfe\x00garbage"),
        ("bad_type", key, b"[1, 2, 3]"),
        ("bad_schema", key, variant(schema="other")),
        ("missing_field", key, variant(id=None)),
        ("missing_field", key, variant(position=None)),
        ("bad_field", key, variant(score="high")),
        ("bad_field", key, variant(score=True)),
        ("bad_field", key, variant(kind="dent")),
        ("bad_field", key, variant(detected_ns=1.5)),
        ("bad_field", key, variant(position={"odometer_m": "12"})),
        ("bad_json", key, json.dumps({**base, "score": float("nan")}).encode()),  # NaN: not JSON
        ("oversized", key, variant(padding="x" * (MAX_PAYLOAD_BYTES + 1))),
        ("key_mismatch", "railfbg/alert/f1/v2/right", variant()),
        ("key_mismatch", "railfbg/alert/f1/v1/left", variant()),
        ("bad_key", "railfbg/alert/f1/v1", variant()),
        ("bad_key", "railfbg/alert/f1/v1/middle", variant()),
        ("bad_key", "railfbg/alert/f1/v1/right/extra", variant()),
    ]
    expected: dict[str, int] = {}
    for reason, _, _ in bad:
        expected[reason] = expected.get(reason, 0) + 1
    try:
        with session(endpoint(port)) as s:
            acks: list[str] = []
            s.declare_subscriber(
                "railfbg/ack/**", lambda smp: acks.extend(json.loads(smp.payload.to_bytes())["ids"])
            )
            pubs: dict[str, zenoh.Publisher] = {}
            for k in {k for _, k, _ in bad} | {good(0)[0], good(1)[0]}:
                pubs[k] = wait_matching(s, k)
            # Interleave: good alerts between the bad ones must not be disturbed.
            for i, (_, k, payload) in enumerate(bad):
                gk, gp = good(i)
                pubs[gk].put(gp)
                pubs[k].put(payload)
            wait_until(
                lambda: query_stats(s)["received"] >= 2 * len(bad), 15, "everything received"
            )
            stats = query_stats(s)
            wait_until(lambda: len(acks) >= len(bad), 10, "acks of the good alerts")
    finally:
        collector.stop()
    assert stats["rejected"] == expected
    assert stats["rejected_total"] == len(bad)
    assert stats["stored"] == len(bad)
    assert sorted(stored_ids(db)) == sorted(f"good-{i:06d}" for i in range(len(bad)))
    # Only good alerts are acknowledged: a rejected one must stay in its edge's outbox.
    assert sorted(acks) == sorted(f"good-{i:06d}" for i in range(len(bad)))
    # The rejections are on disk with their reason, for `railfbg alerts --rejected`.
    import sqlite3

    con = sqlite3.connect(db)
    on_disk = dict(con.execute("SELECT reason, COUNT(*) FROM rejected GROUP BY reason").fetchall())
    con.close()
    assert on_disk == expected
    assert collector_stats(collector)["rejected"] == expected


def test_signed_alerts_forgeries_refused(tmp_path: Path) -> None:
    secret_v1 = bytes(range(32))
    (tmp_path / "keys.json").write_text(json.dumps({"f1/v1": secret_v1.hex()}))
    (tmp_path / "v1.secret").write_text(secret_v1.hex())
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port, "--keys", str(tmp_path / "keys.json"))
    try:
        edge = start_edge(
            tmp_path / "outbox.db",
            [endpoint(port)],
            *("--secret-file", str(tmp_path / "v1.secret"), "--count", "50"),
            *("--drain-timeout", "20"),
        )
        assert edge.wait(40) == 0, edge.tail()
        assert "drained" in edge.out, edge.tail()
        assert edge.healths()[-1]["counters"]["rejected_acks"] == 0
        with session(endpoint(port)) as s:
            a = make_alert("f1", "v1", "forged", 0)
            pub = wait_matching(s, a.key)
            pub.put(a.to_json())  # unsigned
            pub.put(a.to_json(), attachment=sign(b"y" * 32, a.key, a.to_json()))  # wrong key
            # A genuine signature of v1's alert replayed on another side's key.
            b = make_alert("f1", "v1", "forged", 1)
            other_side = "left" if b.side == "right" else "right"
            other = wait_matching(s, f"railfbg/alert/f1/v1/{other_side}")
            other.put(b.to_json(), attachment=sign(secret_v1, b.key, b.to_json()))
            c = make_alert("f1", "v9", "forged", 2)  # a vehicle the wayside has no key for
            wait_matching(s, c.key).put(c.to_json(), attachment=sign(secret_v1, c.key, c.to_json()))
            wait_until(lambda: query_stats(s)["received"] >= 54, 10, "forgeries received")
            stats = query_stats(s)
    finally:
        collector.stop()
    assert stats["rejected"] == {"bad_signature": 3, "unknown_vehicle": 1}
    stored = set(stored_ids(db))
    assert len(stored) == 50 and not any(i.startswith("forged") for i in stored)


def test_forged_ack_does_not_empty_the_outbox(tmp_path: Path) -> None:
    """A fake wayside acking an alert must not make the car forget it."""
    secret = bytes(range(32))
    port = free_port()
    cfg = PublisherConfig(
        fleet="f1",
        vehicle="v1",
        outbox_path=tmp_path / "outbox.db",
        link=LinkConfig(listen=[endpoint(port)]),
        secret=secret,
    )
    with Publisher(cfg) as pub, session(endpoint(port)) as s:
        health: list[dict[str, Any]] = []
        s.declare_subscriber(
            "railfbg/health/f1/v1", lambda smp: health.append(json.loads(smp.payload.to_bytes()))
        )
        alert = make_alert("f1", "v1", "a", 0)
        assert pub.publish(alert)
        key = ack_key("f1", "v1")
        payload = json.dumps({"ids": [alert.id]}).encode()
        ack = s.declare_publisher(key)
        wait_until(lambda: bool(ack.matching_status.matching), 10, "the edge's ack subscriber")
        ack.put(payload)
        ack.put(payload, attachment=sign(b"z" * 32, key, payload))
        wait_until(lambda: pub.counters.rejected_acks == 2, 5, "two forged acks rejected")
        assert pub.outbox.ids() == [alert.id]
        ack.put(payload, attachment=sign(secret, key, payload))
        wait_until(lambda: len(pub.outbox) == 0, 5, "the genuine ack to empty the outbox")
        assert pub.counters.acked == 1
        # The heartbeat on railfbg/health says so too.
        wait_until(lambda: bool(health) and health[-1]["counters"]["acked"] == 1, 5, "a heartbeat")
        h = health[-1]
        assert h["counters"]["rejected_acks"] == 2 and h["outbox"]["depth"] == 0
        assert (h["schema"], h["fleet"], h["vehicle"]) == ("railfbg.health", "f1", "v1")
        assert h["link"] == "down"  # nobody subscribes to its alerts: no wayside


def test_wrong_credentials_are_refused(tmp_path: Path) -> None:
    (tmp_path / "users.txt").write_text("edge-v1:s3cret\n")
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port, "--auth-dictionary", str(tmp_path / "users.txt"))
    try:
        # zenoh itself refuses the session.
        with (
            pytest.raises(zenoh.ZError),
            session(endpoint(port), mode="client", user="edge-v1", password="guess"),
        ):
            pass
        with session(endpoint(port), mode="client", user="edge-v1", password="s3cret") as s:
            assert s.info.peers_zid() or s.info.routers_zid()
        # An edge with a wrong password keeps its alerts; with the right one they arrive.
        outbox = tmp_path / "outbox.db"
        wrong = start_edge(
            outbox,
            [endpoint(port)],
            *("--mode", "client", "--user", "edge-v1", "--password", "guess"),
            *("--count", "20", "--linger", "1.5"),
        )
        assert wrong.wait(30) == 0, wrong.tail()
        h = wrong.healths()[-1]
        assert h["session"] is False and h["link"] == "down"
        assert h["counters"]["session_errors"] >= 1
        assert h["outbox"]["depth"] == 20
        assert stored_ids(db) == []
        right = start_edge(
            outbox,
            [endpoint(port)],
            *("--mode", "client", "--user", "edge-v1", "--password", "s3cret"),
            *("--drain-timeout", "20"),
        )
        assert right.wait(30) == 0, right.tail()
        assert "drained" in right.out, right.tail()
    finally:
        collector.stop()
    assert len(stored_ids(db)) == 20
