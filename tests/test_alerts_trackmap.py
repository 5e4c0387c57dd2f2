"""Track memory over zenoh: a car's site observations to the wayside's fleet map, the map served
back (signed), the staff's labels folded in, version notices, and the car's merge.

Real parts throughout: zenoh sessions on loopback, the collector and the publisher in this
process with their SQLite files, the edge over real captures (test_edge_trackmap's bursts).
"""

from __future__ import annotations

import dataclasses
import io
import itertools
import json
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from alerts_helpers.harness import free_port, wait_until
from railfbg.alerts.bounds import MAX_PAYLOAD_BYTES
from railfbg.alerts.collector import Collector, CollectorConfig
from railfbg.alerts.fleetmap import FleetMaps, map_from_dict
from railfbg.alerts.link import LinkConfig
from railfbg.alerts.observations import (
    MAX_OBSERVATIONS,
    batches_of_run,
    parse_site_batch,
    sites_key,
)
from railfbg.alerts.outbox import Outbox, Row
from railfbg.alerts.publisher import Publisher, PublisherConfig
from railfbg.alerts.schema import AlertError
from railfbg.alerts.signing import sign
from railfbg.detect.trackmap import Observation, Site, TrackMap
from railfbg.edge.config import AlertsSection, EdgeConfig, InterrogatorSection, TrackMapSection
from railfbg.edge.mapsync import FleetMap, FleetMapClient, merge
from railfbg.edge.runtime import JsonLog, RunReport, Runtime
from test_edge_trackmap import BREAK, DET, JOINT_SMALL, burst_capture

SECRET = bytes(range(32))
OTHER = bytes(range(1, 33))
LABELS = """
CREATE TABLE IF NOT EXISTS site_labels (
    n INTEGER PRIMARY KEY AUTOINCREMENT, site_id TEXT NOT NULL, fleet TEXT NOT NULL,
    odometer_m REAL NOT NULL, lat_deg REAL, lon_deg REAL, status TEXT NOT NULL,
    note TEXT NOT NULL, by TEXT NOT NULL, labelled_ns INTEGER NOT NULL, alert_ids TEXT NOT NULL
);
"""


def _obs(pos: float, kind: str = "none", rail: str = "left", peak: float = -0.5) -> Observation:
    return Observation(pos, np.array([peak, peak - 0.2, peak - 0.4, peak - 0.6]), kind, rail, 20.0)


def _label(db: Path, fleet: str, odometer_m: float, status: str) -> None:
    con = sqlite3.connect(db)
    con.executescript(LABELS)
    con.execute(
        "INSERT INTO site_labels(site_id, fleet, odometer_m, status, note, by, labelled_ns, "
        "alert_ids) VALUES('x', ?, ?, ?, '', 'test', ?, '[]')",
        (fleet, odometer_m, status, time.time_ns()),
    )
    con.commit()
    con.close()


def _collector(db: Path, port: int, keys: dict[str, bytes] | None = None) -> Collector:
    return Collector(
        CollectorConfig(
            db_path=db, link=LinkConfig(listen=[f"tcp/127.0.0.1:{port}"]), keys=keys,
            labels_interval_s=3600.0,  # folded on queries and fold_labels() here: no timing
        )
    )  # fmt: skip


def _publisher(outbox: Path, port: int, secret: bytes | None = SECRET) -> Publisher:
    return Publisher(
        PublisherConfig(
            fleet="f", vehicle="car-1", outbox_path=outbox,
            link=LinkConfig(connect=[f"tcp/127.0.0.1:{port}"]), secret=secret,
            resend_interval_s=0.2, resend_max_s=0.5,
        )
    )  # fmt: skip


# -- the payload ---------------------------------------------------------------------------------


