"""The vehicle bus: speed and odometry from CAN frames (python-can + a cantools DBC).

``VehicleCodec`` decodes and encodes the configured J1939 parameters (wheel-based speed SPN 84,
distance SPN 917 or 245, motion SPN 1611/1619, found by SPN or PGN in any J1939 DBC;
``fixtures/vehicle.dbc`` by default); ``encode_speed``, ``encode_distance``, ``encode_motion``
and ``play`` send them from simulators. ``Odometer`` turns frames into speed, position and
status, from one chosen sender per parameter; ``VehicleBus`` does it live on a reader thread,
``read_log`` from a log file. See docs/vehicle.md for the signals, statuses and odometry rules.

The names are imported on first use (PEP 562), so that ``railfbg --help`` and the config
loaders do not pay for python-can, cantools and numpy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from railfbg.vehicle.bus import VehicleBus, VehicleTrack, iter_log, read_log
    from railfbg.vehicle.codec import (
        Reading,
        SignalField,
        Undecodable,
        VehicleCodec,
        default_codec,
        encode_distance,
        encode_motion,
        encode_speed,
        play,
    )
    from railfbg.vehicle.config import DEFAULT_DBC, VehicleConfig, VehicleError
    from railfbg.vehicle.odometer import (
        FRESH,
        IMPLAUSIBLE,
        STALE,
        Odometer,
        SpeedSource,
        VehicleCounters,
        VehicleState,
    )

# Public name -> the submodule that defines it.
_WHERE: dict[str, str] = {
    "DEFAULT_DBC": "config",
    "FRESH": "odometer",
    "IMPLAUSIBLE": "odometer",
    "Odometer": "odometer",
    "Reading": "codec",
    "STALE": "odometer",
    "SignalField": "codec",
    "SpeedSource": "odometer",
    "Undecodable": "codec",
    "VehicleBus": "bus",
    "VehicleCodec": "codec",
    "VehicleConfig": "config",
    "VehicleCounters": "odometer",
    "VehicleError": "config",
    "VehicleState": "odometer",
    "VehicleTrack": "bus",
    "default_codec": "codec",
    "encode_distance": "codec",
    "encode_motion": "codec",
    "encode_speed": "codec",
    "iter_log": "bus",
    "play": "codec",
    "read_log": "bus",
}

__all__ = [
    "DEFAULT_DBC",
    "FRESH",
    "IMPLAUSIBLE",
    "STALE",
    "Odometer",
    "Reading",
    "SignalField",
    "SpeedSource",
    "Undecodable",
    "VehicleBus",
    "VehicleCodec",
    "VehicleConfig",
    "VehicleCounters",
    "VehicleError",
    "VehicleState",
    "VehicleTrack",
    "default_codec",
    "encode_distance",
    "encode_motion",
    "encode_speed",
    "iter_log",
    "play",
    "read_log",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'railfbg.vehicle' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"railfbg.vehicle.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
