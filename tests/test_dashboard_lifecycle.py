"""Early alerts and their conclusions in the dashboard's API, over real HTTP on loopback.

The store is a real SQLite file filled through :class:`AlertStore` while the server runs, as the
collector would fill it; early alert and conclusion are stored in both orders.
"""

from __future__ import annotations

import functools
import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pytest

from alerts_helpers.legacy import old_database
from alerts_helpers.lifecycle import staged_alert
from railfbg.alerts import Alert, AlertStore
from railfbg.dashboard import DashboardConfig, DashboardServer

NOW = 1_797_000_000_000_000_000  # UTC ns


alert = functools.partial(staged_alert, t0_ns=NOW, vehicle="car-1")


EARLY = alert("e1", 0.0, stage="early")
FINAL = alert("c1", 0.2, revises="e1", kind="crack", odo=1000.3)
E2 = alert("e2", 10.0, stage="early", odo=3000.0)
W2 = alert("w2", 10.2, stage="withdrawn", revises="e2", odo=3000.2)
OTHER = alert("o1", 60.0, vehicle="car-2", odo=1001.0)


class Server:
    def __init__(self, db: Path) -> None:
        self.db = db
        self.srv = DashboardServer(DashboardConfig(db, port=0, poll_s=0.05, insecure=True)).start()

    def get(self, path: str, status: int = 200) -> Any:
        try:
            with urllib.request.urlopen(f"{self.srv.url.rstrip('/')}{path}", timeout=10) as r:
                assert r.status == status
                return json.loads(r.read())
        except urllib.error.HTTPError as exc:
            assert exc.code == status, (path, exc.code, exc.read())
            return json.loads(exc.read())

    def insert(self, *alerts: Alert) -> None:
        store = AlertStore(self.db)
        try:
            for a in alerts:  # one commit each, like arrivals apart
                store.insert([a])
        finally:
            store.close()


@pytest.fixture
def servers(tmp_path: Path) -> Iterator[Any]:
    started: list[Server] = []

    def start(name: str) -> Server:
        db = tmp_path / f"{name}.sqlite"
        AlertStore(db).close()
        s = Server(db)
        started.append(s)
        return s

    yield start
    for s in started:
        s.srv.close()


def rows(s: Server, query: str = "") -> dict[str, dict[str, Any]]:
    return {a["id"]: a for a in s.get("/api/alerts" + query)["alerts"]}


def lifecycle(s: Server) -> tuple[Any, ...]:
    r = rows(s)
    return (
        sorted((i, a["stage"], a["revises"], a["revised_by"], a["site_id"]) for i, a in r.items()),
        [(x["site_id"], x["alert_ids"], x["kind"]) for x in s.get("/api/sites")["sites"]],
    )


def test_both_arrival_orders_give_the_same_rows_and_sites(servers: Any) -> None:
    a, b = servers("in-order"), servers("reversed")
    a.insert(EARLY)
    b.insert(FINAL)
    # Half way: the unconcluded early alert is a site; a conclusion alone stands as itself.
    assert [x["alert_ids"] for x in a.get("/api/sites")["sites"]] == [["e1"]]
    assert rows(a)["e1"]["revised_by"] is None
    assert [x["alert_ids"] for x in b.get("/api/sites")["sites"]] == [["c1"]]
    a.insert(FINAL, E2, W2, OTHER)
    b.insert(EARLY, W2, E2, OTHER)
    assert lifecycle(a) == lifecycle(b)
    got, sites = lifecycle(a)
    assert got == [
        ("c1", "final", "e1", None, "f1/car-1/c1"),
        ("e1", "early", None, "c1", None),  # superseded: no site of its own
        ("e2", "early", None, "w2", None),
        ("o1", "final", None, None, "f1/car-1/c1"),
        ("w2", "withdrawn", "e2", None, None),
    ]
    # The withdrawn pair at 3000 m is no site; the crack replaced the early break at 1000 m.
    assert sites == [("f1/car-1/c1", ["c1", "o1"], "break")]
    assert rows(a)["e1"]["revised_by_key"] == "f1/car-1/c1"


