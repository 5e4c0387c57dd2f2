"""The dashboard's JSON API over real HTTP on loopback, on a real SQLite store.

The store is filled through the alerts part's own :class:`AlertStore`, exactly as the collector
fills it; the server runs in this process on port 0 and is spoken to with ``http.client``.
"""

from __future__ import annotations

import base64
import csv
import dataclasses
import http.client
import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pytest

from railfbg.alerts import Alert, AlertStore, Excerpt, group_sites
from railfbg.dashboard import DashboardConfig, DashboardServer
from railfbg.dashboard.demo import demo_alerts, synthetic_excerpt
from railfbg.dsp import WaveletCascade, sigmoid_thresholds

NOW = 1_797_000_000_000_000_000  # a fixed "now", UTC ns


def make_alert(
    i: int,
    *,
    vehicle: str = "car-0001",
    kind: str = "crack",
    odometer_m: float = 1000.0,
    detected_ns: int | None = None,
    samples: bool = False,
    **kw: Any,
) -> Alert:
    t = NOW + i * 1_000_000_000 if detected_ns is None else detected_ns
    return Alert.new(
        fleet="f1",
        vehicle=vehicle,
        side=kw.pop("side", "left"),
        kind=kind,
        score=kw.pop("score", 0.8),
        odometer_m=odometer_m,
        speed_mps=20.0,
        model_version=kw.pop("model_version", "rbf-1"),
        threshold_version="thr-1",
        detected_ns=t,
        excerpt=synthetic_excerpt(t, kind, seed=i) if samples else None,
        alert_id=kw.pop("alert_id", f"a{i:04d}"),
    )


