"""The dashboard page itself, in headless Chromium (Debian's ``chromium`` package).

Chromium is driven over its DevTools protocol with a small WebSocket client written here on the
standard library (nothing is downloaded: the browser is the system's, the protocol client is
below). The server is real, on loopback port 0, over a real SQLite store filled through the
alerts part's :class:`AlertStore`; new alerts are inserted while the page is open, as the
collector would.

With ``RAILFBG_DASHBOARD_SCREENSHOTS=DIR`` the screenshot test writes the docs' pictures there
(``RAILFBG_DASHBOARD_SCREENSHOTS=docs .venv/bin/pytest tests/test_dashboard_browser.py -k shot``).
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
import socket
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import numpy as np
import pytest

from railfbg.alerts import Alert, AlertStore
from railfbg.dashboard import DashboardConfig, DashboardServer
from railfbg.dashboard.demo import demo_alerts, synthetic_excerpt
from railfbg.detect.trackmap import Observation, TrackMap
from test_dashboard_fleetmap import write_map

_WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"


class WebSocket:
    """A minimal RFC 6455 client: text frames out (masked), text frames in, pings answered."""

    def __init__(self, url: str, timeout_s: float = 30.0) -> None:
        u = urlsplit(url)
        assert u.hostname in ("127.0.0.1", "localhost"), url
        self.sock = socket.create_connection((u.hostname, u.port or 80), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {u.path} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the connection during the handshake")
            self.buf += chunk
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        assert lines[0].split()[1] == "101", lines[0]
        accept = base64.b64encode(hashlib.sha1((key + _WS_GUID).encode()).digest()).decode()
        assert any(x.lower() == f"sec-websocket-accept: {accept}".lower() for x in lines), lines

    def _frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + n.to_bytes(2, "big")
        else:
            head += bytes([0x80 | 127]) + n.to_bytes(8, "big")
        mask = os.urandom(4)
        # XOR with the repeated mask as one big integer: fast enough for any CDP message.
        m = (mask * (n // 4 + 1))[:n]
        masked = (int.from_bytes(payload, "big") ^ int.from_bytes(m, "big")).to_bytes(n, "big")
        self.sock.sendall(head + mask + masked)

    def send(self, text: str) -> None:
        self._frame(0x1, text.encode())

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools connection closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> str:
        parts: list[bytes] = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = int.from_bytes(self._read(2), "big")
            elif n == 127:
                n = int.from_bytes(self._read(8), "big")
            mask = self._read(4) if b1 & 0x80 else b""
            data = self._read(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            op = b0 & 0x0F
            if op == 0x9:
                self._frame(0xA, data)
                continue
            if op == 0x8:
                raise ConnectionError("DevTools sent close")
            if op in (0x0, 0x1, 0x2):
                parts.append(data)
                if b0 & 0x80:
                    return b"".join(parts).decode()

    def close(self) -> None:
        self.sock.close()


class Page:
    """One browser tab over the DevTools protocol."""

    def __init__(self, ws_url: str) -> None:
        self.ws = WebSocket(ws_url)
        self.next_id = 0
        self.errors: list[str] = []
        self.call("Runtime.enable")
        self.call("Log.enable")
        self.call("Page.enable")

    def _note(self, msg: dict[str, Any]) -> None:
        method, params = msg.get("method"), msg.get("params", {})
        if method == "Runtime.exceptionThrown":
            self.errors.append(json.dumps(params["exceptionDetails"])[:500])
        elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
            self.errors.append(json.dumps(params.get("args"))[:500])
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            entry = params["entry"]
            # 401 on the marking POST is the sign-in flow, not a page error.
            if "401" not in entry.get("text", ""):
                self.errors.append(f"{entry.get('source')}: {entry.get('text')}"[:500])

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        my = self.next_id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg.get("result", {}))
            self._note(msg)

    def js(self, expr: str) -> Any:
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait(self, expr: str, timeout_s: float = 10.0, what: str = "") -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            v = self.js(expr)
            if v:
                return v
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s: {what or expr}")
            time.sleep(0.05)

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)
        self.wait("document.readyState === 'complete' && location.href !== 'about:blank'")

    def viewport(self, width: int, height: int, mobile: bool = False) -> None:
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=width,
            height=height,
            deviceScaleFactor=2 if mobile else 1,
            mobile=mobile,
        )

    def screenshot(self, path: Path, width: int, mobile: bool = False, max_h: int = 4000) -> bytes:
        """The page at ``width`` CSS pixels, as tall as its content (up to ``max_h``)."""
        self.viewport(width, 800, mobile)
        time.sleep(0.4)  # the page redraws its plots at the new width
        h = int(self.js("document.documentElement.scrollHeight"))
        self.viewport(width, max(600, min(h, max_h)), mobile)
        time.sleep(0.3)
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        path.write_bytes(data)
        return data

    def close(self) -> None:
        self.ws.close()


class Chromium:
    """Headless Chromium with DevTools on a loopback port chosen by Chromium itself."""

    def __init__(self, exe: str, profile: Path) -> None:
        argv = [
            exe,
            "--headless",
            "--disable-gpu",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--mute-audio",
            "--lang=en-GB",
            "about:blank",
        ]
        if os.geteuid() == 0:
            argv.insert(1, "--no-sandbox")  # CI runs as root, where the sandbox cannot start
        self.log = open(profile.parent / "chromium.log", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            argv, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True
        )
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text().count("\n") >= 1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"chromium did not start: {self.tail()}")
            time.sleep(0.05)
        self.port = int(port_file.read_text().split("\n")[0])

    def tail(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text(errors="replace")[-1500:]

    def new_page(self) -> Page:
        req = urllib.request.Request(
            f"http://127.0.0.1:{self.port}/json/new?about:blank", method="PUT"
        )
        with urllib.request.urlopen(req, timeout=10) as r:
            target = json.loads(r.read())
        return Page(target["webSocketDebuggerUrl"])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.log.close()


@pytest.fixture(scope="module")
def chromium(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Chromium]:
    exe = shutil.which("chromium")
    if exe is None:
        pytest.skip("chromium is not installed (tools/test installs Debian's chromium package)")
    base = tmp_path_factory.mktemp("chromium")
    browser = Chromium(exe, base / "profile")
    yield browser
    browser.close()


@pytest.fixture
def page(chromium: Chromium) -> Iterator[Page]:
    p = chromium.new_page()
    p.viewport(1280, 900)
    yield p
    p.close()


NOW = time.time_ns()


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    path = tmp_path / "alerts.sqlite"
    store = AlertStore(path)
    store.insert(demo_alerts(NOW))
    store.close()
    return path


@pytest.fixture
def serve(store_path: Path) -> Iterator[Any]:
    servers: list[DashboardServer] = []

    def start(**kw: Any) -> DashboardServer:
        kw.setdefault("insecure", "token" not in kw and "basic" not in kw)
        srv = DashboardServer(DashboardConfig(store_path, port=0, poll_s=0.1, **kw)).start()
        servers.append(srv)
        return srv

    yield start
    for s in servers:
        s.close()


def insert(path: Path, *alerts: Alert) -> None:
    store = AlertStore(path)
    try:
        store.insert(alerts)
    finally:
        store.close()


def api(srv: DashboardServer, path: str) -> Any:
    with urllib.request.urlopen(srv.url.rstrip("/") + path, timeout=10) as r:
        return json.loads(r.read())


def new_alert(vehicle: str, odometer_m: float, kind: str = "break", **kw: Any) -> Alert:
    t = kw.pop("detected_ns", time.time_ns())
    return Alert.new(
        fleet="f1",
        vehicle=vehicle,
        side="left",
        kind=kind,
        score=0.93,
        odometer_m=odometer_m,
        speed_mps=21.0,
        model_version=kw.pop("model_version", "rbf-1"),
        threshold_version="thr-1",
        detected_ns=t,
        excerpt=synthetic_excerpt(t, kind, seed=7),
        **kw,
    )


ROWS = "[...document.querySelectorAll('#alert-rows tr[data-id]')]"


def test_list_shows_the_stored_alerts_and_a_new_one_appears(
    page: Page, serve: Any, store_path: Path
) -> None:
    srv = serve()
    page.goto(srv.url)
    stored = api(srv, "/api/alerts")["alerts"]
    assert len(stored) == 18
    page.wait(f"{ROWS}.length === 18", what="the 18 stored alerts listed")
    shown = page.js(f"{ROWS}.map(r => r.dataset.id)")
    assert shown == [a["id"] for a in stored]  # same order: newest detection first
    first = page.js(f"{ROWS}[0].innerText")
    assert "car-0041" in first and "break" in first and "9" in first
    page.wait("document.getElementById('live').textContent === 'live'", what="event stream")
    # Inserted through the store while the page is open; the page must not reload.
    page.js("window.__sameDocument = 42")
    a = new_alert("car-0099", 12345.6)
    insert(store_path, a)
    page.wait(f"{ROWS}.length === 19", timeout_s=10, what="the new alert listed")
    assert page.js("window.__sameDocument") == 42
    assert page.js(f"{ROWS}[0].dataset.id") == a.id
    assert page.js(f"{ROWS}[0].classList.contains('fresh')")
    assert "car-0099" in page.js(f"{ROWS}[0].innerText")
    assert "19 of 19 alerts" in page.js("document.querySelector('.summary').textContent")
    # Filters narrow the list and stay in the address for a reload.
    page.js(
        "(() => { const s = document.querySelector('select[name=kind]'); s.value = 'crack';"
        " s.dispatchEvent(new Event('change', {bubbles: true})); })()"
    )
    page.wait(f"{ROWS}.length === 10", what="only the 10 cracks")
    assert page.js("location.search") == "?kind=crack"
    assert set(page.js(f"{ROWS}.map(r => r.dataset.kind)")) == {"crack"}
    assert page.errors == []


def test_without_an_event_stream_the_page_polls(page: Page, serve: Any, store_path: Path) -> None:
    srv = serve(max_streams=0)  # every stream refused with 503
    page.goto(srv.url)
    page.wait(f"{ROWS}.length === 18")
    page.wait("document.getElementById('live').textContent === 'polling'", what="fallback")
    a = new_alert("car-0123", 4242.0)
    insert(store_path, a)
    page.wait(f"{ROWS}.length === 19 && {ROWS}[0].dataset.id === {json.dumps(a.id)}", 12)
    # The refused stream is logged by the browser as a failed request; nothing else may be.
    assert [e for e in page.errors if "503" not in e and "events" not in e] == []


def test_a_custom_time_range_in_utc(page: Page, serve: Any) -> None:
    srv = serve()
    newest = api(srv, "/api/alerts?limit=3")["alerts"]
    t = newest[0]["detected_ns"] // 10**9

    def utc(s: int) -> str:
        return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(s))

    page.goto(srv.url + f"?window=custom&from={utc(t - 1)}&to={utc(t + 1)}")
    page.wait(f"{ROWS}.length === 2", what="the two alerts of the newest pass")
    assert page.js(f"{ROWS}.map(r => r.dataset.id)") == [a["id"] for a in newest[:2]]
    assert page.js("document.querySelector('input[name=from]').closest('label').hidden") is False
    page.goto(srv.url)
    page.wait(f"{ROWS}.length === 18")
    assert page.js("document.querySelector('input[name=from]').closest('label').hidden") is True
    assert page.errors == []


def test_marking_a_site_persists_across_a_reload(page: Page, serve: Any) -> None:
    srv = serve(token="wayside-token")
    site = api(srv, "/api/sites?confirmed=true")["sites"][0]
    sid = site["site_id"]
    row = f"document.querySelector('tr[data-site=\"{sid}\"]')"
    page.goto(srv.url + "sites")
    page.wait(f"{row} !== null", what="the site row")
    assert page.js(f"{row}.querySelector('.badge.label-none') !== null")
    assert page.js("document.querySelectorAll('svg.strip circle').length") == 5
    page.js(f"{row}.querySelector('.note').value = 'rail head checked, wheel flat on car-0041'")
    page.js(f"{row}.querySelector('button[data-status=false_alarm]').click()")
    # A token is configured: the page asks for it, then retries.
    page.wait("document.getElementById('auth').open", what="the sign-in dialog")
    page.js("document.querySelector('#auth input[name=token]').value = 'wayside-token'")
    page.js("document.querySelector('#auth button[value=ok]').click()")
    page.wait(f"{row} && {row}.querySelector('.badge.label-false_alarm') !== null", what="mark")
    assert api(srv, f"/api/sites/{quote(sid)}")["label"]["status"] == "false_alarm"
    page.call("Page.reload")
    time.sleep(0.3)
    page.wait(f"document.readyState === 'complete' && {row} !== null", what="reloaded rows")
    assert page.js(f"{row}.querySelector('.badge.label-false_alarm') !== null")
    assert "wheel flat" in page.js(f"{row}.innerText")
    assert page.js(f"{row}.querySelector('button[data-status=false_alarm]').ariaPressed") == "true"
    assert page.errors == []


def test_alert_page_plots_the_signal_and_keeps_field_text_as_text(
    page: Page, serve: Any, store_path: Path
) -> None:
    evil = '<img src=x onerror="window.__pwned=1">'
    a = new_alert("car-0007", 777.0, model_version=evil)
    insert(store_path, a)
    srv = serve()
    page.goto(srv.url + "alerts/" + quote(a.id, safe=""))
    page.wait("document.querySelectorAll('svg.plot').length === 5", what="five plots")
    titles = page.js(
        "[...document.querySelectorAll('svg.plot .plot-title')].map(t => t.textContent)"
    )
    assert titles[0] == "Vertical acceleration"
    assert [t.split(":")[0] for t in titles[1:]] == ["Scale 1", "Scale 2", "Scale 3", "Scale 4"]
    assert page.js("document.querySelectorAll('svg.plot path.accel').length") == 1
    assert page.js("document.querySelectorAll('svg.plot path.thresholded').length") == 4
    assert page.js("document.querySelectorAll('svg.plot line.threshold').length") == 4
    assert page.js("document.querySelectorAll('svg.plot line.event').length") == 5
    # The hostile model_version is shown literally and never became an element.
    assert evil in page.js("document.querySelector('main').innerText")
    assert page.js("document.querySelectorAll('main img').length") == 0
    assert page.js("window.__pwned") is None
    page.goto(srv.url)
    page.wait(f"{ROWS}.length === 19")
    assert page.js("document.querySelectorAll('img').length") == 0
    assert page.errors == []


def test_many_page_loads_in_a_row_do_not_run_out_of_connections(page: Page, serve: Any) -> None:
    # Each page holds an event stream; a browser has ~6 connections per server. Pages left
    # behind must give theirs back, or the 7th load waits for ever.
    srv = serve()
    for i in range(10):
        path, ready = [
            ("", f"{ROWS}.length === 18"),
            ("sites", "document.querySelectorAll('#site-rows tr').length === 5"),
            ("labels", "document.querySelector('#label-rows tr') !== null"),
        ][i % 3]
        page.goto(srv.url + path)
        page.wait(ready, timeout_s=10, what=f"page load {i + 1} ({path or 'alerts'})")
    page.wait("document.getElementById('live').textContent === 'live'", what="stream open")
    assert page.errors == []


def fleet_map(path: Path, frog_m: float) -> None:
    """The fleet's map as the collector would store it: an asset register (a joint every 500 m
    from 12 m, a switch at 2400 m, a frog at ``frog_m``), four runs that saw them and two learned
    features, and a crack alarm at 6700 m on the last run."""
    assets = path.parent / "assets.csv"
    rows = [f"{12 + 500 * k},bolted_joint,left" for k in range(20)]
    rows += ["2400,switch,", f"{frog_m},frog,"]
    assets.write_text("chainage_m,kind,rail\n" + "\n".join(rows) + "\n")
    tm = TrackMap.from_assets(assets)
    peaks = np.array([-1.0, -0.8, -0.6, -0.5])
    seen = [s.chainage_m for s in tm.sites] + [700.5, 6100.2]
    for run in range(4):
        obs = [Observation(x, peaks, "none", "left", 20.0) for x in seen]
        alarms = [(6700.0, "crack", "left")] if run == 3 else []
        tm.observe(obs, (0.0, 10_000.0), alarms=alarms, now=NOW / 1e9 - 3600 * (4 - run))
    tm.mark_known(9000.0)  # a person marked something there a known feature
    write_map(path, "f1", tm, updated_ns=NOW)


def test_phone_layout_and_screenshots(
    page: Page, serve: Any, tmp_path: Path, store_path: Path
) -> None:
    out = Path(os.environ.get("RAILFBG_DASHBOARD_SCREENSHOTS") or tmp_path)
    srv = serve()
    sites = api(srv, "/api/sites")["sites"]
    # One site marked so that the pictures show a mark.
    req = urllib.request.Request(
        srv.url + f"api/sites/{sites[2]['site_id']}/label",
        data=json.dumps(
            {"status": "confirmed_defect", "note": "head check, 12 mm", "by": "ak"}
        ).encode(),
        headers={"Content-Type": "application/json"},
        method="POST",
    )
    urllib.request.urlopen(req, timeout=10).close()
    for i, (status, note) in enumerate(
        (("inspected", "walked 3.8 km, nothing seen"), ("false_alarm", "new weld, ground smooth"))
    ):
        req = urllib.request.Request(
            srv.url + f"api/sites/{sites[i]['site_id']}/label",
            data=json.dumps({"status": status, "note": note, "by": "ak"}).encode(),
            headers={"Content-Type": "application/json"},
            method="POST",
        )
        urllib.request.urlopen(req, timeout=10).close()
    fleet_map(store_path, sites[3]["odometer_m"] + 0.3)
    newest = api(srv, "/api/alerts?kind=break&limit=1")["alerts"][0]["id"]
    # Defect side: 1520 (inspected), 5230 (confirmed), 9902 and the map's own crack at 6700;
    # known side: 3810 (marked false alarm) and 8126 (on the map's frog).
    sites_ready = (
        "document.querySelectorAll('#site-rows tr').length === 4 && "
        "document.querySelectorAll('#known-site-rows tr').length === 2 && "
        "document.querySelectorAll('#feature-rows tr').length === 25"
    )
    shots = {
        "dashboard_alerts.png": ("", f"{ROWS}.length === 18"),
        "dashboard_sites.png": ("sites", sites_ready),
        "dashboard_alert.png": (
            "alerts/" + quote(newest, safe=""),
            "document.querySelectorAll('svg.plot').length === 5",
        ),
        "dashboard_labels.png": ("labels", "document.querySelectorAll('#label-rows tr').length"),
    }
    for name, (path, ready) in shots.items():
        page.viewport(1280, 900)
        page.goto(srv.url + path)
        page.wait(ready, what=name)
        data = page.screenshot(out / name, 1280)
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    # Phone: the alert table turns into cards, nothing scrolls sideways.
    page.viewport(390, 844, mobile=True)
    page.goto(srv.url)
    page.wait(f"{ROWS}.length === 18")
    assert page.js("getComputedStyle(document.querySelector('table.list thead')).display") == "none"
    assert page.js("document.documentElement.scrollWidth") <= 390
    page.screenshot(out / "dashboard_phone_alerts.png", 390, mobile=True, max_h=1500)
    page.goto(srv.url + "sites")
    page.wait(sites_ready)
    assert page.js("document.documentElement.scrollWidth") <= 390
    page.screenshot(out / "dashboard_phone_sites.png", 390, mobile=True, max_h=2400)
    page.goto(srv.url + "alerts/" + quote(newest, safe=""))
    page.wait("document.querySelectorAll('svg.plot').length === 5")
    time.sleep(0.3)
    assert page.js("document.documentElement.scrollWidth") <= 390
    widths = page.js(
        "[...document.querySelectorAll('svg.plot')].map(s => s.getBoundingClientRect().width)"
    )
    assert all(200 < w <= 390 for w in widths), widths
    page.screenshot(out / "dashboard_phone_alert.png", 390, mobile=True)
    assert page.errors == []


def test_early_withdrawn_and_superseded_alerts_are_marked(
    page: Page, serve: Any, store_path: Path
) -> None:
    srv = serve()
    t = time.time_ns()
    early = new_alert("car-0200", 20000.0, stage="early", detected_ns=t)
    final = new_alert(
        "car-0200", 20000.3, kind="crack", revises=early.id, detected_ns=t + 200_000_000
    )
    early2 = new_alert("car-0201", 30000.0, stage="early", detected_ns=t + 10**9)
    withdrawn = new_alert(
        "car-0201", 30000.1, stage="withdrawn", revises=early2.id, detected_ns=t + 12 * 10**8
    )
    insert(store_path, final, early, early2, withdrawn)  # the conclusion stored first
    page.goto(srv.url)
    page.wait(f"{ROWS}.length === 22", what="the 18 demo alerts and the two pairs")

    def row(a: Alert) -> str:
        return f"document.querySelector('#alert-rows tr[data-id={json.dumps(a.id)}]')"

    assert page.js(f"{row(early)}.querySelector('.badge.stage-early').textContent") == "early"
    link = page.js(f"{row(early)}.querySelector('a.stage-superseded').getAttribute('href')")
    assert link == f"/alerts/f1/car-0200/{final.id}"
    assert page.js(f"{row(early)}.classList.contains('superseded')")
    assert page.js(f"{row(early)}.querySelector('td[data-h=Site]').textContent") == "\u2014"
    assert page.js(f"{row(final)}.querySelector('a.stage-concludes') !== null")
    assert page.js(f"{row(withdrawn)}.querySelector('.badge.stage-withdrawn') !== null")
    assert page.js(f"{row(withdrawn)}.classList.contains('withdrawn')")
    # Two on each early alert, one on each conclusion; ordinary final alerts carry none.
    assert page.js("document.querySelectorAll('#alert-rows [class*=stage-]').length") == 6
    page.js(
        "(() => { const s = document.querySelector('select[name=stage]'); s.value = 'early';"
        " s.dispatchEvent(new Event('change', {bubbles: true})); })()"
    )
    page.wait(f"{ROWS}.length === 2", what="only the two early alerts")
    assert page.js("location.search") == "?stage=early"
    # The early alert's page says what concluded it, with a link.
    page.goto(srv.url + f"alerts/{quote(early.id)}")
    page.wait("document.querySelector('a.related') !== null", what="the revised-by link")
    assert page.js("document.querySelector('a.related').getAttribute('href')") == (
        f"/alerts/f1/car-0200/{final.id}"
    )
    assert "final crack" in page.js("document.querySelector('a.related').textContent")
    assert page.errors == []


def test_two_cars_with_one_alert_id_are_two_rows_and_two_pages(
    page: Page, serve: Any, store_path: Path
) -> None:
    t = time.time_ns()
    mine = new_alert("car-0300", 40000.0, alert_id="same-id", detected_ns=t)
    theirs = new_alert("car-0301", 45000.0, kind="crack", alert_id="same-id", detected_ns=t + 1)
    insert(store_path, mine, theirs)
    srv = serve()
    page.goto(srv.url)
    page.wait(f"{ROWS}.length === 20", what="the 18 demo alerts and the two cars' alerts")
    rows = "[...document.querySelectorAll('#alert-rows tr[data-id=\"same-id\"]')]"
    assert page.js(f"{rows}.map(r => r.dataset.key)") == [
        "f1/car-0301/same-id",
        "f1/car-0300/same-id",
    ]
    assert page.js(f"{rows}.map(r => r.querySelector('a').getAttribute('href'))") == [
        "/alerts/f1/car-0301/same-id",
        "/alerts/f1/car-0300/same-id",
    ]
    for vehicle, kind in (("car-0300", "break"), ("car-0301", "crack")):
        page.goto(srv.url + f"alerts/f1/{vehicle}/same-id")
        page.wait("document.querySelectorAll('svg.plot').length === 5", what=f"{vehicle}'s plots")
        text = page.js("document.querySelector('main').innerText")
        assert vehicle in text and kind in text
    # Each has its own site, marked on its own.
    page.goto(srv.url + "sites")
    row = "document.querySelector('tr[data-site=\"f1/car-0301/same-id\"]')"
    page.wait(f"{row} !== null", what="the second car's site row")
    page.js(f"{row}.querySelector('button[data-status=inspected]').click()")
    page.wait(f"{row}.querySelector('.badge.label-inspected') !== null", what="the mark")
    labels = {s["site_id"]: s["label"] for s in api(srv, "/api/sites")["sites"]}
    assert labels["f1/car-0301/same-id"]["status"] == "inspected"
    assert labels["f1/car-0300/same-id"] is None
    assert page.errors == []


def test_known_feature_and_repaired_marks_move_a_site_between_the_sections(
    page: Page, serve: Any, store_path: Path
) -> None:
    srv = serve()
    sites = api(srv, "/api/sites")["sites"]
    write_map(store_path, "f1", TrackMap())  # an empty map: the page says it has no features
    sid = sites[0]["site_id"]
    defect_row = f"document.querySelector('#site-rows tr[data-site=\"{sid}\"]')"
    known_row = f"document.querySelector('#known-site-rows tr[data-site=\"{sid}\"]')"
    page.goto(srv.url + "sites")
    page.wait(f"{defect_row} !== null", what="the site among the defects")
    assert "Fleet f1 map: version 1" in page.js("document.querySelector('.map-state').innerText")
    assert page.js("document.getElementById('feature-rows').closest('table').hidden")
    buttons = page.js(
        f"[...{defect_row}.querySelectorAll('button.mark')].map(b => b.dataset.status)"
    )
    assert buttons == ["inspected", "confirmed_defect", "false_alarm", "known_feature", "repaired"]
    page.js(f"{defect_row}.querySelector('button[data-status=known_feature]').click()")
    page.wait(f"{known_row} !== null && {defect_row} === null", what="the site among the known")
    assert page.js(f"{known_row}.querySelector('.badge.label-known_feature') !== null")
    assert api(srv, f"/api/sites/{quote(sid)}")["side"] == "known"
    page.js(f"{known_row}.querySelector('button[data-status=repaired]').click()")
    page.wait(f"{defect_row} !== null && {known_row} === null", what="back among the defects")
    assert page.js(f"{defect_row}.classList.contains('repaired')")
    # The alert page says where the site stands.
    page.goto(srv.url + "alerts/" + quote(sid))
    page.wait("document.body.innerText.includes('Track map')", what="the alert page")
    assert "defect site" in page.js("document.body.innerText")
    assert page.errors == []


def test_the_known_features_table_filters_by_source(
    page: Page, serve: Any, store_path: Path
) -> None:
    srv = serve()
    fleet_map(store_path, 8126.0)
    page.goto(srv.url + "sites?source=learned")
    rows = "[...document.querySelectorAll('#feature-rows tr')]"
    page.wait(f"{rows}.length === 2", what="the two learned features")
    assert page.js(f"{rows}.map(r => r.dataset.chainage)") == ["700.5", "6100.2"]
    assert "2 of 25 known features" in page.js("document.body.innerText")
    page.js(
        "const s = document.querySelector('select[name=source]'); s.value = 'marked';"
        "s.dispatchEvent(new Event('change', { bubbles: true }))"
    )
    page.wait(f"{rows}.length === 1", what="the marked feature")
    assert page.js("location.search") == "?source=marked"
    assert page.errors == []
