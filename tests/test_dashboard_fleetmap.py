"""Track memory at the wayside, the people's side: marks that feed the fleet map, and the Sites
page's known features apart from defects, over real HTTP on loopback and a real SQLite file.

The fleet map rows are written as the collector writes them (``fleet_maps``, one row per fleet,
``json.dumps(TrackMap.to_dict())``, version +1 at every change) or by ``railfbg trackmap import
--db``; the server runs in this process on port 0, as in test_dashboard_api.
"""

from __future__ import annotations

import csv
import io
import json
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from railfbg.alerts import AlertStore
from railfbg.cli import main
from railfbg.dashboard import DashboardConfig, DashboardServer
from railfbg.dashboard.labels import STATUSES
from railfbg.dashboard.view import FleetView
from railfbg.detect.trackmap import Observation, TrackMap
from railfbg.detect.trackmap_commands import FLEET_MAPS_SCHEMA
from test_dashboard_api import Client, insert, make_alert


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "alerts.sqlite"
    AlertStore(path).close()
    return path


@pytest.fixture
def serve(db: Path) -> Iterator[Any]:
    servers: list[DashboardServer] = []

    def start() -> Client:
        srv = DashboardServer(DashboardConfig(db, port=0, poll_s=0.05, insecure=True)).start()
        servers.append(srv)
        return Client(srv)

    yield start
    for s in servers:
        s.close()


def write_map(db: Path, fleet: str, tm: TrackMap, updated_ns: int = 1) -> int:
    """Store ``tm`` as ``fleet``'s map the way the collector does: one transaction, version
    +1. Returns the new version."""
    con = sqlite3.connect(db, isolation_level=None)
    try:
        con.execute("BEGIN IMMEDIATE")
        con.execute(FLEET_MAPS_SCHEMA)
        row = con.execute("SELECT version FROM fleet_maps WHERE fleet = ?", (fleet,)).fetchone()
        version = 1 if row is None else int(row[0]) + 1
        con.execute(
            "INSERT INTO fleet_maps(fleet, version, updated_ns, map_json) VALUES (?, ?, ?, ?) "
            "ON CONFLICT(fleet) DO UPDATE SET version = excluded.version, "
            "updated_ns = excluded.updated_ns, map_json = excluded.map_json",
            (fleet, version, updated_ns, json.dumps(tm.to_dict())),
        )
        con.execute("COMMIT")
    finally:
        con.close()
    return version


def learned_map(tmp_path: Path) -> TrackMap:
    """An asset register (joint at 1000.4, frog at 2999.3) and two runs that saw the joint, the
    frog and a learned feature at 4000.2, with a break alarm at 3001.2 (beside the frog, beyond
    the map's 1.5 m tolerance of it) and a crack alarm at 6000 (no alert site is there)."""
    assets = tmp_path / "assets.csv"
    assets.write_text("chainage_m,kind,rail\n1000.4,bolted_joint,left\n2999.3,frog,\n")
    tm = TrackMap.from_assets(assets)
    peaks = np.array([-1.0, -0.8, -0.6, -0.5])
    for run in range(2):
        obs = [Observation(x, peaks, "none", "left", 20.0) for x in (1000.4, 2999.3, 4000.2)]
        alarms = [(3001.2, "break", ""), (6000.0, "crack", "")] if run == 1 else []
        tm.observe(obs, (0.0, 7000.0), alarms=alarms, now=1_797_000_000.0 + run)
    return tm


def alert_sites(db: Path) -> None:
    """One alert each at 1000.0 (on the joint), 2000.0 (plain track), 3000.0 (beside the frog,
    within reach of the break's defect site) and 4000.0 (on the learned feature)."""
    insert(
        db, [make_alert(i, odometer_m=x) for i, x in enumerate((1000.0, 2000.0, 3000.0, 4000.0))]
    )


def by_position(doc: dict[str, Any]) -> dict[float, dict[str, Any]]:
    return {round(s["odometer_m"]): s for s in doc["sites"]}


