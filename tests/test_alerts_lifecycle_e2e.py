"""An early alert and its conclusion over real zenoh on loopback, in both arrival orders.

The collector is the real ``railfbg collect`` process; the edge is a real Publisher with its
outbox file in this process. History replies carry ``revised_by`` and sites follow the alerts
that stand, whichever of a pair reached the wayside first.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from alerts_helpers.harness import endpoint, free_port, session, start_collector, wait_until
from railfbg.alerts import Alert, LinkConfig, Publisher, PublisherConfig


def pair(vehicle: str, odo: float, conclusion: str) -> tuple[Alert, Alert]:
    common: dict[str, Any] = dict(
        fleet="f1",
        vehicle=vehicle,
        side="right",
        speed_mps=25.0,
        model_version="rbf-1",
        threshold_version="thr-1",
    )
    now = time.time_ns()
    early = Alert.new(
        **common,
        kind="break",
        score=0.8,
        odometer_m=odo,
        detected_ns=now,
        stage="early",
        alert_id=f"{vehicle}-early",
    )
    final = Alert.new(
        **common,
        kind="break",
        score=0.95 if conclusion == "final" else 0.2,
        odometer_m=odo + 0.3,
        detected_ns=now + 200_000_000,
        stage=conclusion,
        revises=early.id,
        alert_id=f"{vehicle}-{conclusion}",
    )
    return early, final


def get(connect: str, selector: str) -> list[dict[str, Any]]:
    with session(connect) as s:
        replies = list(s.get(selector, timeout=5))
    errs = [r.err.payload.to_string() for r in replies if r.err is not None]
    assert not errs, errs
    return [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def test_early_and_final_over_zenoh_in_either_order(tmp_path: Path) -> None:
    port = free_port()
    collector = start_collector(tmp_path / "wayside.db", port)
    e1, f1 = pair("v1", 1000.0, "final")  # sent in order
    e2, f2 = pair("v2", 1000.2, "final")  # the conclusion overtakes the early alert
    e3, w3 = pair("v3", 5000.0, "withdrawn")  # withdrawn, also arriving first
    e4, _ = pair("v4", 9000.0, "final")  # conclusion still in flight
    pubs = []
    try:
        for vehicle, alerts in (
            ("v1", [e1, f1]),
            ("v2", [f2, e2]),
            ("v3", [w3, e3]),
            ("v4", [e4]),
        ):
            pub = Publisher(
                PublisherConfig(
                    fleet="f1",
                    vehicle=vehicle,
                    outbox_path=tmp_path / f"outbox-{vehicle}.db",
                    link=LinkConfig(connect=[endpoint(port)]),
                    resend_interval_s=0.5,
                )
            )
            pubs.append(pub)
            wait_until(pub.link_up, 10, f"{vehicle} to see the collector")
            for a in alerts:  # each its own publish: they travel separately
                pub.publish(a)
                assert pub.flush(10), f"{vehicle}: {a.id} not acked"
        rows = {d["id"]: d for d in get(endpoint(port), "railfbg/history/**")}
        assert set(rows) == {a.id for a in (e1, f1, e2, f2, e3, w3, e4)}
        for early, concl in ((e1, f1), (e2, f2), (e3, w3)):
            assert (rows[early.id]["stage"], rows[early.id]["revised_by"]) == ("early", concl.id)
            assert rows[concl.id]["revises"] == early.id and rows[concl.id]["revised_by"] is None
            assert rows[concl.id]["stage"] == concl.stage
        assert rows[e4.id]["revised_by"] is None
        assert {d["id"] for d in get(endpoint(port), "railfbg/history/**?current=true")} == {
            f1.id,
            f2.id,
            e4.id,
        }
        assert {d["id"] for d in get(endpoint(port), "railfbg/history/f1/v2/**?stage=early")} == {
            e2.id
        }
        with session(endpoint(port)) as s:
            bad = [r.err.payload.to_string() for r in s.get("railfbg/history/**?stage=x") if r.err]
        assert bad and "stage" in bad[0]
        # Sites: v1's and v2's finals are one confirmed site; v3 withdrew; v4's early counts.
        sites = sorted(get(endpoint(port), "railfbg/sites/**"), key=lambda s: s["odometer_m"])
        assert [(s["alert_ids"], s["confirmed"]) for s in sites] == [
            ([f1.id, f2.id], True),
            ([e4.id], False),
        ]
        # kind=crack matches none of these, and must not resurrect a concluded early alert.
        assert get(endpoint(port), "railfbg/sites/**?kind=crack") == []
    finally:
        for pub in pubs:
            pub.close()
        collector.stop()