def test_a_run_is_split_into_bounded_parts_that_round_trip() -> None:
    obs = [_obs(float(i), "crack" if i == 700 else "none") for i in range(1200)]
    alarms = [(700.0, "crack", "left")]
    parts = batches_of_run("f", "car-1", obs, (-5.0, 1205.0), alarms, 1_700_000_000 * 10**9)
    assert [len(p.observations) for p in parts] == [MAX_OBSERVATIONS] * 4 + [200]
    assert {p.run for p in parts} == {parts[0].run} and [p.part for p in parts] == list(range(5))
    # The spans tile the run's span at midpoints; the alarm goes with the part that holds it.
    spans = [p.span_m for p in parts]
    assert spans[0] == (-5.0, 249.5) and spans[-1] == (999.5, 1205.0)
    assert all(
        a is not None and b is not None and a[1] == b[0] for a, b in itertools.pairwise(spans)
    )
    assert [len(p.alarms) for p in parts] == [0, 0, 1, 0, 0]
    for p in parts:
        payload = p.to_json()
        assert len(payload) < MAX_PAYLOAD_BYTES
        back = parse_site_batch(payload)
        assert (back.id, back.span_m, back.alarms) == (p.id, p.span_m, p.alarms)
        assert [(o.position_m, o.kind, o.rail, o.speed) for o in back.observations] == [
            (o.position_m, o.kind, o.rail, o.speed) for o in p.observations
        ]
        assert np.allclose([o.peaks for o in back.observations], [o.peaks for o in p.observations])


HOSTILE: list[tuple[str, Any]] = [
    ("bad_json", b"{"),
    ("bad_json", b'{"schema": "railfbg.sites", "version": 1e999}'),
    ("bad_type", b"[1]"),
    ("bad_schema", {"schema": "railfbg.alert"}),
    ("missing_field", {"observations": None}),
    ("bad_field", {"observations": [[1.0, "left", "none", 20.0, []]]}),
    ("bad_field", {"observations": [[1.0, "middle", "none", 20.0, [0.1]]]}),
    ("bad_field", {"observations": [[1e12, "left", "none", 20.0, [0.1]]]}),
    ("bad_field", {"observations": [[1.0, "left", "none", -3.0, [0.1]]]}),
    ("bad_field", {"observations": [[1.0, "left", "none", 20.0, [0.1] * 17]]}),
    ("bad_field", {"observations": [[1.0, "left", "none", 20.0, [99.0]]]}),
    ("bad_field", {"observations": [[0, "", "none", None, [0]]] * 2001}),  # too many
    ("bad_field", {"alarms": [[1.0, "none", "left"]]}),
    ("bad_field", {"span_m": [1.0]}),
    ("bad_field", {"part": 3, "parts": 2}),
    ("bad_field", {"id": "has space"}),
]


def _hostile(change: Any) -> bytes:
    if isinstance(change, bytes):
        return change
    base = batches_of_run("f", "car-1", [_obs(1.0)], (0.0, 2.0), [], 10**18)[0].to_dict()
    base.update(change)
    return json.dumps({k: v for k, v in base.items() if v is not None}).encode()


@pytest.mark.parametrize(("reason", "change"), HOSTILE)
def test_hostile_observations_are_refused_with_a_reason(reason: str, change: Any) -> None:
    with pytest.raises(AlertError) as e:
        parse_site_batch(_hostile(change))
    assert e.value.reason == reason


# -- the outbox ----------------------------------------------------------------------------------


def test_observations_go_first_when_the_outbox_is_full(tmp_path: Path) -> None:
    from alerts_helpers.edge import make_alert

    box = Outbox(tmp_path / "o.sqlite", capacity=3)
    rows = [Row(f"sites-{i}", "sites", sites_key("f1", "v1"), b"{}") for i in range(2)]
    assert len(box.add_rows(rows)) == 2
    box.add([make_alert("f1", "v1", "a", 1)])  # a crack: room is made from the observations
    box.add([make_alert("f1", "v1", "a", 3), make_alert("f1", "v1", "a", 5)])
    assert box.ids() == ["a-000001", "a-000003", "a-000005"]
    assert box.add_rows([Row("sites-9", "sites", sites_key("f1", "v1"), b"{}")]) == []
    st = box.stats()
    assert (st.sites, st.dropped_sites, st.dropped_crack) == (0, 3, 0)
    box.close()
    again = Outbox(tmp_path / "o.sqlite", capacity=3)  # the counts are read back from disk
    assert again.stats().sites == 0 and len(again) == 3
    again.close()


# -- car to wayside ------------------------------------------------------------------------------