def test_every_status_round_trips_and_an_unknown_one_is_refused(db: Path, serve: Any) -> None:
    insert(db, [make_alert(i, odometer_m=1000.0 + 100 * i) for i in range(5)])
    assert STATUSES == (
        "inspected",
        "confirmed_defect",
        "false_alarm",
        "known_feature",
        "repaired",
    )
    c = serve()
    for i, status in enumerate(STATUSES):
        got, doc = c.mark(f"f1/car-0001/a{i:04d}", status)
        assert got == 201 and doc["status"] == status
        assert doc["odometer_m"] == 1000.0 + 100 * i  # where the collector folds it in
        site = c.get(f"/api/sites/f1%2Fcar-0001%2Fa{i:04d}")
        assert site["label"]["status"] == status
        assert [s["alert_ids"] for s in c.get(f"/api/sites?label={status}")["sites"]] == [
            [f"a{i:04d}"]
        ]
        assert [a["id"] for a in c.get(f"/api/alerts?label={status}")["alerts"]] == [f"a{i:04d}"]
    assert [lab["status"] for lab in c.get("/api/labels")["labels"]] == list(reversed(STATUSES))
    # The rows the collector folds into the map, as stored: status and odometer.
    con = sqlite3.connect(db)
    rows = con.execute("SELECT status, odometer_m FROM site_labels ORDER BY n").fetchall()
    con.close()
    assert rows == [(s, 1000.0 + 100 * i) for i, s in enumerate(STATUSES)]
    status, _, body = c.request("GET", "/api/labels/export?format=csv")
    exported = list(csv.DictReader(io.StringIO(body.decode())))
    assert status == 200 and [r["label"] for r in exported] == list(STATUSES)
    msg = c.error("POST", "/api/sites/f1%2Fcar-0001%2Fa0000/label", 400, {"status": "fixed"})
    assert msg == f"status must be one of {list(STATUSES)}, got 'fixed'"
    assert "'fixed'" in c.error("GET", "/api/sites?label=fixed", 400)
    api = c.get("/api/openapi.json")["components"]["schemas"]
    assert api["LabelRequest"]["properties"]["status"]["enum"] == list(STATUSES)