class Client:
    """HTTP to the server under test; one connection per request, like separate browsers."""

    def __init__(self, server: DashboardServer) -> None:
        self.port = server.port

    def request(
        self,
        method: str,
        path: str,
        body: bytes | dict[str, Any] | None = None,
        headers: dict[str, str] | None = None,
    ) -> tuple[int, http.client.HTTPMessage, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        h = dict(headers or {})
        data: bytes | None
        if isinstance(body, dict):
            data = json.dumps(body).encode()
            h.setdefault("Content-Type", "application/json")
        else:
            data = body
        try:
            conn.request(method, path, body=data, headers=h)
            r = conn.getresponse()
            return r.status, r.headers, r.read()
        finally:
            conn.close()

    def get(self, path: str, **headers: str) -> Any:
        status, h, body = self.request("GET", path, headers=headers)
        assert status == 200, (path, status, body)
        assert h["Content-Type"] == "application/json"
        return json.loads(body)

    def error(self, method: str, path: str, status: int, body: Any = None, **headers: str) -> str:
        got, h, raw = self.request(method, path, body, headers)
        assert got == status, (path, got, raw)
        assert h["Content-Type"] == "application/json"
        doc = json.loads(raw)
        assert doc["error"]["status"] == status
        return str(doc["error"]["message"])

    def mark(self, site_id: str, status: str, **headers: str) -> tuple[int, Any]:
        got, _, raw = self.request(
            "POST", f"/api/sites/{quote(site_id, safe='')}/label", {"status": status}, headers
        )
        return got, json.loads(raw)


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "alerts.sqlite"
    AlertStore(path).close()
    return path


def insert(db: Path, alerts: list[Alert]) -> None:
    store = AlertStore(db)
    try:
        store.insert(alerts)
    finally:
        store.close()


@pytest.fixture
def serve(db: Path) -> Iterator[Any]:
    servers: list[DashboardServer] = []

    def start(**kw: Any) -> tuple[DashboardServer, Client]:
        # Marking without credentials needs insecure=True; the tests of credentials give them.
        kw.setdefault("insecure", "token" not in kw and "basic" not in kw)
        srv = DashboardServer(DashboardConfig(db, port=0, poll_s=0.05, **kw)).start()
        servers.append(srv)
        return srv, Client(srv)

    yield start
    for s in servers:
        s.close()


def test_list_is_newest_detection_first_with_site_state(db: Path, serve: Any) -> None:
    # Stored out of detection order (a car back from a dead zone sends its older alerts late).
    insert(db, [make_alert(5), make_alert(1, vehicle="car-0002"), make_alert(9, odometer_m=5000)])
    _, c = serve()
    doc = c.get("/api/alerts")
    assert [a["id"] for a in doc["alerts"]] == ["a0009", "a0005", "a0001"]
    assert doc["total"] == doc["matched"] == 3
    assert doc["vehicles"] == ["car-0001", "car-0002"]
    first = doc["alerts"][0]
    assert first["odometer_m"] == 5000 and first["kind"] == "crack" and first["side"] == "left"
    assert first["detected_ns"] == NOW + 9 * 10**9 and first["received_ns"] > 0
    # a0001 and a0005 are one site seen by two vehicles: confirmed; a0009 is alone.
    by_id = {a["id"]: a for a in doc["alerts"]}
    assert by_id["a0001"]["confirmed"] and by_id["a0005"]["confirmed"]
    assert by_id["a0001"]["site_id"] == by_id["a0005"]["site_id"] == "f1/car-0002/a0001"
    assert by_id["a0001"]["key"] == "f1/car-0002/a0001"
    assert not by_id["a0009"]["confirmed"] and by_id["a0009"]["label"] is None


def test_filters(db: Path, serve: Any) -> None:
    insert(
        db,
        [
            make_alert(1, kind="break", odometer_m=100.0),
            make_alert(2, vehicle="car-0002", odometer_m=101.0),
            make_alert(3, odometer_m=2000.0),
            make_alert(4, vehicle="car-0003", kind="break", odometer_m=3000.0),
        ],
    )
    _, c = serve()

    def ids(q: str) -> list[str]:
        return [a["id"] for a in c.get("/api/alerts?" + q)["alerts"]]

    assert ids("kind=break") == ["a0004", "a0001"]
    assert ids("vehicle=car-0002") == ["a0002"]
    assert ids(f"since_ns={NOW + 2 * 10**9}&until_ns={NOW + 3 * 10**9}") == ["a0003", "a0002"]
    assert ids("from_m=1000&to_m=2500") == ["a0003"]
    assert ids("confirmed=true") == ["a0002", "a0001"]
    assert ids("confirmed=false") == ["a0004", "a0003"]
    assert ids("limit=1") == ["a0004"]
    assert ids("after_seq=2") == ["a0004", "a0003"]
    assert ids("before_seq=2") == ["a0001"]
    assert ids("kind=crack&vehicle=car-0001") == ["a0003"]
    assert c.get("/api/alerts?limit=1")["matched"] == 4
    status, _ = c.mark("a0003", "false_alarm")
    assert status == 201
    assert ids("label=false_alarm") == ["a0003"]
    assert ids("label=none") == ["a0004", "a0002", "a0001"]


@pytest.mark.parametrize(
    ("query", "names"),
    [
        ("kind=rust", "kind"),
        ("limit=0", "limit"),
        ("limit=1001", "limit"),
        ("limit=ten", "limit"),
        ("since_ns=yesterday", "since_ns"),
        ("since_ns=-5", "since_ns"),
        ("until_ns=1e18", "until_ns"),
        ("from_m=nan", "from_m"),
        ("to_m=12m", "to_m"),
        ("confirmed=maybe", "confirmed"),
        ("label=fixed", "label"),
        ("vehicle=car%2F1", "vehicle"),
        ("vehicle=%3Cscript%3E", "vehicle"),
        ("fleet=" + "x" * 65, "fleet"),
        ("kind=crack&kind=break", "kind"),
        ("sort=score", "sort"),
        ("since_ns=20&until_ns=10", "since_ns"),
        ("from_m=10&to_m=5", "from_m"),
    ],
)
def test_bad_query_parameters_are_400_naming_them(
    db: Path, serve: Any, query: str, names: str
) -> None:
    _, c = serve()
    msg = c.error("GET", "/api/alerts?" + query, 400)
    assert names in msg


def test_bad_parameters_on_other_endpoints(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    _, c = serve()
    assert "confirmed" in c.error("GET", "/api/sites?confirmed=2", 400)
    assert "format" in c.error("GET", "/api/labels/export?format=xlsx", 400)
    assert "limit" in c.error("GET", "/api/labels?limit=-1", 400)
    assert "x" in c.error("GET", "/api/alerts/a0001?x=1", 400)
    assert "UTF-8" in c.error("GET", "/api/alerts/%ff%fe", 400)


def test_unknown_ids_and_paths_are_404_and_wrong_methods_405(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    _, c = serve()
    assert "nope" in c.error("GET", "/api/alerts/nope", 404)
    assert "nope" in c.error("GET", "/api/sites/nope", 404)
    c.error("POST", "/api/sites/nope/label", 404, {"status": "inspected"})
    c.error("GET", "/api/nothing", 404)
    c.error("GET", "/static/nothing.js", 404)
    c.error("GET", "/etc/passwd", 404)
    c.error("GET", "/static/..%2F..%2Fserver.py", 404)
    c.error("POST", "/api/alerts", 405, {"status": "inspected"})
    c.error("DELETE", "/api/sites/a0001/label", 405)
    c.error("GET", "/api/sites/a0001/label", 405)


def test_alert_detail_has_metadata_and_the_four_aligned_scales(db: Path, serve: Any) -> None:
    # An id no version-3 sender may use, as a store from an older collector can hold: the
    # dashboard still quotes and shows it.
    odd = "a/b c?d#e%<b>"
    a = dataclasses.replace(make_alert(3, kind="break", samples=True), id=odd)
    insert(db, [a, make_alert(4, vehicle="car-0002")])
    _, c = serve()
    doc = c.get("/api/alerts/" + quote(odd, safe=""))
    assert doc["id"] == odd and doc["kind"] == "break" and doc["vehicle"] == "car-0001"
    assert doc["key"] == "f1/car-0001/" + odd
    assert c.get("/api/alerts/f1/car-0001/" + quote(odd, safe="")) == doc
    assert doc["alert"]["schema"] == "railfbg.alert" and "samples" not in doc["alert"]["excerpt"]
    assert doc["site"]["site_id"] == "f1/car-0001/" + odd and doc["site"]["vehicles"] == 2
    sig = doc["signal"]
    assert sig["n"] == 512 and sig["fs_hz"] == 1000.0
    assert sig["event_s"] == pytest.approx(0.256)
    np.testing.assert_allclose(sig["accel_mps2"], a.excerpt.samples, rtol=0, atol=5.1e-5)
    # The same cascade run here directly, with the thresholds in m/s^2, shifted by each delay.
    x = np.asarray(a.excerpt.samples)
    thr = 9.80665 * sigmoid_thresholds(4)
    cas = WaveletCascade("db3", 4, thresholds=list(thr))
    block = cas.process(x)
    assert [s["level"] for s in sig["scales"]] == [1, 2, 3, 4]
    for j, s in enumerate(sig["scales"]):
        d, w = cas.delays[j], cas.warmup[j]
        assert s["threshold"] == pytest.approx(thr[j])
        got = np.array([np.nan if v is None else v for v in s["thresholded"]])
        want = np.full(len(x), np.nan)
        want[w - d : len(x) - d] = block.thresholded[j, w:]
        np.testing.assert_allclose(got, want, rtol=0, atol=5.1e-5)  # 0.1 mm/s^2 steps
        assert all(v is None for v in s["detail"][len(x) - d :])
    # The ring-down after the event crosses the level-1 threshold; the quiet lead-in does not.
    lvl1 = sig["scales"][0]["thresholded"]
    assert max(v or 0 for v in lvl1[260:300]) > thr[0]
    assert max(v or 0 for v in lvl1[20:200]) == 0


def test_sites_match_the_alerts_grouping(db: Path, serve: Any) -> None:
    alerts = demo_alerts(NOW)
    insert(db, alerts)
    _, c = serve()
    doc = c.get("/api/sites")
    want = group_sites(alerts)
    assert doc["total"] == len(want) == 5
    for got, w in zip(doc["sites"], want, strict=True):
        assert got["odometer_m"] == pytest.approx(w.odometer_m)
        assert (got["vehicles"], got["passes"], got["alerts"]) == (w.vehicles, w.passes, w.alerts)
        assert (got["first_ns"], got["last_ns"], got["confirmed"]) == (
            w.first_ns,
            w.last_ns,
            w.confirmed,
        )
        assert got["alert_ids"] == w.alert_ids
        first = min((a for a in alerts if a.id in w.alert_ids), key=lambda a: a.detected_ns)
        assert got["site_id"] == f"{first.fleet}/{first.vehicle}/{first.id}"
    assert [s["vehicles"] for s in doc["sites"]] == [1, 2, 3, 1, 2]
    assert [s["odometer_m"] for s in c.get("/api/sites?confirmed=true")["sites"]] == [
        pytest.approx(x, abs=1.5) for x in (3810.4, 5230.0, 9902.1)
    ]
    assert len(c.get("/api/sites?vehicle=car-0042")["sites"]) == 1
    one = c.get("/api/sites/" + doc["sites"][2]["site_id"])
    assert len(one["alerts_detail"]) == 6


def test_marking_is_stored_follows_the_site_and_survives_a_restart(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1), make_alert(2, vehicle="car-0002", odometer_m=1002.0)])
    srv, c = serve()
    got, lab = c.mark("a0001", "inspected")
    assert got == 201 and lab["status"] == "inspected"
    assert lab["alert_ids"] == ["f1/car-0001/a0001", "f1/car-0002/a0002"]
    got, lab = c.mark("a0002", "confirmed_defect")  # by any member's id: the same site
    assert got == 201 and lab["site_id"] == "f1/car-0001/a0001"
    # A later pass joins the site: it carries the site's mark.
    insert(db, [make_alert(3, vehicle="car-0003", odometer_m=1001.0)])
    (site,) = c.get("/api/sites")["sites"]
    assert site["label"]["status"] == "confirmed_defect" and site["vehicles"] == 3
    assert c.get("/api/alerts/a0003")["label"] == "confirmed_defect"
    hist = c.get("/api/labels")["labels"]
    assert [h["status"] for h in hist] == ["confirmed_defect", "inspected"]
    srv.close()
    _, c2 = serve()  # a new server process on the same file
    (site,) = c2.get("/api/sites")["sites"]
    assert site["label"]["status"] == "confirmed_defect"


def test_label_export_csv_and_json_lines(db: Path, serve: Any) -> None:
    insert(
        db,
        [
            make_alert(1, model_version="=HYPERLINK(1)"),
            make_alert(2, vehicle="car-0002", odometer_m=1001.0),
            make_alert(3, odometer_m=9000.0),
        ],
    )
    _, c = serve()
    status, _, _ = c.request(
        "POST",
        "/api/sites/a0001/label",
        {"status": "false_alarm", "note": "-wheel flat", "by": "jo"},
    )
    assert status == 201
    st, h, body = c.request("GET", "/api/labels/export?format=jsonl")
    assert st == 200 and h["Content-Type"].startswith("application/x-ndjson")
    assert "attachment" in h["Content-Disposition"]
    rows = [json.loads(x) for x in body.decode().splitlines()]
    assert [r["alert_id"] for r in rows] == ["a0001", "a0002"]  # a0003's site is unmarked
    assert {r["label"] for r in rows} == {"false_alarm"} and rows[0]["by"] == "jo"
    assert rows[0]["model_version"] == "=HYPERLINK(1)" and rows[1]["vehicle"] == "car-0002"
    st, h, body = c.request("GET", "/api/labels/export?format=csv")
    assert st == 200 and h["Content-Type"].startswith("text/csv")
    table = list(csv.DictReader(io.StringIO(body.decode())))
    assert [r["alert_id"] for r in table] == ["a0001", "a0002"]
    # Formula-looking cells are defused for spreadsheets.
    assert table[0]["model_version"] == "'=HYPERLINK(1)" and table[0]["note"] == "'-wheel flat"
    assert table[0]["detected_ns"] == str(NOW + 10**9)


def test_marking_needs_the_token_when_one_is_configured(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    _, c = serve(token="s3cret-token")
    got, h, _ = c.request("POST", "/api/sites/a0001/label", {"status": "inspected"})
    assert got == 401 and h["WWW-Authenticate"].startswith("Bearer")
    assert c.mark("a0001", "inspected", Authorization="Bearer wrong")[0] == 401
    assert c.mark("a0001", "inspected", Authorization="Basic czNjcmV0LXRva2Vu")[0] == 401
    assert c.get("/api/sites")["sites"][0]["label"] is None  # nothing was stored
    assert c.mark("a0001", "inspected", Authorization="Bearer s3cret-token")[0] == 201
    assert c.get("/api/sites")["sites"][0]["label"]["status"] == "inspected"
    health = c.get("/api/health")
    assert health["auth_required"] and health["auth_scheme"] == "bearer"


def test_marking_is_disabled_without_credentials_unless_insecure(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    _, c = serve(insecure=False)
    got, _, body = c.request("POST", "/api/sites/a0001/label", {"status": "inspected"})
    assert got == 403 and "marking is disabled" in json.loads(body)["error"]["message"]
    assert c.mark("a0001", "inspected", Authorization="Bearer anything")[0] == 403
    assert c.get("/api/sites")["sites"][0]["label"] is None  # nothing was stored
    health = c.get("/api/health")
    assert health["marking"] == "disabled" and health["auth_required"]
    _, open_c = serve(insecure=True)
    assert open_c.mark("a0001", "inspected")[0] == 201
    assert open_c.get("/api/health")["marking"] == "open"


def test_marking_with_basic_authentication(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    _, c = serve(basic=("staff", "p4ss:word"))

    def basic(user: str, pw: str) -> str:
        return "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()

    got, h, _ = c.request("POST", "/api/sites/a0001/label", {"status": "inspected"})
    assert got == 401 and h["WWW-Authenticate"].startswith("Basic")
    assert c.mark("a0001", "inspected", Authorization=basic("staff", "wrong"))[0] == 401
    assert c.mark("a0001", "inspected", Authorization=basic("other", "p4ss:word"))[0] == 401
    assert c.mark("a0001", "inspected", Authorization="Basic !!notbase64")[0] == 401
    assert c.mark("a0001", "inspected", Authorization=basic("staff", "p4ss:word"))[0] == 201


def test_posted_labels_are_validated(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    _, c = serve()
    url = "/api/sites/a0001/label"
    assert "status" in c.error("POST", url, 400, {"status": "fixed"})
    assert "status" in c.error("POST", url, 400, {"note": "no status"})
    assert "note" in c.error("POST", url, 400, {"status": "inspected", "note": "x" * 501})
    assert "note" in c.error("POST", url, 400, {"status": "inspected", "note": 5})
    assert "by" in c.error("POST", url, 400, {"status": "inspected", "by": "a\nb"})
    assert "unknown" in c.error("POST", url, 400, {"status": "inspected", "site_id": "x"})
    hdr = {"Content-Type": "application/json"}
    assert "JSON" in c.error("POST", url, 400, b"{not json", **hdr)
    assert "object" in c.error("POST", url, 400, b'["inspected"]', **hdr)
    form = {"Content-Type": "application/x-www-form-urlencoded"}
    c.error("POST", url, 415, b"status=inspected", **form)
    c.error("POST", url, 413, b"{" + b" " * 20000 + b"}", **hdr)
    body = json.dumps({"status": "inspected"}).encode()
    c.error("POST", url, 403, body, **hdr, Origin="http://evil.example")
    assert c.get("/api/labels")["labels"] == []
    # The same origin as the page is fine.
    st, _, _ = c.request("POST", url, body, {**hdr, "Origin": f"http://127.0.0.1:{c.port}"})
    assert st == 201


def test_host_header_of_a_rebinding_page_is_refused(db: Path, serve: Any) -> None:
    _, c = serve()
    c.error("GET", "/api/alerts", 403, Host="evil.example:8080")
    assert c.get("/api/alerts", Host=f"localhost:{c.port}")["total"] == 0
    _, c2 = serve(allowed_hosts=["wayside.local"])
    assert c2.get("/api/alerts", Host="wayside.local")["total"] == 0


def test_events_stream_reports_a_new_alert(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1)])
    srv, _ = serve()
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
    try:
        conn.request("GET", "/api/events")
        r = conn.getresponse()
        assert r.status == 200 and r.headers["Content-Type"].startswith("text/event-stream")

        def next_event() -> dict[str, Any]:
            data = None
            while True:
                line = r.fp.readline().decode().rstrip("\n")
                if line.startswith("data: "):
                    data = json.loads(line[6:])
                elif line == "" and data is not None:
                    return data

        first = next_event()
        assert first["alerts"] == 1 and first["seq"] == 1
        t0 = time.monotonic()
        insert(db, [make_alert(2)])
        second = next_event()
        assert second["alerts"] == 2 and second["seq"] == 2
        assert time.monotonic() - t0 < 5
    finally:
        conn.close()


def test_page_static_files_openapi_and_headers(db: Path, serve: Any) -> None:
    insert(db, [make_alert(1, model_version="<script>alert(1)</script>")])
    _, c = serve()
    for path in ("/", "/sites", "/labels", "/alerts/a0001"):
        st, h, body = c.request("GET", path)
        assert st == 200 and h["Content-Type"] == "text/html; charset=utf-8"
        assert "script-src 'self'" in h["Content-Security-Policy"]
        assert h["X-Content-Type-Options"] == "nosniff"
        # The shell never holds store data: the page fetches it as JSON and writes it as text.
        assert b"alert(1)" not in body
        for script in (b"common.js", b"plot.js", b"app.js"):
            assert b'src="/static/' + script in body
    for script in ("common.js", "plot.js", "app.js"):
        st, h, _ = c.request("GET", "/static/" + script)
        assert st == 200 and h["Content-Type"] == "text/javascript; charset=utf-8"
    st, h, _ = c.request("GET", "/static/app.css")
    assert st == 200 and h["Content-Type"] == "text/css; charset=utf-8"
    # In JSON the markup is just a string.
    assert c.get("/api/alerts")["alerts"][0]["model_version"] == "<script>alert(1)</script>"
    spec = c.get("/api/openapi.json")
    assert spec["openapi"].startswith("3.1")
    paths = set(spec["paths"])
    assert {"/api/alerts", "/api/alerts/{id}", "/api/alerts/{fleet}/{vehicle}/{id}"} <= paths
    assert {"/api/sites", "/api/sites/{site_id}/label"} <= paths
    assert {"/api/labels/export", "/api/events", "/api/health"} <= paths
    # Every documented GET path answers (with a real id where it takes one).
    for p in paths:
        if "get" in spec["paths"][p] and p != "/api/events":
            path = p.replace("{fleet}", "f1").replace("{vehicle}", "car-0001")
            st, _, _ = c.request("GET", path.replace("{id}", "a0001").replace("{site_id}", "a0001"))
            assert st == 200, p
    params = {q["name"] for q in spec["paths"]["/api/alerts"]["get"]["parameters"]}
    assert {"kind", "vehicle", "since_ns", "until_ns", "confirmed", "label", "limit"} <= params


def test_a_missing_database_is_an_error_not_an_empty_dashboard(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        DashboardServer(DashboardConfig(tmp_path / "typo.sqlite", port=0))


def test_empty_excerpt_and_short_excerpt(db: Path, serve: Any) -> None:
    short = Alert.new(
        fleet="f1",
        vehicle="car-0001",
        side="right",
        kind="crack",
        score=0.5,
        odometer_m=10.0,
        speed_mps=1.0,
        model_version="m",
        threshold_version="t",
        detected_ns=NOW,
        excerpt=Excerpt(500.0, NOW - 10**9, tuple(float(i % 7) for i in range(40))),
        alert_id="short",
    )
    insert(db, [make_alert(1, odometer_m=500.0), short])
    _, c = serve()
    sig = c.get("/api/alerts/a0001")["signal"]
    assert sig["n"] == 0 and sig["scales"] == [] and sig["event_s"] is None
    sig = c.get("/api/alerts/short")["signal"]
    assert sig["n"] == 40 and sig["event_s"] is None  # 1 s after a 0.08 s excerpt began
    assert all(v is None for v in sig["scales"][3]["thresholded"])  # level 4 warms up in 75


def test_event_streams_are_bounded(db: Path, serve: Any) -> None:
    srv, c = serve(max_streams=1)
    first = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
    try:
        first.request("GET", "/api/events")
        r = first.getresponse()
        assert r.status == 200
        r.fp.readline()
        assert "streams" in c.error("GET", "/api/events", 503)
    finally:
        first.close()
    st, _, body = c.request("HEAD", "/api/events")
    assert st == 405 and body == b""


def test_concurrent_readers_while_the_collector_writes(db: Path, serve: Any) -> None:
    insert(db, [make_alert(i, odometer_m=100.0 * (i % 50)) for i in range(200)])
    _, c = serve()
    failures: list[Any] = []
    stop = threading.Event()

    def reader() -> None:
        while not stop.is_set():
            for path in ("/api/alerts?limit=50", "/api/sites", "/api/alerts/a0007"):
                st, _, body = c.request("GET", path)
                if st != 200:
                    failures.append((path, st, body[:200]))

    threads = [threading.Thread(target=reader) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        for k in range(20):
            insert(db, [make_alert(1000 + k, odometer_m=7.0 * k)])
            time.sleep(0.02)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
    assert failures == []
    doc = c.get("/api/alerts?limit=1")
    assert doc["total"] == 220 and doc["alerts"][0]["id"] == "a1019"


def test_refused_requests_with_bodies_keep_the_connection_in_step(db: Path, serve: Any) -> None:
    # On one keep-alive connection: a refused POST's body must not be read as the next request.
    insert(db, [make_alert(1)])
    srv, _ = serve(token="tok")
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
    body = json.dumps({"status": "inspected"}).encode()
    hdr = {"Content-Type": "application/json"}
    try:
        for method, path, want in (
            ("POST", "/api/sites/a0001/label", 401),  # no token
            ("GET", "/api/health", 200),
            ("POST", "/api/sites/nope/label", 401),
            ("GET", "/api/alerts?kind=bad", 400),
            ("GET", "/api/alerts", 200),  # a GET with a body nobody wants
        ):
            conn.request(method, path, body=body, headers=hdr)
            r = conn.getresponse()
            assert r.status == want, (method, path, r.status)
            json.loads(r.read())
        conn.request("POST", "/api/sites/a0001/label", body, {**hdr, "Authorization": "Bearer tok"})
        r = conn.getresponse()
        assert r.status == 201, r.read()
        r.read()
        conn.request("GET", "/api/health", headers={"Host": "evil.example"})
        r = conn.getresponse()
        assert r.status == 403
        r.read()
    finally:
        conn.close()


def test_a_database_path_with_uri_characters(tmp_path: Path) -> None:
    path = tmp_path / "odd?name#1 %.sqlite"
    insert(path, [make_alert(1)])
    with DashboardServer(DashboardConfig(path, port=0)).start() as srv:
        assert Client(srv).get("/api/alerts")["total"] == 1


def test_two_cars_with_one_alert_id_are_two_alerts_pages_and_sites(db: Path, serve: Any) -> None:
    # Ids are per car (issue 17): car-0001 and car-0002 both sent "a0001", far apart.
    mine = make_alert(1, odometer_m=1000.0)
    theirs = make_alert(1, vehicle="car-0002", odometer_m=5000.0, kind="break")
    insert(db, [mine, theirs, make_alert(2, odometer_m=9000.0)])
    _, c = serve()
    doc = c.get("/api/alerts")
    assert doc["total"] == doc["matched"] == 3
    assert sorted(a["key"] for a in doc["alerts"]) == [
        "f1/car-0001/a0001",
        "f1/car-0001/a0002",
        "f1/car-0002/a0001",
    ]
    assert len(c.get("/api/alerts?vehicle=car-0002")["alerts"]) == 1
    # Their pages are separate: each its own car, place and kind.
    one = c.get("/api/alerts/f1/car-0001/a0001")
    two = c.get("/api/alerts/f1/car-0002/a0001")
    assert (one["vehicle"], one["odometer_m"], one["kind"]) == ("car-0001", 1000.0, "crack")
    assert (two["vehicle"], two["odometer_m"], two["kind"]) == ("car-0002", 5000.0, "break")
    assert one["site_id"] == "f1/car-0001/a0001" and two["site_id"] == "f1/car-0002/a0001"
    # The same ref as one encoded segment, as the page's own fetches may send it.
    assert c.get("/api/alerts/" + quote("f1/car-0002/a0001", safe=""))["vehicle"] == "car-0002"
    # The old id-only route: fine for a unique id, refused with the refs for a shared one.
    assert c.get("/api/alerts/a0002")["key"] == "f1/car-0001/a0002"
    msg = c.error("GET", "/api/alerts/a0001", 409)
    assert msg == (
        "alert id 'a0001' was sent by 2 vehicles (f1/car-0001/a0001, f1/car-0002/a0001): "
        "name one as fleet/vehicle/id"
    )
    c.error("GET", "/api/sites/a0001", 409)
    c.error("GET", "/api/alerts/f1/car-0003/a0001", 404)
    # Three sites, and a mark on one car's site stays there.
    assert [s["alert_keys"] for s in c.get("/api/sites")["sites"]] == [
        ["f1/car-0001/a0001"],
        ["f1/car-0002/a0001"],
        ["f1/car-0001/a0002"],
    ]
    got, lab = c.mark("f1/car-0002/a0001", "confirmed_defect")
    assert got == 201 and lab["site_id"] == "f1/car-0002/a0001"
    assert lab["alert_ids"] == ["f1/car-0002/a0001"]
    got, err = c.mark("a0001", "false_alarm")
    assert got == 409 and "2 vehicles" in err["error"]["message"]
    labels = {s["site_id"]: s["label"] for s in c.get("/api/sites")["sites"]}
    assert labels["f1/car-0002/a0001"]["status"] == "confirmed_defect"
    assert labels["f1/car-0001/a0001"] is None and labels["f1/car-0001/a0002"] is None
    marked = {a["key"]: a["label"] for a in c.get("/api/alerts")["alerts"]}
    assert marked == {
        "f1/car-0001/a0001": None,
        "f1/car-0001/a0002": None,
        "f1/car-0002/a0001": "confirmed_defect",
    }
    rows = [json.loads(x) for x in c.request("GET", "/api/labels/export")[2].splitlines()]
    assert [(r["alert_id"], r["vehicle"], r["label"]) for r in rows] == [
        ("a0001", "car-0002", "confirmed_defect")
    ]


def test_two_cars_with_one_alert_id_at_one_place_are_two_alerts_of_one_site(
    db: Path, serve: Any
) -> None:
    insert(db, [make_alert(1), make_alert(1, vehicle="car-0002", detected_ns=NOW + 5 * 10**9)])
    _, c = serve()
    (site,) = c.get("/api/sites")["sites"]
    assert (site["alerts"], site["vehicles"], site["confirmed"]) == (2, 2, True)
    assert site["alert_keys"] == ["f1/car-0001/a0001", "f1/car-0002/a0001"]
    assert site["site_id"] == "f1/car-0001/a0001"  # the earlier detection
    detail = c.get("/api/sites/" + quote(site["site_id"], safe=""))["alerts_detail"]
    assert [a["vehicle"] for a in detail] == ["car-0001", "car-0002"]
    # The three-segment form of the site route names the same site.
    assert c.get("/api/sites/f1/car-0002/a0001")["site_id"] == "f1/car-0001/a0001"


def test_a_label_from_before_per_car_keys_attaches_while_its_id_is_unique(
    db: Path, serve: Any
) -> None:
    from railfbg.dashboard.labels import LabelStore

    insert(db, [make_alert(1), make_alert(2, odometer_m=5000.0)])
    labels = LabelStore(db)
    try:
        for anchor in ("a0001", "a0002"):  # bare ids, as the dashboard wrote them before
            labels.add(
                site_id=anchor, fleet="f1", odometer_m=0.0, lat_deg=None, lon_deg=None,
                alert_ids=[anchor], status="inspected",
            )  # fmt: skip
    finally:
        labels.close()
    # a0002 is then sent by a second car at the same fleet: which one was meant is unknown.
    insert(db, [make_alert(2, vehicle="car-0002", odometer_m=7000.0)])
    _, c = serve()
    got = {s["site_id"]: s["label"] for s in c.get("/api/sites")["sites"]}
    assert got["f1/car-0001/a0001"]["status"] == "inspected"
    assert got["f1/car-0001/a0002"] is None and got["f1/car-0002/a0002"] is None
