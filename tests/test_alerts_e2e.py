"""End to end over real zenoh on loopback: edge and collector are separate processes.

Every test checks delivery by alert id: the collector's database must hold exactly the ids the
edge committed, no more, no fewer (the primary key makes a second copy impossible, so "once" is
also checked through the collector's duplicate counter and the edge's emptied outbox).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from alerts_helpers.harness import (
    RAILFBG,
    TcpLink,
    collector_stats,
    endpoint,
    free_port,
    ids,
    session,
    start_collector,
    start_edge,
    stored_ids,
    wait_until,
)
from railfbg.alerts import Outbox


def test_alerts_arrive_and_are_acknowledged(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port)
    try:
        edge = start_edge(
            tmp_path / "outbox.db", [endpoint(port)], "--count", "300", "--drain-timeout", "20"
        )
        assert edge.wait(40) == 0, edge.tail()
        assert "drained" in edge.out, edge.tail()
        health = edge.healths()[-1]
        assert health["outbox"]["depth"] == 0
        assert health["counters"]["acked"] == 300
        assert health["counters"]["rejected_acks"] == 0
    finally:
        collector.stop()
    stored = stored_ids(db)
    assert len(stored) == 300
    assert set(stored) == ids("a", 0, 300)
    stats = collector_stats(collector)
    assert stats["stored"] == 300 and stats["rejected"] == {}
    assert Outbox(tmp_path / "outbox.db").ids() == []


def test_collector_killed_and_restarted_mid_stream_loses_nothing(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port)
    edge = start_edge(
        tmp_path / "outbox.db",
        [endpoint(port)],
        *("--count", "600", "--rate", "200", "--drain-timeout", "40"),
    )
    try:
        wait_until(lambda: len(edge.committed()) >= 150, 20, "150 alerts committed")
        collector.kill()  # SIGKILL: no chance to finish its queue or say goodbye
        n_at_kill = len(edge.committed())
        time.sleep(1.0)
        collector = start_collector(db, port)
        assert edge.wait(60) == 0, edge.tail()
        assert "drained" in edge.out, edge.tail()
    finally:
        edge.kill()
        collector.stop()
    assert n_at_kill < 600, "the kill must fall mid-stream"
    stored = stored_ids(db)
    assert len(stored) == 600
    assert set(stored) == ids("a", 0, 600)
    health = edge.healths()[-1]
    assert health["counters"]["resent"] > 0, "alerts sent while the collector was down"
    assert health["outbox"]["depth"] == 0


def test_edge_sigkill_mid_stream_resends_unacked_after_restart(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.db"
    outbox = tmp_path / "outbox.db"
    # No wayside yet (the car is in a dead zone): nothing can be acked, so whatever the edge
    # committed before the SIGKILL must come back from the outbox file.
    edge = start_edge(outbox, [endpoint(port)], "--count", "1000", "--rate", "300")
    wait_until(lambda: len(edge.committed()) >= 150, 20, "150 alerts committed")
    edge.kill()
    printed = set(edge.committed())
    ob = Outbox(outbox)
    held = set(ob.ids())
    ob.close()
    # Every alert whose publish() returned is on disk (one more may have committed unprinted).
    assert printed <= held
    assert len(held) - len(printed) <= 1
    assert len(held) < 1000

    collector = start_collector(db, port)
    try:
        edge2 = start_edge(
            outbox,
            [endpoint(port)],
            *("--start", "1000", "--count", "50", "--drain-timeout", "30"),
        )
        assert edge2.wait(45) == 0, edge2.tail()
        assert "drained" in edge2.out, edge2.tail()
    finally:
        collector.stop()
    stored = stored_ids(db)
    expected = held | ids("a", 1000, 50)
    assert len(stored) == len(expected)
    assert set(stored) == expected


def test_edge_sigkill_while_streaming_to_a_live_collector(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.db"
    outbox = tmp_path / "outbox.db"
    collector = start_collector(db, port)
    try:
        edge = start_edge(outbox, [endpoint(port)], "--count", "2000", "--rate", "400")
        wait_until(lambda: len(edge.committed()) >= 300, 20, "300 alerts committed")
        edge.kill()
        printed = set(edge.committed())
        ob = Outbox(outbox)
        held = set(ob.ids())
        ob.close()
        # What the collector had before the restart, and what the outbox still held, together
        # are every alert committed; after the restart both must end up stored, each once.
        before = set(stored_ids(db))
        assert printed <= before | held
        edge2 = start_edge(outbox, [endpoint(port)], "--drain-timeout", "30")
        assert edge2.wait(45) == 0, edge2.tail()
        assert "drained" in edge2.out, edge2.tail()
    finally:
        collector.stop()
    stored = stored_ids(db)
    assert len(stored) == len(set(stored)) == len(before | held)
    assert set(stored) == before | held
    assert set(stored) <= ids("a", 0, 2000)
    assert printed <= set(stored)


def test_link_cut_then_back_everything_arrives_once(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port)
    link = TcpLink(port)
    edge = start_edge(
        tmp_path / "outbox.db",
        [endpoint(link.port)],
        *("--count", "500", "--rate", "100", "--drain-timeout", "40", "--print-health", "0.1"),
    )
    try:
        wait_until(lambda: len(edge.committed()) >= 100, 20, "100 alerts committed")
        link.cut()
        cut_at = len(edge.committed())
        time.sleep(2.5)
        during = len(edge.committed())
        link.restore()
        assert edge.wait(60) == 0, edge.tail()
        assert "drained" in edge.out, edge.tail()
    finally:
        edge.kill()
        link.close()
        collector.stop()
    assert during - cut_at >= 100, "the edge kept committing during the cut"
    stored = stored_ids(db)
    assert len(stored) == 500
    assert set(stored) == ids("a", 0, 500)
    healths = edge.healths()
    down = [h for h in healths if h["link"] == "down" and h["outbox"]["depth"] > 0]
    assert down, "health must report the link down with alerts waiting"
    assert max(h["outbox"]["depth"] for h in healths) >= 100
    assert healths[-1]["outbox"]["depth"] == 0
    assert healths[-1]["counters"]["resent"] > 0
    stats = collector_stats(collector)
    assert stats["stored"] == 500
    assert stats["rejected"] == {}


def test_history_queryable_and_cli(tmp_path: Path) -> None:
    import subprocess

    port = free_port()
    db = tmp_path / "wayside.db"
    collector = start_collector(db, port)
    try:
        for vehicle in ("v1", "v2"):
            edge = start_edge(
                tmp_path / f"outbox-{vehicle}.db",
                [endpoint(port)],
                *("--vehicle", vehicle, "--prefix", vehicle, "--count", "40"),
                "--drain-timeout",
                "20",
            )
            assert edge.wait(40) == 0, edge.tail()

        def remote(*extra: str) -> list[dict[str, object]]:
            out = subprocess.run(
                [
                    *(*RAILFBG, "alerts", "--connect", endpoint(port)),
                    *("--mode", "peer", "--json", *extra),
                ],
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert out.returncode == 0, out.stderr
            return [json.loads(x) for x in out.stdout.splitlines()]

        everything = remote()
        assert len(everything) == 80
        # Helper alerts: i % 5 == 0 is a break, odometer 1000 + 10 i.
        breaks_v2 = remote("--vehicle", "v2", "--kind", "break")
        assert sorted(a["id"] for a in breaks_v2) == [f"v2-{i:06d}" for i in range(0, 40, 5)]
        window = remote("--vehicle", "v1", "--from-m", "1100", "--to-m", "1200")
        assert sorted(a["id"] for a in window) == [f"v1-{i:06d}" for i in range(10, 21)]
        t_mid = sorted(a["detected_ns"] for a in everything)[40]
        later = remote("--since-ns", str(t_mid))
        assert len(later) == sum(a["detected_ns"] >= t_mid for a in everything)
        # Both vehicles passed the same odometer positions: every site has two vehicles.
        sites = remote("--sites")
        assert len(sites) == 40
        assert all(s["vehicles"] == 2 and s["confirmed"] for s in sites)
        with session(endpoint(port)) as s:
            replies = list(s.get("railfbg/history/**?speed=3", timeout=5))
            assert len(replies) == 1 and replies[0].err is not None
            assert "speed" in replies[0].err.payload.to_string()
            replies = list(s.get("railfbg/history/f1/v2/**?kind=crack;to_m=1100", timeout=5))
            got = sorted(r.ok.payload.to_string() for r in replies if r.ok is not None)
            assert len(got) == 8  # v2 cracks at 1010..1090 m, i = 1..9 without 5
        bad = subprocess.run(
            [*RAILFBG, "alerts", "--db", str(tmp_path / "none.db")],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert bad.returncode == 1 and "none.db" in bad.stderr
    finally:
        collector.stop()
    table = subprocess.run(
        [*RAILFBG, "alerts", "--db", str(db), "--kind", "break"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert table.returncode == 0, table.stderr
    assert len(table.stdout.splitlines()) == 2 + 16