def test_stage_and_current_filters(servers: Any) -> None:
    s = servers("filters")
    s.insert(EARLY, FINAL, E2, W2, OTHER, alert("e3", 100.0, stage="early", odo=5000.0))
    assert sorted(rows(s, "?stage=early")) == ["e1", "e2", "e3"]
    assert sorted(rows(s, "?stage=withdrawn")) == ["w2"]
    assert sorted(rows(s, "?current=true")) == ["c1", "e3", "o1"]
    assert sorted(rows(s, "?current=false")) == ["e1", "e2", "w2"]
    assert sorted(rows(s, "?stage=early&current=true")) == ["e3"]
    assert s.get("/api/alerts?current=true")["matched"] == 3
    for bad, name in (("stage=tentative", "stage"), ("current=perhaps", "current")):
        msg = s.get(f"/api/alerts?{bad}", status=400)["error"]["message"]
        assert name in msg and bad.split("=")[1] in msg
    spec = s.get("/api/openapi.json")
    props = spec["components"]["schemas"]["AlertSummary"]["properties"]
    assert {"stage", "revises", "revised_by"} <= set(props)
    names = {p["name"] for p in spec["paths"]["/api/alerts"]["get"]["parameters"]}
    assert {"stage", "current"} <= names


def test_alert_page_shows_both_ends_of_the_link(servers: Any) -> None:
    s = servers("detail")
    s.insert(FINAL)
    c1 = s.get("/api/alerts/c1")
    assert (c1["stage"], c1["revises"], c1["revised_by"]) == ("final", "e1", None)
    assert c1["revises_alert"] is None  # the early alert has not arrived yet
    s.insert(EARLY)
    c1 = s.get("/api/alerts/c1")
    assert c1["revises_alert"]["id"] == "e1" and c1["revises_alert"]["stage"] == "early"
    e1 = s.get("/api/alerts/e1")
    assert e1["revised_by"] == "c1" and e1["revised_by_alert"]["kind"] == "crack"
    assert e1["site"] is None and e1["site_id"] is None
    assert e1["alert"]["stage"] == "early" and "revises" not in e1["alert"]


def test_a_mark_put_through_an_early_alert_follows_its_conclusion(servers: Any) -> None:
    s = servers("label")
    s.insert(EARLY)
    body = json.dumps({"status": "inspected", "note": "walked it", "by": "ana"}).encode()
    req = urllib.request.Request(
        f"{s.srv.url}api/sites/e1/label",
        data=body,
        headers={"Content-Type": "application/json"},
        method="POST",
    )
    with urllib.request.urlopen(req, timeout=10) as r:
        assert r.status == 201
    s.insert(FINAL)
    (site,) = s.get("/api/sites")["sites"]
    assert site["site_id"] == "f1/car-1/c1" and site["label"]["status"] == "inspected"
    # The old site id (the early alert's) still finds the site, by ref or by bare id.
    assert s.get(f"/api/sites/{quote('f1/car-1/e1', safe='')}")["site_id"] == "f1/car-1/c1"
    assert s.get(f"/api/sites/{quote('e1')}")["site_id"] == "f1/car-1/c1"


def test_a_version_1_file_the_collector_has_not_migrated(tmp_path: Path) -> None:
    db = tmp_path / "old.sqlite"
    old_database(db, [alert("old-1", 0.0), alert("old-2", 1.0, odo=1000.5, vehicle="car-2")])
    s = Server(db)
    try:
        r = rows(s)
        assert {i: (a["stage"], a["revises"], a["revised_by"]) for i, a in r.items()} == {
            "old-1": ("final", None, None),
            "old-2": ("final", None, None),
        }
        assert [x["confirmed"] for x in s.get("/api/sites")["sites"]] == [True]
        # The collector opens it (and migrates it) while the dashboard runs: both keep working.
        s.insert(EARLY, FINAL)
        r = rows(s)
        assert r["e1"]["revised_by"] == "c1" and r["old-1"]["stage"] == "final"
    finally:
        s.srv.close()
