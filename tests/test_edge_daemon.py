"""``railfbg run`` as a daemon: signed end to end, start errors, signals in every state, and the
config and CAN-log errors that used to be tracebacks. Real processes, sockets and files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from alerts_helpers.edge import make_alert
from alerts_helpers.harness import (
    Proc,
    collector_stats,
    endpoint,
    free_port,
    start_collector,
    stored_ids,
    wait_until,
)
from railfbg.alerts import Outbox
from railfbg.alerts.signing import load_secret
from test_edge import break_capture, eager_model  # noqa: F401  (fixtures)

CAL = Path(__file__).resolve().parents[1] / "fixtures" / "ingest-calibration.json"
RUN = [sys.executable, "-m", "railfbg.cli"]


def cli(*args: str | Path, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*RUN, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def toml(tmp: Path, source: str, alerts: str = "", extra: str = "", name: str = "e.toml") -> Path:
    p = tmp / name
    p.write_text(
        f'fleet = "f1"\nvehicle = "car-1"\n[interrogator]\nsource = "{source}"\n'
        f'calibration = "{CAL}"\n{extra}\n'
        + ("[speed]\nfixed_mps = 10.0\n" if "[vehicle_can]" not in extra else "")
        + alerts
    )
    return p


def keys(tmp: Path) -> tuple[Path, Path]:
    """A key file and a car secret made by `railfbg keys add`."""
    r = cli("keys", "add", "--keys", tmp / "keys.json", "--fleet", "f1", "--vehicle", "car-1",
            "--secret-out", tmp / "car-1.key")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return tmp / "keys.json", tmp / "car-1.key"


def test_signed_alerts_arrive_through_railfbg_run(
    break_capture: tuple[Path, Path],  # noqa: F811
    eager_model: Path,  # noqa: F811  (the break is called whatever the shipped operating point)
    tmp_path: Path,
) -> None:
    cap, cal = break_capture
    key_file, secret = keys(tmp_path)
    assert oct(secret.stat().st_mode & 0o777) == "0o600"
    assert oct(key_file.stat().st_mode & 0o777) == "0o600"
    # The file holds hex text; the key is the bytes it spells (the bug used the text).
    assert load_secret(secret) == bytes.fromhex(secret.read_text().strip())
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port, "--keys", str(key_file))
    cfg = tmp_path / "car.toml"
    cfg.write_text(
        f'fleet = "f1"\nvehicle = "car-1"\n[interrogator]\nsource = "{cap}"\n'
        f'calibration = "{cal}"\npace = "max"\n[speed]\nfixed_mps = 10.0\n'
        f'[detector]\nmodel = "{eager_model}"\n'
        f'[alerts]\noutbox = "outbox.sqlite"\nsecret_file = "{secret}"\n'
        f'[alerts.link]\nconnect = ["{endpoint(port)}"]\n'
    )
    try:
        r = cli("run", cfg, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        detections = [
            json.loads(x)["id"] for x in r.stderr.splitlines() if '"event": "detection"' in x
        ]
        assert detections
        wait_until(lambda: set(stored_ids(db)) >= set(detections), 10, "the alerts stored")
    finally:
        collector.stop()
    stats = collector_stats(collector)
    assert stats["rejected"] == {} and stats["stored"] == len(detections)
    assert sorted(stored_ids(db)) == sorted(detections)


def test_an_unsigned_edge_and_an_open_collector_refuse_to_start(tmp_path: Path) -> None:
    cfg = toml(tmp_path, "udp://127.0.0.1:0", '[alerts]\noutbox = "o.sqlite"\n')
    r = cli("run", cfg, "--check")
    assert r.returncode == 1 and "alerts.secret_file: missing" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert cli("run", cfg, "--check", "--insecure").returncode == 0
    (tmp_path / "bad.key").write_text("not hex\n")
    bad = toml(tmp_path, "udp://127.0.0.1:0", '[alerts]\noutbox = "o.sqlite"\n'
               f'secret_file = "{tmp_path / "bad.key"}"\n', name="bad.toml")  # fmt: skip
    r = cli("run", bad, "--check")
    assert r.returncode == 1 and "alerts.secret_file" in r.stderr and "hex" in r.stderr
    r = cli("collect", "--db", tmp_path / "w.db")
    assert r.returncode == 2 and "--keys" in r.stderr and "--insecure" in r.stderr
    assert not (tmp_path / "w.db").exists()


def test_collect_listens_on_loopback_by_default(tmp_path: Path) -> None:
    key_file, _ = keys(tmp_path)
    proc = Proc([*RUN, "collect", "--db", str(tmp_path / "w.db"), "--keys", str(key_file)], "c")
    try:
        proc.wait_line("railfbg collect:", 20, stream="err")
        ready = next(x for x in proc.err if "ready" in x)
        assert "tcp/127.0.0.1:7447" in ready and "signed: yes (1 vehicle keys" in ready
    finally:
        assert proc.stop(timeout_s=5) == 0


@pytest.mark.parametrize(
    ("source", "extra", "message"),
    [
        ("missing.rfbg", "", "missing.rfbg"),
        ("udp://999.1.1.1:99999", "", "udp://999.1.1.1:99999"),
        ("udp://127.0.0.1:0", '[vehicle_can]\ninterface = "no_such_iface"\nchannel = "x"',
         "no_such_iface"),
    ],
)  # fmt: skip
def test_a_start_error_exits_1_at_once_with_one_line(
    tmp_path: Path, source: str, extra: str, message: str
) -> None:
    # With [alerts], so that a publisher (a zenoh session, threads) is open when it fails.
    alerts = f'[alerts]\noutbox = "o.sqlite"\ninsecure = true\n[alerts.link]\nconnect = ["{endpoint(free_port())}"]\n'
    r = cli("run", toml(tmp_path, source, alerts, extra), timeout=30)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr


def _started(p: subprocess.Popen[str]) -> None:
    """Read the daemon's log up to its "started" line (an outbox_resend line may come first)."""
    assert p.stderr is not None
    seen = []
    for _ in range(20):
        line = p.stderr.readline()
        seen.append(line)
        if '"started"' in line:
            return
        if not line:
            break
    p.kill()
    raise AssertionError(f"no started line: {seen}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_stops_within_5_s_with_a_dead_link_and_alerts_to_drain(
    tmp_path: Path, sig: signal.Signals
) -> None:
    # The outbox holds alerts from an earlier run and the wayside is unreachable: the drain
    # can never finish, and the signal must still end the daemon.
    outbox = tmp_path / "o.sqlite"
    ob = Outbox(outbox)
    ob.add([make_alert("f1", "car-1", "old", i) for i in range(50)])
    ob.close()
    alerts = (f'[alerts]\noutbox = "{outbox}"\ninsecure = true\n'
              f'[alerts.link]\nconnect = ["{endpoint(free_port())}"]\n')  # fmt: skip
    p = subprocess.Popen(
        [*RUN, "run", str(toml(tmp_path, "udp://127.0.0.1:0", alerts))],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _started(p)
        t0 = time.monotonic()
        os.kill(p.pid, sig)
        p.wait(timeout=5)  # the bound
        assert time.monotonic() - t0 < 5
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1  # stopped, but the outbox could not be drained: not 0
    ob = Outbox(outbox)
    assert len(ob) == 50  # nothing lost: they wait for the next start
    ob.close()


def test_stops_within_5_s_while_idle_without_alerts(tmp_path: Path) -> None:
    p = subprocess.Popen(
        [*RUN, "run", str(toml(tmp_path, "udp://127.0.0.1:0"))], stderr=subprocess.PIPE, text=True
    )
    try:
        _started(p)
        os.kill(p.pid, signal.SIGTERM)
        assert p.wait(timeout=5) == 0
    finally:
        if p.poll() is None:
            p.kill()


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ("[alerts.link]\nextra = 5", "alerts.link.extra"),
        ('[alerts.link]\nconnect = "tcp/1.2.3.4:7447"', "alerts.link.connect"),
        ("[alerts.link]\nmulticast_scouting = 1", "alerts.link.multicast_scouting"),
        ("[alerts.link]\nretry_max_ms = true", "alerts.link.retry_max_ms"),
        ("[detector]\nleft_column = true", "detector.left_column"),
        ("[detector]\nright_column = 1.5", "detector.right_column"),
    ],
)
def test_config_type_errors_are_one_line_naming_the_field(
    tmp_path: Path, change: str, field: str
) -> None:
    body = '[alerts]\noutbox = "o.sqlite"\ninsecure = true\n' if "alerts" in change else ""
    if change.startswith("[detector]"):
        cfg = toml(tmp_path, "udp://127.0.0.1:0", body, change)
    else:
        cfg = toml(tmp_path, "udp://127.0.0.1:0", body + change + "\n")
    r = cli("run", cfg, "--check")
    assert r.returncode == 1, r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in r.stderr


def test_replay_refuses_a_negative_column() -> None:
    cap = CAL.parent / "ingest-small.rfbg"
    r = cli("replay", cap, "--calibration", CAL, "--left-column", "-1")
    assert r.returncode == 2 and "--left-column" in r.stderr and "-1" in r.stderr


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("junk.blf", os.urandom(2000)),
        ("junk.log", bytes(range(256)) * 8),
        ("junk.asc", b"date Mon Jan 1\nbase hex\n 1.0 1 12x Rx d 8 ZZ ZZ\n" * 3 + b"\xff\xfe"),
        ("junk.csv", b"timestamp,arbitration_id\nx,y,z\n"),
    ],
)
def test_a_junk_can_log_is_one_line_in_can_info_and_replay(
    tmp_path: Path, name: str, content: bytes
) -> None:
    log = tmp_path / name
    log.write_bytes(content)
    cap = CAL.parent / "ingest-small.rfbg"
    for args in (("can-info", log), ("replay", cap, "--calibration", CAL, "--can-log", log)):
        r = cli(*args)
        assert "Traceback" not in r.stderr, r.stderr
        if r.returncode != 0:  # a reader may also find nothing to decode: then no error at all
            assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1
            assert str(log) in r.stderr