def test_sites_split_known_features_from_defects_on_a_fleet_map(
    db: Path, serve: Any, tmp_path: Path
) -> None:
    alert_sites(db)
    c = serve()
    # No map yet: no table, every alert site a defect, the page is told so.
    doc = c.get("/api/sites")
    assert doc["maps"] == [] and doc["map_defects"] == []
    assert {s["side"] for s in doc["sites"]} == {"defect"}
    assert c.get("/api/features") == {"maps": [], "total": 0, "matched": 0, "features": []}

    write_map(db, "f1", learned_map(tmp_path), updated_ns=1_797_000_002_000_000_000)
    doc = c.get("/api/sites")
    sites = by_position(doc)
    assert sites[1000]["side"] == "known" and sites[1000]["known_by"] == "map"
    assert sites[1000]["map_site"]["kind"] == "bolted_joint"
    assert sites[1000]["map_site"]["source"] == "asset"
    assert sites[4000]["side"] == "known" and sites[4000]["map_site"]["source"] == "learned"
    assert sites[2000]["side"] == "defect" and sites[2000]["map_site"] is None
    # 3000.0 is 0.7 m from the frog and 1.2 m from the break's defect site: the defect wins.
    assert sites[3000]["side"] == "defect"
    assert sites[3000]["map_site"]["kind"] == "break"
    assert sites[3000]["map_site"]["source"] == "defect"
    [fm] = doc["maps"]
    assert fm["fleet"] == "f1" and fm["version"] == 1 and fm["runs"] == 2
    assert fm["updated_ns"] == 1_797_000_002_000_000_000 and fm["error"] is None
    assert fm["by_source"] == {"asset": 2, "learned": 1, "marked": 0}
    assert fm["features"] == 3 and fm["defects"] == 2
    # The crack at 6000 has no alert site: a defect of the map only.
    assert [(m["chainage_m"], m["kind"]) for m in doc["map_defects"]] == [(6000.0, "crack")]
    assert [s["odometer_m"] for s in c.get("/api/sites?side=known")["sites"]] == [1000.0, 4000.0]
    assert [s["odometer_m"] for s in c.get("/api/sites?side=defect")["sites"]] == [
        2000.0,
        3000.0,
    ]
    assert "'middle'" in c.error("GET", "/api/sites?side=middle", 400)

    feats = c.get("/api/features")
    assert feats["total"] == feats["matched"] == 3
    got = [(f["chainage_m"], f["kind"], f["source"], f["rail"]) for f in feats["features"]]
    assert got[0] == (1000.4, "bolted_joint", "asset", "left")
    assert got[1] == (2999.3, "frog", "asset", "")
    assert got[2][1:] == ("feature", "learned", "left") and got[2][0] == pytest.approx(4000.2)
    joint = feats["features"][0]
    assert joint["runs_seen"] == joint["runs_passed"] == 2
    assert joint["confidence"] == 0.75  # (2 runs + 1 for the register) / (2 + 1 + 1)
    assert joint["last_seen_ns"] == 1_797_000_001_000_000_000
    assert joint["alert_sites"] == [sites[1000]["site_id"]]
    assert feats["features"][1]["alert_sites"] == []  # 3000 is a defect, not the frog's
    assert [f["kind"] for f in c.get("/api/features?source=learned")["features"]] == ["feature"]
    assert c.get("/api/features?kind=frog")["matched"] == 1
    near = c.get("/api/features?from_m=2000&to_m=5000&limit=1")
    assert near["matched"] == 2 and [f["kind"] for f in near["features"]] == ["frog"]
    assert c.get("/api/features?fleet=f2") == {"maps": [], "total": 3, "matched": 0, "features": []}
    for bad in ("source=defect", "limit=0", "limit=10001", "from_m=5&to_m=1", "colour=red"):
        c.error("GET", f"/api/features?{bad}", 400)
    paths = c.get("/api/openapi.json")["paths"]
    assert "/api/features" in paths
    assert c.get("/api/health")["maps"] == {"f1": 1}

    # A new version of the map (the joint gone from it) is read without a restart.
    tm = learned_map(tmp_path)
    tm.sites = [s for s in tm.sites if s.kind != "bolted_joint"]
    assert write_map(db, "f1", tm) == 2
    sites = by_position(c.get("/api/sites"))
    assert sites[1000]["side"] == "defect" and sites[4000]["side"] == "known"
    assert c.get("/api/health")["maps"] == {"f1": 2}
    assert c.get("/api/features")["total"] == 2


def test_marks_put_sites_on_either_side(db: Path, serve: Any, tmp_path: Path) -> None:
    alert_sites(db)
    insert(db, [make_alert(10, odometer_m=5000.0), make_alert(11, odometer_m=5500.0)])
    write_map(db, "f1", learned_map(tmp_path))
    c = serve()
    sid = {x: s["site_id"] for x, s in by_position(c.get("/api/sites")).items()}

    def side(x: int) -> tuple[str, str | None]:
        s = by_position(c.get("/api/sites"))[x]
        return s["side"], s["known_by"]

    assert c.mark(sid[2000], "false_alarm")[0] == 201  # plain track: now known, by the mark
    assert side(2000) == ("known", "mark")
    assert c.mark(sid[5000], "known_feature")[0] == 201
    assert side(5000) == ("known", "mark")
    assert c.mark(sid[1000], "confirmed_defect")[0] == 201  # on the joint, but a person says so
    assert side(1000) == ("defect", None)
    assert c.mark(sid[4000], "inspected")[0] == 201  # no verdict: the map still says known
    assert side(4000) == ("known", "map")
    assert c.mark(sid[5500], "repaired")[0] == 201
    assert side(5500) == ("defect", None)
    assert by_position(c.get("/api/sites"))[5500]["label"]["status"] == "repaired"
    # The latest mark counts: a false alarm mark taken back by a confirmed defect.
    assert c.mark(sid[2000], "confirmed_defect")[0] == 201
    assert side(2000) == ("defect", None)
    assert [s["odometer_m"] for s in c.get("/api/sites?side=known")["sites"]] == [4000.0, 5000.0]
    assert not any(s["reopened"] for s in c.get("/api/sites")["sites"])
    # A car alarms again at the site marked known feature, and at the repaired one: the marks
    # no longer settle them.
    later = time.time_ns() + 10**9
    insert(db, [make_alert(30, odometer_m=5000.2, detected_ns=later)])
    insert(db, [make_alert(31, odometer_m=5500.1, detected_ns=later)])
    sites = by_position(c.get("/api/sites"))
    assert (sites[5000]["side"], sites[5000]["reopened"]) == ("defect", True)
    assert (sites[5500]["side"], sites[5500]["reopened"]) == ("defect", True)
    assert sites[5000]["label"]["status"] == "known_feature"
    assert sites[4000]["reopened"] is False  # inspected: nothing to reopen


