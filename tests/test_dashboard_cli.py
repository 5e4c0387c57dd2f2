"""``railfbg dashboard`` and ``railfbg collect --http`` as separate processes on loopback.

The collector case is the whole wayside: an alert put over real zenoh is validated and stored
by the collector and then served by the dashboard running inside the same process.
"""

from __future__ import annotations

import json
import re
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from alerts_helpers.harness import Proc, endpoint, free_port, session, start_collector, wait_until
from railfbg.alerts import Alert, AlertStore
from railfbg.dashboard.server import is_loopback, parse_http_address

# The real CLI frame (it imports only the module of the command run; for collect, also the
# dashboard's, which adds --http).
RAILFBG = [sys.executable, "-m", "railfbg.cli"]


def served_url(proc: Proc) -> str:
    proc.wait_line("railfbg dashboard: serving", 30, stream="err")
    line = next(x for x in proc.err if x.startswith("railfbg dashboard: serving"))
    m = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
    assert m, line
    return m.group(1)


def get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as r:
        assert r.headers["Content-Type"] == "application/json"
        return json.loads(r.read())


def alert(i: int) -> Alert:
    return Alert.new(
        fleet="f1",
        vehicle="car-0042",
        side="left",
        kind="break",
        score=0.9,
        odometer_m=1234.5 + i,
        speed_mps=20.0,
        model_version="rbf-1",
        threshold_version="thr-1",
        alert_id=f"cli-{i}",
    )


def test_dashboard_command_serves_and_stops_on_sigterm(tmp_path: Path) -> None:
    db = tmp_path / "alerts.sqlite"
    store = AlertStore(db)
    store.insert([alert(1), alert(2)])
    store.close()
    token = tmp_path / "token"
    token.write_text("t0ken-from-file\n")
    proc = Proc(
        [
            *RAILFBG,
            *("dashboard", "--db", str(db), "--http", "127.0.0.1:0"),
            *("--http-token-file", str(token)),
        ],
        "dashboard",
    )
    try:
        url = served_url(proc)
        health = get(url + "api/health")
        assert health["alerts"] == 2 and health["auth_required"]
        assert [a["id"] for a in get(url + "api/alerts")["alerts"]] == ["cli-2", "cli-1"]
        req = urllib.request.Request(
            url + "api/sites/cli-1/label",
            data=b'{"status": "inspected"}',
            headers={"Content-Type": "application/json"},
            method="POST",
        )
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=10)
        assert err.value.code == 401
        req.add_header("Authorization", "Bearer t0ken-from-file")
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.status == 201
    finally:
        assert proc.stop() == 0, proc.tail()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--db", "{tmp}/missing.sqlite"], "does not exist"),
        (["--db", "{db}", "--http", "127.0.0.1:99999"], "port must be"),
        (["--db", "{db}", "--http-token-file", "{tmp}/none"], "token file"),
        (["--db", "{db}", "--http-basic-auth-file", "{db}.auth"], "user:password"),
    ],
)
def test_dashboard_command_errors(tmp_path: Path, argv: list[str], message: str) -> None:
    db = tmp_path / "alerts.sqlite"
    AlertStore(db).close()
    Path(f"{db}.auth").write_text("no-colon\n")
    args = [a.format(tmp=tmp_path, db=db) for a in argv]
    proc = Proc([*RAILFBG, "dashboard", "--http", "127.0.0.1:0", *args], "dashboard")
    assert proc.wait(30) == 1
    assert any(message in line for line in proc.err), proc.tail()


def test_collect_with_http_serves_what_arrives_over_zenoh(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.sqlite"
    collector = start_collector(db, port, "--http", "127.0.0.1:0")
    try:
        url = served_url(collector)
        assert get(url + "api/alerts")["total"] == 0
        with session(endpoint(port)) as s:
            a = alert(7)
            # The collector's subscriber may need a moment to match this new session.
            deadline = time.monotonic() + 20
            while get(url + "api/health")["alerts"] == 0 and time.monotonic() < deadline:
                s.put(a.key, a.to_json())
                time.sleep(0.3)
        wait_until(lambda: get(url + "api/health")["alerts"] == 1, 10, "alert served")
        doc = get(url + "api/alerts/cli-7")
        assert doc["vehicle"] == "car-0042" and doc["kind"] == "break"
        assert doc["odometer_m"] == 1241.5
    finally:
        assert collector.stop() == 0, collector.tail()


def test_http_address_parsing_defaults_to_loopback() -> None:
    assert parse_http_address("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http_address(":0") == ("127.0.0.1", 0)
    assert parse_http_address("localhost") == ("localhost", 8080)
    assert parse_http_address("[::1]:9000") == ("::1", 9000)
    for bad in ("host:http", "::1:80", "[::1", "[::1]x", "h:70000"):
        with pytest.raises(ValueError):
            parse_http_address(bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert is_loopback("127.8.9.1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.2")
    assert not is_loopback("wayside.example")
