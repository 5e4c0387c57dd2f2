"""Poison against a live, signed ``railfbg collect``: after each one a good alert is still stored
and acked, every poison is rejected with a reason, and SIGTERM stops it with poison queued.

The poisons are signed with the vehicle's real key: a genuine car with a bug must not be able to
stop the wayside either. The edge's own check (``validate_for_outbox``, the collector's parser)
refuses each dict-level poison before it could enter an outbox.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import time
import zlib
from collections.abc import Iterator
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
    stored_ids,
    wait_until,
)
from railfbg.alerts import Outbox
from railfbg.alerts.schema import AlertError, parse_alert
from railfbg.alerts.signing import sign

SECRET = bytes(range(32))
KEY = "railfbg/alert/f1/v1/left"

BASE: dict[str, Any] = json.loads(make_alert("f1", "v1", "base", 0).to_json())
# Values of every JSON type, plus numbers no field may hold.
WRONG = [None, "x", 1, 1.5, True, [], {}, 2**64, -(2**64), 1e308]


def mutated(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    d = json.loads(json.dumps(BASE))
    target = d
    for p in path[:-1]:
        target = target[p]
    if value is None:
        target.pop(path[-1])
    else:
        target[path[-1]] = value
    return d


def fields() -> Iterator[tuple[str, ...]]:
    for k, v in BASE.items():
        if isinstance(v, dict):
            for k2 in v:
                yield (k, k2)
        yield (k,)


def wrong_types() -> list[tuple[str, bytes]]:
    out = []
    for path in fields():
        for v in WRONG:
            d = mutated(path, v)
            try:
                parse_alert(json.dumps(d).encode())
            except AlertError:
                out.append((f"{'.'.join(path)}={v!r:.20}", json.dumps(d).encode()))
    return out


def raw_poisons() -> list[tuple[str, bytes]]:
    good = json.dumps(BASE, separators=(",", ":")).encode()
    huge_int = b'{"schema":"railfbg.alert","version":1,"detected_ns":' + b"9" * 5000 + b"}"
    bomb = base64.b64encode(zlib.compress(b"\0" * (1 << 22))).decode()
    return [
        ("deep [", b"[" * 60_000),
        ("deep {", b'{"a":' * 12_000),
        ("deep extra", json.dumps({**BASE, "x": json.loads("[" * 20 + "]" * 20)}).encode()),
        ("5000-digit int", huge_int),
        ("detected_ns 2**64", json.dumps({**BASE, "detected_ns": 2**64}).encode()),
        ("detected_ns 2**63", json.dumps({**BASE, "detected_ns": 2**63}).encode()),
        ("score 1e999", good.replace(b'"score":0.5', b'"score":1e999')),
        ("long float", good.replace(b'"score":0.5', b'"score":0.' + b"5" * 30_000 + b"e999")),
        ("huge id", json.dumps({**BASE, "id": "i" * 60_000}).encode()),
        ("huge model", json.dumps({**BASE, "model_version": "m" * 50_000}).encode()),
        ("lone surrogate", good.replace(b'"rbf-1"', b'"\\ud800"')),
        ("control char id", json.dumps({**BASE, "id": "a\nb"}).encode()),
        ("invalid utf-8", good.replace(b"rbf-1", b"rbf-\xff\xfe")),
        ("utf-16", json.dumps(BASE).encode("utf-16")),
        ("nul bytes", b"\0" * 1000),
        ("empty", b""),
        ("NaN", good.replace(b'"score":0.5', b'"score":NaN')),
        ("2000 samples", json.dumps(mutated(("excerpt", "samples"), [0.0] * 2000)).encode()),
        ("sample 1e300", json.dumps(mutated(("excerpt", "samples"), [1e300])).encode()),
        ("f32z bomb", json.dumps(mutated(("excerpt", "f32z"), bomb)).encode()),
        ("f32z junk", json.dumps(mutated(("excerpt", "f32z"), "!!notbase64")).encode()),
        ("f32z odd", json.dumps(mutated(("excerpt", "f32z"), "AAAA")).encode()),
        ("many extras", json.dumps({**BASE, **{f"x{i}": i for i in range(100)}}).encode()),
        *[(f"truncated at {n}", good[:n]) for n in (1, 10, len(good) // 2, len(good) - 1)],
    ]


POISONS = raw_poisons() + wrong_types()


@pytest.fixture
def collector(tmp_path: Path) -> Iterator[tuple[Any, Path, int]]:
    (tmp_path / "keys.json").write_text(json.dumps({"f1/v1": SECRET.hex()}))
    port = free_port()
    db = tmp_path / "wayside.db"
    proc = start_collector(db, port, "--keys", str(tmp_path / "keys.json"))
    try:
        yield proc, db, port
    finally:
        if proc.p.poll() is None:
            proc.kill()


def test_after_each_poison_a_good_alert_is_stored_and_acked(
    collector: tuple[Any, Path, int],
) -> None:
    proc, db, port = collector
    acked: list[str] = []
    refused: list[dict[str, str]] = []

    def on_ack(s: zenoh.Sample) -> None:
        msg = json.loads(s.payload.to_bytes())
        acked.extend(msg["ids"])
        refused.extend(msg.get("rejected", []))

    with session(endpoint(port)) as s:
        s.declare_subscriber("railfbg/ack/f1/v1", on_ack)
        pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: bool(pub.matching_status.matching), 10, "the collector")
        for i, (name, payload) in enumerate(POISONS):
            pub.put(payload, attachment=sign(SECRET, KEY, payload))
            good = dataclasses.replace(make_alert("f1", "v1", "good", 2 * i), side="left")
            gp = good.to_json()
            pub.put(gp, attachment=sign(SECRET, KEY, gp))
            wait_until(lambda g=good.id: g in acked, 10, f"good alert acked after {name}")
    proc.stop(timeout_s=10)
    stats = collector_stats(proc)
    n = len(POISONS)
    assert stats["stored"] == n and sum(stats["rejected"].values()) == n, stats
    assert stats["worker_errors"] == 0 and stats["store_errors"] == 0
    assert sorted(stored_ids(db)) == sorted(f"good-{2 * i:06d}" for i in range(n))
    assert set(stats["rejected"]) <= {"bad_json", "bad_field", "missing_field", "bad_type",
                                      "bad_schema", "key_mismatch", "oversized"}  # fmt: skip
    # The refusals the collector could tie to an id were told to the car, so that it stops
    # resending them (its dead letters); none of them was acked.
    assert refused and all(r["reason"] in stats["rejected"] for r in refused)
    assert not set(acked) & {r["id"] for r in refused if r["id"] != "base-000000"} - set(
        stored_ids(db)
    )


@pytest.mark.parametrize(("name", "payload"), raw_poisons()[:8])
def test_sigterm_stops_the_collector_with_poison_queued(
    collector: tuple[Any, Path, int], name: str, payload: bytes
) -> None:
    proc, _db, port = collector
    with session(endpoint(port)) as s:
        pub = s.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: bool(pub.matching_status.matching), 10, "the collector")
        att = sign(SECRET, KEY, payload)
        for _ in range(300):
            pub.put(payload, attachment=att)
        t0 = time.monotonic()
        rc = proc.stop(timeout_s=5)  # the bound: within 5 s in every state
    assert rc == 0, proc.tail()
    assert time.monotonic() - t0 < 5
    stats = collector_stats(proc)
    assert stats["worker_errors"] == 0 and stats["stored"] == 0


EDGE_BAD = [
    {"detected_ns": 2**63},
    {"detected_ns": 2**64},
    {"detected_ns": 1},
    {"score": float("nan")},
    {"score": 10**400},
    {"id": "i" * 200},
    {"id": "<img src=x onerror=alert(1)>"},
    {"model_version": "a\nb"},
    {"model_version": "\ud800"},
    {"speed_mps": 1e9},
    {"extra": {"x": json.loads("[" * 20 + "]" * 20)}},
    {"extra": {"y": float("inf")}},
]


@pytest.mark.parametrize("change", EDGE_BAD, ids=lambda c: f"{next(iter(c))}")
def test_the_edge_refuses_to_queue_what_the_wayside_would_refuse(
    tmp_path: Path, change: dict[str, Any]
) -> None:
    base = make_alert("f1", "v1", "edge", 1)
    bad = dataclasses.replace(base, **change)  # built directly: Alert.new's checks skipped
    ob = Outbox(tmp_path / "o.db")
    try:
        with pytest.raises(AlertError):
            ob.add([base, bad])
        assert len(ob) == 0  # all or nothing: the block is refused, nothing half-committed
        assert ob.add([base]) == [base]
    finally:
        ob.close()
    # Alert.new runs the same check.
    if "detected_ns" in change:
        with pytest.raises(AlertError, match="detected_ns"):
            dataclasses.replace(base, **change).__class__.new(
                fleet="f1", vehicle="v1", side="left", kind="crack", score=0.5,
                odometer_m=1.0, speed_mps=1.0, model_version="m", threshold_version="t",
                detected_ns=change["detected_ns"],
            )  # fmt: skip