def test_observations_reach_the_fleet_map_across_a_restart_of_the_car(tmp_path: Path) -> None:
    port = free_port()
    outbox, db = tmp_path / "outbox.sqlite", tmp_path / "wayside.sqlite"
    obs = [_obs(10.0), _obs(50.0, "break"), _obs(10.2, rail="right")]
    parts = batches_of_run("f", "car-1", obs, (0.0, 80.0), [(50.0, "break", "left")], 10**18)
    # The wayside is not up: the parts are committed, sent into the void, and the car stops.
    pub = _publisher(outbox, port)
    assert pub.publish_sites(parts) == 1
    pub.close()
    assert Outbox(outbox).stats().sites == 1
    collector = _collector(db, port, keys={"f/car-1": SECRET})
    try:
        pub = _publisher(outbox, port)  # the next start resends what the outbox holds
        try:
            assert pub.flush(20.0), "the observations were not acknowledged"
        finally:
            pub.close()
        assert collector.stats.sites_stored == 1
        collector.fold_now()  # else the folder's thread does it soon
        assert collector.stats.sites_folded == 1
        tm = collector.fleet_maps.get("f")
        assert tm is not None and tm.runs == 1
        got = [(round(s.chainage_m, 1), s.rail, s.source, s.kind) for s in tm.sites]
        assert got == [(10.0, "left", "learned", "feature"), (10.2, "right", "learned", "feature"),
                       (50.0, "left", "defect", "break")]  # fmt: skip
        # The same part again (its ack was lost): acked, not folded twice.
        with zenoh.open(LinkConfig(connect=[f"tcp/127.0.0.1:{port}"]).to_zenoh()) as s:
            acks: list[list[str]] = []
            s.declare_subscriber(
                "railfbg/ack/f/car-1",
                lambda m: acks.append(json.loads(m.payload.to_bytes())["ids"]),
            )
            p = s.declare_publisher(parts[0].key)
            wait_until(lambda: bool(p.matching_status.matching), 10, "the collector")
            payload = parts[0].to_json()
            p.put(payload, attachment=sign(SECRET, parts[0].key, payload))
            wait_until(lambda: [parts[0].id] in acks, 10, "the ack of the duplicate")
        assert collector.stats.sites_duplicates == 1
        collector.fold_now()
        assert collector.stats.sites_folded == 1
        row = collector.fleet_maps.row("f")
        assert row is not None and row[0] == 1 and map_from_dict(json.loads(row[2])).runs == 1
    finally:
        collector.close()


def test_hostile_observation_payloads_are_refused_counted_and_do_not_stop_it(
    tmp_path: Path,
) -> None:
    port = free_port()
    db = tmp_path / "wayside.sqlite"
    collector = _collector(db, port, keys={"f/car-1": SECRET, "f/car-2": OTHER})
    key = sites_key("f", "car-1")
    good = batches_of_run("f", "car-1", [_obs(5.0)], (0.0, 9.0), [], 10**18)[0]
    good_payload = good.to_json()
    sent = (
        [
            ("bad_signature", key, good_payload, None),  # unsigned
            ("bad_signature", key, good_payload, sign(OTHER, key, good_payload)),
            ("unknown_vehicle", sites_key("f", "car-9"), good_payload, None),
            ("key_mismatch", sites_key("f", "car-2"), good_payload, None),  # car-2 signs car-1's
            ("oversized", key, b"x" * (MAX_PAYLOAD_BYTES + 1), None),
        ]
        + [(reason, key, _hostile(change), None) for reason, change in HOSTILE[:6]]
    )
    try:
        with zenoh.open(LinkConfig(connect=[f"tcp/127.0.0.1:{port}"]).to_zenoh()) as s:
            # BLOCK, as the car's publisher: the default (DROP) may drop the puts queued behind
            # the oversized one, and the test would wait for what never went out.
            block = zenoh.CongestionControl.BLOCK
            for reason, k, payload, att in sent:
                if att is None and reason not in ("bad_signature", "unknown_vehicle"):
                    att = sign(SECRET if "car-1" in k else OTHER, k, payload)
                p = s.declare_publisher(k, congestion_control=block)
                wait_until(lambda p=p: bool(p.matching_status.matching), 10, "the collector")
                p.put(payload, attachment=att)
            p = s.declare_publisher(key, congestion_control=block)
            wait_until(lambda p=p: bool(p.matching_status.matching), 10, "the collector")
            p.put(good_payload, attachment=sign(SECRET, key, good_payload))
            wait_until(lambda: collector.stats.sites_stored == 1, 15, "the good part stored")
            wait_until(
                lambda: collector.stats.rejected_total == len(sent), 15, "every rejection counted"
            )
    finally:
        collector.close()
    want: dict[str, int] = {}
    for reason, *_ in sent:
        want[reason] = want.get(reason, 0) + 1
    assert collector.stats.rejected == want
    assert FleetMaps(db).batches("f") == 1


