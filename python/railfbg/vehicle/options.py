"""The vehicle-bus options shared by ``railfbg can-info``, ``replay`` (and the settings ``run``
reads from ``[vehicle_can]``): one grammar, one config, whatever the command."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from railfbg.vehicle.config import (
    AUTO,
    VehicleConfig,
    VehicleError,
    load_vehicle_table,
)


def _address(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a J1939 address (0..253, 0x31): {text!r}") from None
    if not 0 <= value <= 253:
        raise argparse.ArgumentTypeError(f"J1939 addresses are 0..253, got {text!r}")
    return value


def add_vehicle_args(
    p: argparse.ArgumentParser, *, log: bool = True, old_names: bool = False
) -> None:
    """Add ``--vehicle-config``, ``--dbc``, the signal choices, the sender and, for commands
    that read a CAN log (``log``), ``--can-offset-s``. ``old_names`` keeps can-info's former
    ``--speed``/``--distance`` as hidden aliases (``replay --speed`` was m/s: not here)."""
    g = p.add_argument_group(
        "vehicle bus (CAN)",
        "Settings of the edge config's [vehicle_can] table; options given here override it.",
    )
    g.add_argument(
        "--vehicle-config",
        type=Path,
        metavar="TOML",
        help="a TOML file with a [vehicle_can] table (an edge config works)",
    )
    g.add_argument("--dbc", type=Path, help="DBC file (default: the packaged J1939 one)")
    g.add_argument(
        "--speed-signal",
        metavar="MSG.SIGNAL",
        help='speed signal, or "auto": found by SPN 84 (default)',
    )
    if old_names:
        g.add_argument("--speed", dest="speed_signal", help=argparse.SUPPRESS)
    g.add_argument(
        "--distance-signal",
        metavar="MSG.SIGNAL",
        help='distance signal, "auto" (SPN 917, then 245; default) or "none"',
    )
    if old_names:
        g.add_argument("--distance", dest="distance_signal", help=argparse.SUPPRESS)
    g.add_argument(
        "--motion-message",
        metavar="MSG",
        help='motion/direction message, "auto" (SPN 1611/1619; default) or "none"',
    )
    g.add_argument(
        "--source-address",
        type=_address,
        metavar="SA",
        help="take every parameter from this J1939 sender only (0..253, 0x00 ...)",
    )
    g.add_argument("--stale-s", type=float, metavar="S", help="speed stale after this gap (s)")
    if log:
        g.add_argument(
            "--can-offset-s",
            type=float,
            default=0.0,
            metavar="S",
            help="add this to the CAN log's timestamps (a logger with another clock)",
        )


def vehicle_config(args: argparse.Namespace) -> VehicleConfig:
    """The config the options describe: ``--vehicle-config``'s [vehicle_can] table (or the
    defaults), with each option given on the command line replacing its field.
    :class:`VehicleError` names the bad option."""
    base = (
        load_vehicle_table(args.vehicle_config)
        if getattr(args, "vehicle_config", None) is not None
        else VehicleConfig()
    )
    table: dict[str, Any] = base.to_dict()
    if getattr(args, "dbc", None) is not None:
        table["dbc"] = str(args.dbc)
    for opt, msg_key, sig_key, optional in (
        ("speed_signal", "speed_message", "speed_signal", False),
        ("distance_signal", "distance_message", "distance_signal", True),
    ):
        value = getattr(args, opt, None)
        if value is None:
            continue
        flag = "--" + opt.replace("_", "-")
        if value.lower() in (AUTO, "none"):
            if value.lower() == "none" and not optional:
                raise VehicleError(f"{flag}: the speed signal cannot be none")
            table[msg_key] = value.lower()
            if value.lower() == AUTO:
                table[sig_key] = AUTO
            continue
        msg, dot, sig = value.partition(".")
        if not dot or not msg or not sig:
            raise VehicleError(f'{flag} must be MESSAGE.SIGNAL, "auto" or "none", got {value!r}')
        table[msg_key], table[sig_key] = msg, sig
    motion = getattr(args, "motion_message", None)
    if motion is not None:
        table["motion_message"] = motion
        if motion.lower() not in (AUTO, "none"):
            table.setdefault("motion_signal", AUTO)
    if getattr(args, "source_address", None) is not None:
        table["source_address"] = args.source_address
    if getattr(args, "stale_s", None) is not None:
        table["stale_s"] = args.stale_s
    return VehicleConfig.from_dict(table, where="options")