def test_a_row_that_is_no_map_is_reported_not_fatal(db: Path, serve: Any) -> None:
    alert_sites(db)
    con = sqlite3.connect(db)
    con.execute(FLEET_MAPS_SCHEMA)
    con.execute("INSERT INTO fleet_maps VALUES ('f1', 3, 5, '{\"format\": \"other\"}')")
    con.commit()
    con.close()
    c = serve()
    doc = c.get("/api/sites")
    [fm] = doc["maps"]
    assert fm["fleet"] == "f1" and "not a track map" in fm["error"] and "fleet 'f1'" in fm["error"]
    assert fm["version"] == 3
    assert {s["side"] for s in doc["sites"]} == {"defect"}
    assert c.get("/api/features")["total"] == 0


def test_the_snapshot_regroups_only_when_alerts_change_and_parses_a_map_once(
    db: Path, tmp_path: Path
) -> None:
    alert_sites(db)
    write_map(db, "f1", learned_map(tmp_path))
    view = FleetView(db)
    try:
        a = view.snapshot()
        assert view.snapshot() is a  # nothing changed
        view.labels.add(
            site_id=a.sites[1].site_id,
            fleet="f1",
            odometer_m=2000.0,
            lat_deg=None,
            lon_deg=None,
            alert_ids=[],
            status="false_alarm",
        )
        b = view.snapshot()
        assert b is not a and b.sites[1].side.side == "known"
        # A mark changed: the same grouped sites and the same parsed map.
        assert all(x.site is y.site for x, y in zip(a.sites, b.sites, strict=True))
        assert b.maps["f1"] is a.maps["f1"]
        write_map(db, "f1", learned_map(tmp_path))
        c = view.snapshot()
        assert c.maps["f1"] is not b.maps["f1"] and c.maps["f1"].version == 2
        assert all(x.site is y.site for x, y in zip(b.sites, c.sites, strict=True))
        insert(db, [make_alert(20, odometer_m=9000.0)])
        d = view.snapshot()
        assert len(d.sites) == 5 and d.maps["f1"] is c.maps["f1"]
    finally:
        view.close()


def test_a_map_imported_with_the_command_shows_on_the_running_page(
    db: Path, serve: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    alert_sites(db)
    c = serve()
    assets = tmp_path / "assets.csv"
    assets.write_text("chainage_m,kind\n2000.5,switch\n")
    assert main(["trackmap", "import", str(assets), "--db", str(db), "--fleet", "f1"]) == 1
    assert "fleet 'f1' has no map" in capsys.readouterr().err
    argv = ["trackmap", "import", str(assets), "--db", str(db), "--fleet", "f1", "--create"]
    assert main(argv) == 0
    assert "fleet f1 map version 1, 1 sites" in capsys.readouterr().out
    sites = by_position(c.get("/api/sites"))
    assert sites[2000]["side"] == "known" and sites[2000]["map_site"]["kind"] == "switch"
    assert [f["source"] for f in c.get("/api/features")["features"]] == ["asset"]
