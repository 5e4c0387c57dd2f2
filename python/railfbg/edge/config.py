"""The edge computer's one TOML config, validated at start with errors naming the field.

Example (every table but ``[interrogator]`` and ``[alerts]`` is optional)::

    fleet = "fleet-a"
    vehicle = "car-0042"

    [interrogator]
    source = "udp://0.0.0.0:5600"          # or a capture file (.rfbg)
    calibration = "/etc/railfbg/calibration.json"
    pace = "recorded"                      # captures: "recorded" or "max"
    jitter_datagrams = 16
    recv_buffer_mib = 32

    [detector]
    model = "default"                      # the model in the wheel, or a .npz path
    left_column = 2                        # engine columns: set 0 x, y, z, set 1 x, y, z
    right_column = 5
    excerpt_s = 0.5                        # acceleration sent with each alert
    early_alerts = true                    # a break's alert 20 ms after the impact, concluded later

    [vehicle_can]                          # railfbg.vehicle.VehicleConfig; absent: no CAN
    interface = "socketcan"
    channel = "can0"

    [speed]                                # only without [vehicle_can]: a bench's fixed speed
    fixed_mps = 20.0

    [alerts]
    outbox = "/var/lib/railfbg/outbox.sqlite"
    secret_file = "/etc/railfbg/vehicle.key"   # HMAC key (railfbg keys add); or insecure = true
    [alerts.link]                          # railfbg.alerts.LinkConfig
    mode = "client"
    connect = ["tcp/10.0.0.1:7447"]

    [track_map]                            # absent: no track memory (every run meets the line anew)
    path = "/var/lib/railfbg/trackmap.json"  # created at the first run's end
    left_rail = "left"                     # the rail each axle-box side runs over
    right_rail = "right"
    fetch = true                           # get the fleet's map from the wayside (default: with a link)
    checkpoint_s = 600.0                   # save and send what was learned this often while running
    struck = "all"                         # the map's struck calls: "all", "breaks" or "off"

    [health]
    interval_s = 1.0

Relative paths are taken from the config file's folder. Secure by default: ``[alerts]`` needs
``secret_file`` (the vehicle's HMAC secret, hex, as ``railfbg keys add`` writes it) unless it
says ``insecure = true`` (unsigned alerts, and acks believed from anyone).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from railfbg.alerts.link import LinkConfig
from railfbg.detect.memory import STRUCK_FORMS
from railfbg.errors import RailfbgError
from railfbg.vehicle.config import VehicleConfig, VehicleError, resolve_dbc

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# What each [alerts.link] field holds in TOML (LinkConfig's fields).
_LINK_TYPES: dict[str, type] = {
    "mode": str, "connect": list, "listen": list, "config_file": str, "user": str,
    "password": str, "dictionary_file": str, "tls_root_ca": str, "tls_cert": str,
    "tls_key": str, "multicast_scouting": bool, "gossip_scouting": bool, "retry_max_ms": int,
    "extra": dict,
}  # fmt: skip
_TYPE_WORDS = {
    str: "a string",
    list: "a list of strings",
    bool: "true or false",
    int: "an integer",
    dict: 'a table of zenoh config keys ("transport/...") to values',
}


class ConfigError(RailfbgError, ValueError):
    """A config value that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class InterrogatorSection:
    source: str
    calibration: Path
    pace: str = "recorded"
    jitter_datagrams: int = 16
    recv_buffer_mib: float = 32.0
    block_samples: int = 20
    """Output samples per engine block: 20 ms at 1 kHz, so an alert waits at most that long
    for its block to close."""
    queue_blocks: int = 256


@dataclass(frozen=True)
class DetectorSection:
    model: str = "default"
    left_column: int = 2
    right_column: int = 5
    excerpt_s: float = 0.5
    early_alerts: bool = True


@dataclass(frozen=True)
class AlertsSection:
    outbox: Path
    link: LinkConfig = field(default_factory=LinkConfig)
    secret_file: Path | None = None
    heartbeat_interval_s: float = 1.0
    insecure: bool = False


@dataclass(frozen=True)
class TrackMapSection:
    """``[track_map]``: the car's map file, the rail under each side, and whether to fetch the
    fleet's map from the wayside (``railfbg.edge.fleetmap``)."""

    path: Path
    left_rail: str = "left"
    right_rail: str = "right"
    fetch: bool = True
    checkpoint_s: float = 600.0
    """Stream seconds between checkpoints of a long run (the map saved, the observations so
    far sent: a crash loses at most this much learning)."""
    struck: str = "all"
    """Which struck-like-a-feature calls the map makes where it has looked and found nothing
    (railfbg.detect.memory.STRUCK_FORMS): "all", "breaks" (fewer stray alarms, fewer new breaks
    and no struck cracks), "off" (the network alone). docs/detection.md gives what each costs."""


