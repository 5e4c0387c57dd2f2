"""``VehicleConfig``: where the CAN frames come from, which DBC signals carry speed and distance,
which sender to take them from, and the plausibility limits. The edge TOML embeds it as its
``[vehicle_can]`` table; ``railfbg replay`` and ``railfbg can-info`` read the same table."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from railfbg.errors import RailfbgError

#: The DBC shipped in the wheel (fixtures/vehicle.dbc links to it): J1939 CCVS1, VDHR and TCO1.
DEFAULT_DBC = Path(__file__).with_name("vehicle.dbc")

CLOCKS = ("host", "bus")
_OPTIONAL_NAMES = ("distance_message", "motion_message", "motion_signal", "direction_signal")
#: A message or signal name of "auto": found by SPN / PGN in the DBC (railfbg.vehicle.dbc).
AUTO = "auto"
_SOURCES = ("source_address", "speed_source_address", "distance_source_address",
            "motion_source_address")  # fmt: skip
ODOMETRY = ("auto", "speed")


class VehicleError(RailfbgError, ValueError):
    """A vehicle-bus setting, DBC or log that cannot be used; the message names the field, file
    or signal."""


@dataclass
class VehicleConfig:
    """Settings of the vehicle bus reader.

    ``interface``/``channel``/``bitrate`` and ``bus_kwargs`` go to ``can.Bus`` unchanged
    (socketcan on the car; "virtual" or any other python-can interface by config; ``bitrate`` in
    bit/s, None leaves the interface's own, as socketcan sets it with ``ip link``).

    ``dbc`` is a DBC file (None = the packaged J1939 one). ``*_message``/``*_signal`` name the
    signals used; "auto" (the default) finds them by J1939 parameter whatever the names: the
    signal with the ``SPN`` attribute ``speed_spn`` (84, wheel-based vehicle speed), the first
    of ``distance_spns`` present (917 high-resolution total distance, then 245 total
    distance), motion 1611 and direction 1619, or in a DBC without SPN attributes the signal
    at the parameter's standard J1939-71 place in a message of its PGN. The speed signal's
    unit must be km/h, m/s or mph, the distance's m, km or mi (read from the DBC; known slips
    of J1939 DBCs are corrected with a warning). ``distance_message`` or ``motion_message``
    None (written "none") means the vehicle does not send one.

    ``source_address`` takes every J1939 parameter from that sender only;
    ``speed_source_address`` / ``distance_source_address`` / ``motion_source_address`` set it
    per parameter. Without one, the first sender that delivers a valid value (not a J1939
    "not available" / error code) is chosen and the others are counted and ignored: two
    senders' streams are never mixed. A chosen sender silent for ``sender_timeout_s`` (s) is
    replaced by the next one that delivers a valid value.

    ``stale_s`` (s): no speed frame for this long makes the speed stale. ``max_speed_mps`` (m/s)
    and ``max_accel_mps2`` (m/s^2) bound what is plausible. ``history_s`` (s) is how far back
    :meth:`position_at` can look. ``odometry`` "auto" disciplines the integrated speed with the
    distance message when one arrives; "speed" ignores the distance message for position.
    ``clock`` "host" stamps live frames with the host's ``time.time()`` on reception, "bus" keeps
    the interface's timestamp (logs always use the file's timestamps).
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None
    bus_kwargs: dict[str, Any] = field(default_factory=dict)
    dbc: str | None = None
    speed_message: str = AUTO
    speed_signal: str = AUTO
    speed_spn: int = 84
    distance_message: str | None = AUTO
    distance_signal: str = AUTO
    distance_spns: list[int] = field(default_factory=lambda: [917, 245])
    motion_message: str | None = AUTO
    motion_signal: str | None = AUTO
    direction_signal: str | None = AUTO
    source_address: int | None = None
    speed_source_address: int | None = None
    distance_source_address: int | None = None
    motion_source_address: int | None = None
    sender_timeout_s: float = 2.0
    stale_s: float = 0.5
    max_speed_mps: float = 50.0
    max_accel_mps2: float = 3.0
    history_s: float = 60.0
    odometry: str = "auto"
    clock: str = "host"

    def __post_init__(self) -> None:
        self.validate()

    @property
    def dbc_path(self) -> Path:
        """The DBC file in use."""
        return Path(self.dbc) if self.dbc is not None else DEFAULT_DBC

    def validate(self) -> None:
        """Raise :class:`VehicleError` naming the first bad field."""
        for name in ("interface", "channel", "speed_message", "speed_signal", "distance_signal"):
            _text(name, getattr(self, name))
        for name in ("distance_message", "motion_message", "motion_signal", "direction_signal"):
            value = getattr(self, name)
            if value is not None:
                _text(name, value)
        if self.dbc is not None:
            _text("dbc", self.dbc)
        if self.bitrate is not None and (
            isinstance(self.bitrate, bool)
            or not isinstance(self.bitrate, int)
            or not 10_000 <= self.bitrate <= 8_000_000
        ):
            raise VehicleError(
                f"vehicle_can.bitrate must be an integer 10000..8000000 bit/s, got {self.bitrate!r}"
            )
        if not isinstance(self.bus_kwargs, dict) or not all(
            isinstance(k, str) for k in self.bus_kwargs
        ):
            raise VehicleError(f"vehicle_can.bus_kwargs must be a table, got {self.bus_kwargs!r}")
        for name in _SOURCES:
            sa = getattr(self, name)
            if sa is not None and (
                isinstance(sa, bool) or not isinstance(sa, int) or not 0 <= sa <= 253
            ):
                raise VehicleError(f"vehicle_can.{name} must be a J1939 address 0..253, got {sa!r}")
        _spn("speed_spn", self.speed_spn)
        if not isinstance(self.distance_spns, list) or not self.distance_spns:
            raise VehicleError(
                f"vehicle_can.distance_spns must be a list of SPN numbers, got {self.distance_spns!r}"
            )
        for spn in self.distance_spns:
            _spn("distance_spns", spn)
        _number("sender_timeout_s", self.sender_timeout_s, 0.05, 3600.0)
        _number("stale_s", self.stale_s, 0.01, 60.0)
        _number("max_speed_mps", self.max_speed_mps, 0.1, 200.0)
        _number("max_accel_mps2", self.max_accel_mps2, 0.01, 50.0)
        _number("history_s", self.history_s, 1.0, 3600.0)
        if self.odometry not in ODOMETRY:
            raise VehicleError(
                f"vehicle_can.odometry must be one of {ODOMETRY}, got {self.odometry!r}"
            )
        if self.clock not in CLOCKS:
            raise VehicleError(f"vehicle_can.clock must be one of {CLOCKS}, got {self.clock!r}")

    def source_for(self, kind: str) -> int | None:
        """The configured J1939 source address of ``kind`` ("speed", "distance", "motion"):
        its own setting, else ``source_address``; None = chosen by the reader."""
        own: int | None = getattr(self, f"{kind}_source_address")
        return own if own is not None else self.source_address

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (TOML/JSON-able: TOML has no null, so a None message or signal name is
        written "none" and other None fields, whose default is None, are left out)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in _OPTIONAL_NAMES:
                out[f.name] = "none"
            elif isinstance(value, (dict, list)):
                out[f.name] = type(value)(value)
            elif value is not None:
                out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Any, where: str = "vehicle_can") -> VehicleConfig:
        """Build from a plain dict (the ``[vehicle_can]`` table); unknown keys and wrong types are a
        :class:`VehicleError` naming the field. A "none" string sets an optional name to None
        (TOML cannot write null)."""
        if not isinstance(data, dict):
            raise VehicleError(f"{where} must be a table, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise VehicleError(f"{where}: unknown field(s) {unknown} (known: {sorted(known)})")
        kwargs = dict(data)
        for name in _OPTIONAL_NAMES:
            if isinstance(kwargs.get(name), str) and kwargs[name].lower() == "none":
                kwargs[name] = None
        for name in ("stale_s", "max_speed_mps", "max_accel_mps2", "history_s", "sender_timeout_s"):
            if isinstance(kwargs.get(name), int) and not isinstance(kwargs[name], bool):
                kwargs[name] = float(kwargs[name])
        try:
            return cls(**kwargs)
        except VehicleError as exc:
            if where != "vehicle_can":
                raise VehicleError(str(exc).replace("vehicle_can.", f"{where}.", 1)) from None
            raise


def load_vehicle_table(path: str | Path) -> VehicleConfig:
    """The ``[vehicle_can]`` table of a TOML file (an edge config, or a file holding that table
    only), with a relative ``dbc`` taken from the file's folder. :class:`VehicleError` names
    the file and the field."""
    import sys

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise VehicleError(f"{p}: no such vehicle config file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise VehicleError(f"{p}: not readable TOML ({exc})") from None
    table = data.get("vehicle_can")
    if table is None:
        raise VehicleError(f"{p}: no [vehicle_can] table")
    return VehicleConfig.from_dict(resolve_dbc(table, p.parent), where=f"{p}: vehicle_can")


def resolve_dbc(table: Any, base: Path) -> Any:
    """``table`` with a relative ``dbc`` path made relative to ``base`` (a config file's
    folder), as every path of the edge config is."""
    if isinstance(table, dict) and isinstance(table.get("dbc"), str) and table["dbc"]:
        q = Path(table["dbc"]).expanduser()
        if not q.is_absolute():
            return {**table, "dbc": str(base / q)}
    return table


def _text(name: str, value: object) -> None:
    if not isinstance(value, str) or not value.strip():
        raise VehicleError(f"vehicle_can.{name} must be a non-empty string, got {value!r}")


def _spn(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 524287:
        raise VehicleError(f"vehicle_can.{name} must be SPN numbers 1..524287, got {value!r}")


def _number(name: str, value: object, lo: float, hi: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise VehicleError(f"vehicle_can.{name} must be a number {lo:g}..{hi:g}, got {value!r}")
