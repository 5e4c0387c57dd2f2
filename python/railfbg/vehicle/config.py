"""``VehicleConfig``: where the CAN frames come from, which DBC signals carry speed and distance,
and the plausibility limits. The edge TOML embeds it as its ``[vehicle]`` table."""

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

    ``dbc`` is a DBC file (None = the packaged J1939 one); ``*_message``/``*_signal`` name the
    signals used. The speed signal must be in km/h or m/s (its DBC unit says which); the distance
    signal in m or km. ``distance_message`` or ``motion_message`` None means the vehicle does not
    send one. ``source_address`` accepts only frames from that J1939 source address (None: any).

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
    speed_message: str = "CCVS1"
    speed_signal: str = "WheelBasedVehicleSpeed"
    distance_message: str | None = "VDHR"
    distance_signal: str = "HiResTotalVehicleDistance"
    motion_message: str | None = "TCO1"
    motion_signal: str | None = "VehicleMotion"
    direction_signal: str | None = "DirectionIndicator"
    source_address: int | None = None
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
                f"vehicle.bitrate must be an integer 10000..8000000 bit/s, got {self.bitrate!r}"
            )
        if not isinstance(self.bus_kwargs, dict) or not all(
            isinstance(k, str) for k in self.bus_kwargs
        ):
            raise VehicleError(f"vehicle.bus_kwargs must be a table, got {self.bus_kwargs!r}")
        if self.source_address is not None and (
            isinstance(self.source_address, bool)
            or not isinstance(self.source_address, int)
            or not 0 <= self.source_address <= 253
        ):
            raise VehicleError(
                f"vehicle.source_address must be a J1939 address 0..253, "
                f"got {self.source_address!r}"
            )
        _number("stale_s", self.stale_s, 0.01, 60.0)
        _number("max_speed_mps", self.max_speed_mps, 0.1, 200.0)
        _number("max_accel_mps2", self.max_accel_mps2, 0.01, 50.0)
        _number("history_s", self.history_s, 1.0, 3600.0)
        if self.odometry not in ODOMETRY:
            raise VehicleError(f"vehicle.odometry must be one of {ODOMETRY}, got {self.odometry!r}")
        if self.clock not in CLOCKS:
            raise VehicleError(f"vehicle.clock must be one of {CLOCKS}, got {self.clock!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (TOML/JSON-able: TOML has no null, so a None message or signal name is
        written "none" and other None fields, whose default is None, are left out)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in _OPTIONAL_NAMES:
                out[f.name] = "none"
            elif value is not None:
                out[f.name] = dict(value) if isinstance(value, dict) else value
        return out

    @classmethod
    def from_dict(cls, data: Any, where: str = "vehicle") -> VehicleConfig:
        """Build from a plain dict (the ``[vehicle]`` table); unknown keys and wrong types are a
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
        for name in ("stale_s", "max_speed_mps", "max_accel_mps2", "history_s"):
            if isinstance(kwargs.get(name), int) and not isinstance(kwargs[name], bool):
                kwargs[name] = float(kwargs[name])
        try:
            return cls(**kwargs)
        except VehicleError as exc:
            if where != "vehicle":
                raise VehicleError(str(exc).replace("vehicle.", f"{where}.", 1)) from None
            raise


def _text(name: str, value: object) -> None:
    if not isinstance(value, str) or not value.strip():
        raise VehicleError(f"vehicle.{name} must be a non-empty string, got {value!r}")


def _number(name: str, value: object, lo: float, hi: float) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or not lo <= value <= hi
    ):
        raise VehicleError(f"vehicle.{name} must be a number {lo:g}..{hi:g}, got {value!r}")