@dataclass(frozen=True)
class EdgeConfig:
    """The whole edge config (see the module doc)."""

    fleet: str
    vehicle: str
    interrogator: InterrogatorSection
    alerts: AlertsSection | None
    detector: DetectorSection = field(default_factory=DetectorSection)
    vehicle_bus: VehicleConfig | None = None
    fixed_speed_mps: float | None = None
    health_interval_s: float = 1.0
    source_file: str = "<dict>"
    track_map: TrackMapSection | None = None

    @classmethod
    def load(cls, path: str | Path, insecure: bool = False) -> EdgeConfig:
        """Read and check a TOML file; ``insecure`` as if ``[alerts]`` said ``insecure = true``."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such config file") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{p}: not readable TOML ({exc})") from None
        return cls.from_dict(data, where=str(p), base=p.parent, insecure=insecure)

    @classmethod
    def from_dict(
        cls,
        data: dict[str, Any],
        where: str = "<dict>",
        base: Path | None = None,
        insecure: bool = False,
    ) -> EdgeConfig:
        """Build and check a config; ``base`` resolves relative paths."""
        root = base or Path.cwd()

        def fail(name: str, msg: str) -> ConfigError:
            return ConfigError(f"{where}: {name}: {msg}")

        def path(name: str, value: Any) -> Path:
            if not isinstance(value, str) or not value:
                raise fail(name, f"must be a path, got {value!r}")
            q = Path(value).expanduser()
            return q if q.is_absolute() else root / q

        def section(name: str, klass: type, raw: Any, required: tuple[str, ...]) -> dict[str, Any]:
            if not isinstance(raw, dict):
                raise fail(name, f"must be a table, got {type(raw).__name__}")
            known = {f.name for f in fields(klass)}
            unknown = sorted(set(raw) - known)
            if unknown:
                raise fail(f"{name}.{unknown[0]}", f"unknown field (known: {sorted(known)})")
            for r in required:
                if r not in raw:
                    raise fail(f"{name}.{r}", "missing")
            return dict(raw)

        top = {"fleet", "vehicle", "interrogator", "detector", "vehicle_can", "speed", "alerts",
               "health", "track_map"}  # fmt: skip
        unknown = sorted(set(data) - top)
        if unknown:
            raise fail(unknown[0], f"unknown table or field (known: {sorted(top)})")
        for name in ("fleet", "vehicle"):
            v = data.get(name)
            if not isinstance(v, str) or not v:
                raise fail(name, "missing (the fleet and vehicle ids used in alert keys)")
        # "vehicle" is the id; the vehicle-bus table is [vehicle_can] (a TOML key cannot be
        # both a string and a table).
        fleet, vehicle = str(data["fleet"]), str(data["vehicle"])

        ri = section(
            "interrogator", InterrogatorSection, data.get("interrogator"), ("source", "calibration")
        )
        ri["calibration"] = path("interrogator.calibration", ri["calibration"])
        src = ri["source"]
        if not isinstance(src, str) or not src:
            raise fail("interrogator.source", "must be udp://host:port or a capture path")
        scheme, sep, _ = src.partition("://")
        if sep and scheme != "udp":
            raise fail(
                "interrogator.source",
                f"{src!r}: unknown scheme {scheme!r} (udp://host:port or a capture path)",
            )
        if not src.startswith("udp://"):
            ri["source"] = str(path("interrogator.source", src))
        if ri.get("pace", "recorded") not in ("recorded", "max"):
            raise fail("interrogator.pace", f"{ri['pace']!r}: expected 'recorded' or 'max'")
        for name in ("jitter_datagrams", "block_samples", "queue_blocks"):
            if name in ri and (not isinstance(ri[name], int) or ri[name] < 1):
                raise fail(f"interrogator.{name}", f"{ri[name]!r} must be an integer >= 1")
        mib = ri.get("recv_buffer_mib", 32.0)
        if not isinstance(mib, (int, float)) or not 0 <= mib <= 1024:
            raise fail("interrogator.recv_buffer_mib", f"{mib!r} must be 0..1024")
        interrogator = InterrogatorSection(**ri)

        rd = section("detector", DetectorSection, data.get("detector", {}), ())
        for name in ("left_column", "right_column"):
            v = rd.get(name)
            if name in rd and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise fail(f"detector.{name}", f"{rd[name]!r} must be a column index >= 0")
        ex = rd.get("excerpt_s", 0.5)
        if not isinstance(ex, (int, float)) or not 0 <= ex <= 1.0:
            raise fail(
                "detector.excerpt_s", f"{ex!r} must be 0..1 s (an alert holds <= 1024 samples)"
            )
        if not isinstance(rd.get("early_alerts", True), bool):
            raise fail("detector.early_alerts", f"{rd['early_alerts']!r} must be true or false")
        if rd.get("model", "default") != "default":
            rd["model"] = str(path("detector.model", rd["model"]))
        detector = DetectorSection(**rd)

        bus = None
        raw_bus = data.get("vehicle_can")
        if raw_bus is not None:
            try:
                bus = VehicleConfig.from_dict(
                    resolve_dbc(raw_bus, root), where=f"{where}: vehicle_can"
                )
            except VehicleError as exc:
                raise ConfigError(str(exc)) from None
        fixed = None
        if "speed" in data:
            sp = data["speed"]
            if not isinstance(sp, dict) or set(sp) - {"fixed_mps"}:
                raise fail("speed", "must be a table with fixed_mps only")
            fixed = sp.get("fixed_mps")
            if not isinstance(fixed, (int, float)) or not (
                math.isfinite(fixed) and 0 <= fixed <= 150
            ):
                raise fail("speed.fixed_mps", f"{fixed!r} must be 0..150 m/s")
            fixed = float(fixed)
            if bus is not None:
                raise fail("speed", "give [vehicle_can] or [speed], not both")

        alerts = None
        if "alerts" in data:
            ra = section("alerts", AlertsSection, data["alerts"], ("outbox",))
            ra["outbox"] = path("alerts.outbox", ra["outbox"])
            if not isinstance(ra.get("insecure", False), bool):
                raise fail("alerts.insecure", f"{ra['insecure']!r} must be true or false")
            if insecure:
                ra["insecure"] = True
            if ra.get("secret_file") is not None:
                # Read (railfbg.alerts.signing.load_secret) by `run --check` with every other
                # file, and at start: a config names files, it does not open them.
                ra["secret_file"] = path("alerts.secret_file", ra["secret_file"])
            elif not ra.get("insecure", False):
                raise fail(
                    "alerts.secret_file",
                    "missing: give the vehicle's key file (railfbg keys add) or insecure = true "
                    "to send unsigned alerts and believe acks from anyone",
                )
            hb = ra.get("heartbeat_interval_s", 1.0)
            if isinstance(hb, bool) or not isinstance(hb, (int, float)) or not 0.05 <= hb <= 3600:
                raise fail("alerts.heartbeat_interval_s", f"{hb!r} must be 0.05..3600 s")
            link = ra.get("link", {})
            if not isinstance(link, dict):
                raise fail("alerts.link", "must be a table")
            known = {f.name for f in fields(LinkConfig)}
            bad = sorted(set(link) - known)
            if bad:
                raise fail(f"alerts.link.{bad[0]}", f"unknown field (known: {sorted(known)})")
            for name, value in link.items():
                want = _LINK_TYPES[name]
                ok = isinstance(value, want) and not (isinstance(value, bool) and want is not bool)
                if ok and isinstance(value, list):
                    ok = all(isinstance(e, str) for e in value)
                if not ok:
                    raise fail(f"alerts.link.{name}", f"{value!r} must be {_TYPE_WORDS[want]}")
            if isinstance(link.get("config_file"), str):
                cf = path("alerts.link.config_file", link["config_file"])
                link = {**link, "config_file": str(cf)}
            try:
                ra["link"] = LinkConfig(**link)
                ra["link"].to_zenoh()
            except (TypeError, ValueError) as exc:
                raise fail("alerts.link", str(exc)) from None
            alerts = AlertsSection(**ra)

        track_map = None
        if "track_map" in data:
            rt = section("track_map", TrackMapSection, data["track_map"], ("path",))
            rt["path"] = path("track_map.path", rt["path"])
            for name in ("left_rail", "right_rail"):
                if rt.get(name, "left") not in ("left", "right"):
                    raise fail(f"track_map.{name}", f"{rt[name]!r}: expected 'left' or 'right'")
            fetch = rt.get("fetch", alerts is not None)
            if not isinstance(fetch, bool):
                raise fail("track_map.fetch", f"{fetch!r} must be true or false")
            if fetch and alerts is None:
                raise fail("track_map.fetch", "needs [alerts] (the link to the wayside)")
            rt["fetch"] = fetch
            cp = rt.get("checkpoint_s", 600.0)
            if isinstance(cp, bool) or not isinstance(cp, (int, float)) or not 1 <= cp <= 86400:
                raise fail("track_map.checkpoint_s", f"{cp!r} must be 1..86400 s")
            rt["checkpoint_s"] = float(cp)
            if rt.get("struck", "all") not in STRUCK_FORMS:
                raise fail("track_map.struck", f"{rt['struck']!r}: expected one of "
                           + ", ".join(repr(f) for f in STRUCK_FORMS))  # fmt: skip
            track_map = TrackMapSection(**rt)

        health = data.get("health", {})
        if not isinstance(health, dict) or set(health) - {"interval_s"}:
            raise fail("health", "must be a table with interval_s only")
        hi = health.get("interval_s", 1.0)
        if not isinstance(hi, (int, float)) or not 0.05 <= hi <= 3600:
            raise fail("health.interval_s", f"{hi!r} must be 0.05..3600 s")
        return cls(
            fleet=fleet,
            vehicle=vehicle,
            interrogator=interrogator,
            alerts=alerts,
            detector=detector,
            vehicle_bus=bus,
            fixed_speed_mps=fixed,
            health_interval_s=float(hi),
            source_file=where,
            track_map=track_map,
        )