# -- wayside to car ------------------------------------------------------------------------------


def test_the_car_fetches_a_signed_map_and_refuses_another_cars(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.sqlite"
    collector = _collector(db, port, keys={"f/car-1": SECRET, "f/car-2": OTHER})
    fm = collector.fleet_maps
    part = batches_of_run("f", "car-2", [_obs(30.0)], (0.0, 60.0), [], 10**18)[0]
    fm.add([part], [part.to_json()])
    collector.fold_now()
    pub = _publisher(tmp_path / "o.sqlite", port)
    try:
        client = FleetMapClient(pub, "f", "car-1", SECRET)
        got = client.fetch()
        assert got is not None and got.version == 1
        assert [round(s.chainage_m) for s in got.map.sites] == [30]
        assert client.fetch() is None  # nothing newer
        # Signed for car-1: a car holding another secret refuses it.
        wrong = FleetMapClient(pub, "f", "car-1", OTHER)
        assert wrong.fetch() is None and wrong.refused == 1
        # A fleet without a map: no reply, a warning's reason, no exception.
        none = FleetMapClient(pub, "g", "car-1", SECRET)
        assert none.fetch() is None and none.last_error is not None
    finally:
        pub.close()
        collector.close()


def test_a_label_reaches_the_car_by_a_version_notice(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.sqlite"
    collector = _collector(db, port, keys={"f/car-1": SECRET})
    part = batches_of_run(
        "f", "car-1", [_obs(30.0, "break")], (0.0, 60.0), [(30.0, "break", "left")], 10**18
    )[0]
    collector.fleet_maps.add([part], [part.to_json()])
    collector.fold_now()
    pub = _publisher(tmp_path / "o.sqlite", port)
    client = FleetMapClient(pub, "f", "car-1", SECRET)
    try:
        client.start()
        first = client.fetch()
        assert first is not None and [s.source for s in first.map.sites] == ["defect"]
        client.fetched.clear()
        _label(db, "f", 30.5, "false_alarm")
        _label(db, "f", 99.0, "inspected")  # nothing to fold
        assert collector.fold_labels() == ["f"]  # the notice goes out
        assert client.fetched.wait(15), "no re-fetch after the version notice"
        latest = client.latest
        assert latest is not None and latest.version == 2 and client.notices >= 1
        (site,) = latest.map.sites
        assert site.marked_known and not site.is_defect
        assert collector.fold_labels() == []  # each label once
        _label(db, "f", 30.0, "repaired")
        assert collector.fold_labels() == []  # a marked benign site has nothing to clear
    finally:
        client.close()
        pub.close()
        collector.close()


def test_merge_keeps_the_cars_news_and_the_waysides_marks() -> None:
    local = TrackMap(
        [Site(10.0, "left", runs_seen=1, runs_passed=1), Site(50.0, "left", "break", "defect",
         last_time=2000.0), Site(80.0, "left", "crack", "defect", last_time=2000.0),
         Site(120.0, "left", "break", "defect", last_time=2000.0)], runs=3,
    )  # fmt: skip
    theirs = TrackMap(
        [Site(10.3, "left", runs_seen=5, runs_passed=6), Site(50.2, "left", "bolted_joint",
         "asset"), Site(80.0, "", marked_known=True), Site(120.0, "left", runs_seen=4)], runs=9,
    )  # fmt: skip
    fm = FleetMap("f", 4, 0, theirs, repaired=((120.0, 3000 * 10**9),))
    out = merge(local, fm)
    got = [(round(s.chainage_m, 1), s.source, s.kind) for s in out.sites]
    assert got == [
        (10.3, "learned", "feature"),  # the wayside's, with every car's sightings
        (50.0, "defect", "break"),  # the car's new break over the wayside's joint
        (80.0, "learned", "feature"),  # a person marked it known
        (120.0, "learned", "feature"),  # repaired after the car last saw it
    ]
    assert out.runs == 9 and len(local) == 4 and local.sites[1].source == "defect"
    # Seen again after the repair: the car keeps its defect site.
    fm2 = FleetMap("f", 4, 0, theirs, repaired=((120.0, 1000 * 10**9),))
    assert [s.source for s in merge(local, fm2).sites].count("defect") == 2


# -- the whole chain -----------------------------------------------------------------------------


def _edge(tmp: Path, cap: Path, port: int) -> EdgeConfig:
    secret = tmp / "car.key"
    secret.write_text(SECRET.hex())
    return EdgeConfig(
        fleet="f",
        vehicle="car-1",
        interrogator=InterrogatorSection(source=str(cap), calibration=tmp / "cal.json", pace="max"),
        alerts=AlertsSection(
            outbox=tmp / "outbox.sqlite",
            link=LinkConfig(connect=[f"tcp/127.0.0.1:{port}"]),
            secret_file=secret,
        ),
        fixed_speed_mps=10.0,
        track_map=TrackMapSection(tmp / "line.json", fetch=True),
    )


def _run(cfg: EdgeConfig, drain_s: float = 20.0) -> tuple[RunReport, list[dict[str, Any]]]:
    out = io.StringIO()
    rep = Runtime(cfg, log=JsonLog(out), detector=DET).run(drain_s=drain_s)
    return rep, [json.loads(line) for line in out.getvalue().splitlines()]


def test_a_false_alarm_label_makes_the_site_known_on_the_next_run(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.sqlite"
    cap = burst_capture(tmp_path / "r.rfbg", 1.0, [(2, 0.3, JOINT_SMALL), (2, 0.7, BREAK)])
    cfg = _edge(tmp_path, cap, port)
    # No wayside yet: a warning, and the run goes on with the car's own map.
    (tmp_path / "outbox.sqlite").unlink(missing_ok=True)
    rep, log = _run(cfg, drain_s=0.0)
    assert [e["event"] for e in log].count("trackmap_fetch_failed") == 1
    assert [d.alert.kind for d in rep.detections] == ["break"] and not rep.drained
    collector = _collector(db, port, keys={"f/car-1": SECRET})
    try:
        # Run 2 with the wayside up: the outbox delivers run 1's alert and observations and
        # this run's; the fleet map holds both runs, the break a defect site.
        rep, log = _run(cfg)
        assert rep.drained and rep.outbox_depth == 0
        assert [d.alert.kind for d in rep.detections] == ["break"]
        assert collector.stats.sites_stored == 2 and collector.stats.stored == 2
        collector.fold_now()
        tm = collector.fleet_maps.get("f")
        assert tm is not None and tm.runs == 2
        assert [round(s.chainage_m) for s in tm.defects()] == [7]
        # A person says the break at 7 m is a false alarm: the car's next run fetches that.
        _label(db, "f", 7.1, "false_alarm")
        assert collector.fold_now() == ["f"]  # the folder's thread would within a second
        rep, log = _run(cfg)
        merged = [e for e in log if e["event"] == "trackmap_merged"]
        assert merged and merged[0]["version"] >= 3
        assert rep.detections == [] and rep.track_map["known"] == 1
        local = TrackMap.load(tmp_path / "line.json")
        assert local.defects() == [] and local.near(7.17, "left") is not None
    finally:
        collector.close()


def test_folds_survive_a_restart_and_build_on_another_writers_version(tmp_path: Path) -> None:
    db = tmp_path / "wayside.sqlite"
    fm = FleetMaps(db)
    one, two = (
        batches_of_run("f", "car-1", [_obs(x)], (x - 5, x + 5), [], 10**18)[0] for x in (10.0, 90.0)
    )
    assert fm.add([one], [one.to_json()]) == [True]
    fm.close()  # stored and acked, not folded: the collector stopped
    fm = FleetMaps(db)
    assert fm.pending() == 1 and fm.fold_pending() == (1, ["f"]) and fm.pending() == 0
    assert fm.row("f") is not None and fm.row("f")[0] == 1  # type: ignore[index]
    # Another tool (railfbg trackmap import) writes the row by the contract: version + 1.
    assets = TrackMap([Site(50.0, "", "frog", "asset")])
    con = sqlite3.connect(db)
    con.execute(
        "UPDATE fleet_maps SET version = version + 1, updated_ns = ?, map_json = ? WHERE fleet='f'",
        (time.time_ns(), json.dumps(assets.to_dict())),
    )
    con.commit()
    con.close()
    fm.add([two], [two.to_json()])
    assert fm.fold_pending() == (1, ["f"])
    row = fm.row("f")
    assert row is not None and row[0] == 3
    got = [(round(s.chainage_m), s.source) for s in map_from_dict(json.loads(row[2])).sites]
    assert got == [(50, "asset"), (90, "learned")]  # built on the other writer's map
    fm.close()


def test_a_checkpointed_run_gives_the_wayside_the_cars_sites(tmp_path: Path) -> None:
    port = free_port()
    cap = burst_capture(
        tmp_path / "r.rfbg", 1.3, [(2, 0.3, JOINT_SMALL), (2, 0.7, BREAK), (5, 1.0, JOINT_SMALL)]
    )
    cfg = _edge(tmp_path, cap, port)
    assert cfg.track_map is not None
    cfg = dataclasses.replace(
        cfg, track_map=dataclasses.replace(cfg.track_map, fetch=False, checkpoint_s=0.3)
    )
    collector = _collector(tmp_path / "wayside.sqlite", port, keys={"f/car-1": SECRET})
    try:
        rep, _ = _run(cfg)
        assert rep.drained and rep.track_map["checkpoints"] == 4
        assert collector.stats.sites_stored == rep.track_map["site_parts_queued"] == 5
        collector.fold_now()
        theirs = collector.fleet_maps.get("f")
    finally:
        collector.close()
    ours = TrackMap.load(tmp_path / "line.json")
    assert theirs is not None and theirs.runs == 5 and ours.runs == 1

    def where(tm: TrackMap) -> list[tuple[float, str, str, str]]:
        return [(round(s.chainage_m, 2), s.rail, s.source, s.kind) for s in tm.sites]

    assert where(theirs) == where(ours) and ("defect", "break") in {
        (s.source, s.kind) for s in ours.sites
    }


@pytest.mark.parametrize(
    "reply",
    [
        b"[" * 100_000,
        b'{"schema": "railfbg.trackmap.reply", "fleet": "g", "map_version": 1, "updated_ns": 0}',
        b'{"schema": "railfbg.trackmap.reply", "fleet": "f", "map_version": "1", "updated_ns": 0}',
        json.dumps({"schema": "railfbg.trackmap.reply", "fleet": "f", "map_version": 1,
                    "updated_ns": 0, "map": {**TrackMap().to_dict(), "sites": [
                        {**Site(5.0).to_dict(), "suu": "x"}]}}).encode(),
        json.dumps({"schema": "railfbg.trackmap.reply", "fleet": "f", "map_version": 1,
                    "updated_ns": 0, "map": {**TrackMap().to_dict(), "sites": [
                        {**Site(5.0).to_dict(), "colour": 1}]}}).encode(),
        json.dumps({"schema": "railfbg.trackmap.reply", "fleet": "f", "map_version": 1,
                    "updated_ns": 0, "repaired": [["a", 1]], "map": TrackMap().to_dict()}).encode(),
    ],
    ids=["nested", "other fleet", "version text", "text in a sum", "unknown field", "repaired"],
)  # fmt: skip
def test_a_bad_reply_is_a_trackmap_error(reply: bytes) -> None:
    from railfbg.detect.trackmap import TrackMapError
    from railfbg.edge.mapsync import parse_reply

    with pytest.raises(TrackMapError):
        parse_reply(reply, "f")
