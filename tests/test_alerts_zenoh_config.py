"""Zenoh as its users know it: a zenoh config file is the base and railfbg's fields override
only what they name; RUST_LOG turns zenoh's log on; and cars and a collector in client mode,
each configured from its own zenoh config file, through a router started from
fixtures/zenohd.json5 (a zenoh session in router mode: zenohd is not on PyPI)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from alerts_helpers.edge import make_alert
from alerts_helpers.harness import (
    HERE,
    RAILFBG,
    Proc,
    endpoint,
    free_port,
    stored_ids,
    wait_until,
)
from railfbg.alerts import LinkConfig, Publisher, PublisherConfig


def _get(cfg: object, key: str) -> object:
    return json.loads(cfg.get_json(key))  # type: ignore[attr-defined]


def _client_file(tmp: Path, name: str, connect: str, user: str, password: str) -> Path:
    path = tmp / f"{name}.json5"
    path.write_text(
        "// a zenoh client config as an operator writes it\n"
        "{\n"
        '  mode: "client",\n'
        f'  connect: {{ endpoints: ["{connect}"] }},\n'
        "  scouting: { multicast: { enabled: true }, gossip: { enabled: true } },\n"
        f'  transport: {{ auth: {{ usrpwd: {{ user: "{user}", password: "{password}" }} }} }},\n'
        "}\n"
    )
    return path


def test_the_file_is_the_base_and_fields_override_only_what_they_name(tmp_path: Path) -> None:
    f = _client_file(tmp_path, "c", "tcp/10.0.0.1:7447", "u", "p")
    cfg = LinkConfig(config_file=str(f)).to_zenoh()
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is True
    assert _get(cfg, "scouting/gossip/enabled") is True
    assert LinkConfig(config_file=str(f)).describe() == (
        "mode client, connect tcp/10.0.0.1:7447, listen -"
    )
    # a flag names the mode: the rest of the file stays
    cfg = LinkConfig(config_file=str(f), mode="peer", listen=["tcp/127.0.0.1:0"]).to_zenoh()
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is True
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    cfg = LinkConfig(config_file=str(f), multicast_scouting=False).to_zenoh()
    assert _get(cfg, "scouting/multicast/enabled") is False
    # without a file: railfbg's defaults (peer, no scouting, not listening)
    cfg = LinkConfig().to_zenoh()
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "listen/endpoints") == []
    assert LinkConfig().retry_max_s == 1.0 and LinkConfig(retry_max_ms=300).retry_max_s == 0.3


def test_a_bad_file_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'client', connect: ")
    try:
        LinkConfig(config_file=str(bad)).to_zenoh()
    except ValueError as exc:
        assert str(exc).startswith(f"zenoh config {bad}:")
    else:  # pragma: no cover
        raise AssertionError("a broken zenoh config file was accepted")


def test_cars_and_a_collector_as_clients_from_their_config_files(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("wayside:w-pass\ncar-1:c1-pass\ncar-2:c2-pass\n")
    rport = free_port()
    router = Proc([sys.executable, str(HERE / "router.py"), str(rport), str(users)], "router")
    router.wait_line("router ready", 20)
    db = tmp_path / "wayside.db"
    wayside = _client_file(tmp_path, "wayside", endpoint(rport), "wayside", "w-pass")
    # Proc sets RUST_LOG=error for its children; env(1) puts the user's setting back.
    collector = Proc(
        [
            "env",
            "RUST_LOG=info",
            *RAILFBG,
            "collect",
            "--db",
            str(db),
            "--zenoh-config",
            str(wayside),
            "--insecure",
        ],
        "collector",
    )
    pubs: list[Publisher] = []
    try:
        collector.wait_line("railfbg collect:", 30, stream="err")
        start = next(x for x in collector.err if x.startswith("railfbg collect:"))
        # the file's mode and endpoint, not the CLI's defaults (peer, listen tcp/[::]:7447)
        assert f"mode client, connect {endpoint(rport)}, listen -" in start, start
        # RUST_LOG: zenoh's own log (zenoh's tracing writes it to stdout); the file's
        # multicast scouting is on, as the file says
        assert any("zenoh::net::runtime" in x and "INFO" in x for x in collector.out)
        assert any("Listening scout messages" in x for x in collector.out), collector.tail()
        for car, pw in (("car-1", "c1-pass"), ("car-2", "c2-pass")):
            f = _client_file(tmp_path, car, endpoint(rport), car, pw)
            pub = Publisher(
                PublisherConfig(
                    fleet="f1",
                    vehicle=car,
                    outbox_path=tmp_path / f"outbox-{car}.db",
                    link=LinkConfig(config_file=str(f), retry_max_ms=300),
                    resend_interval_s=0.5,
                )
            )
            pubs.append(pub)
            for i in range(5):
                pub.publish(make_alert("f1", car, car, i))
        for pub in pubs:
            assert pub.flush(30), "the car's outbox did not drain through the router"
        want = {f"{car}-{i:06d}" for car in ("car-1", "car-2") for i in range(5)}
        wait_until(lambda: set(stored_ids(db)) == want, 20, "all alerts stored")
    finally:
        for pub in pubs:
            pub.close()
        collector.stop()
        router.stop()
