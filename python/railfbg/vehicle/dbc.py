"""Reading a vendor's DBC the way an integrator expects: tolerant of the known harmless quirks
cantools refuses, and able to find J1939 parameters by PGN and SPN whatever the message and
signal are called.

Real J1939 DBCs name the same parameter differently (``CCVS1`` or ``CCVS``,
``HiResTotalVehicleDistance`` or ``HghRslutionTotalVehicleDistance``), so the defaults do not use
names: a parameter is the signal whose ``SPN`` attribute (``BA_ "SPN" SG_ ...``, which J1939 DBCs
from Vector and CSS Electronics carry) has that number in a message of the parameter's PGN, or,
in a DBC without SPN attributes, the signal at the parameter's standard J1939-71 position in a
message of that PGN.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from railfbg.vehicle.config import VehicleError

log = logging.getLogger("railfbg.vehicle")


@dataclass(frozen=True)
class Parameter:
    """A J1939-71 parameter: its PGN, standard place in the message (DBC Intel start bit and
    length), and resolution in SI units per bit (m/s or m; 1 for states)."""

    spn: int
    pgn: int
    name: str
    start: int
    length: int
    si_per_bit: float


#: The parameters railfbg reads (J1939-71 / J1939DA).
PARAMETERS: dict[int, Parameter] = {
    p.spn: p
    for p in (
        Parameter(84, 65265, "Wheel-Based Vehicle Speed", 8, 16, 1 / 256 / 3.6),
        Parameter(917, 65217, "High Resolution Total Vehicle Distance", 0, 32, 5.0),
        Parameter(918, 65217, "High Resolution Trip Distance", 32, 32, 5.0),
        Parameter(245, 65248, "Total Vehicle Distance", 32, 32, 125.0),
        Parameter(244, 65248, "Trip Distance", 0, 32, 125.0),
        Parameter(1611, 65132, "Vehicle Motion", 6, 2, 1.0),
        Parameter(1619, 65132, "Direction Indicator", 30, 2, 1.0),
        Parameter(1624, 65132, "Tachograph Vehicle Speed", 48, 16, 1 / 256 / 3.6),
    )
}

#: The J1939 "pseudo message" of signals not placed in any message (Vector's convention): id
#: 0xC0000000, which cantools drops, leaving its VAL_ tables "unused".
INDEPENDENT_SIG_MSG_ID = 0xC0000000


@dataclass(frozen=True)
class LoadedDbc:
    """A parsed DBC and the warnings of its loading (what was skipped and why)."""

    db: Any
    warnings: tuple[str, ...]


def pgn_of(frame_id: int) -> int:
    """The J1939 parameter group number of a 29-bit identifier (PDU1: destination masked)."""
    pgn = (frame_id >> 8) & 0x3FFFF
    if (pgn >> 8) & 0xFF < 240:
        pgn &= 0x3FF00
    return pgn


def load_dbc(path: Path) -> LoadedDbc:
    """Parse ``path`` with cantools (cached per file version). A DBC cantools refuses in
    strict mode for a known harmless reason is loaded anyway, and the returned warnings say
    what was skipped:

    - unused ``VAL_`` entries (the value tables of Vector's VECTOR__INDEPENDENT_SIG_MSG, which
      cantools drops): those entries are left out;
    - any other strict-mode refusal (overlapping or oversized signals in some message): loaded
      with ``strict=False``; the signals railfbg reads are still checked to fit their message.

    :class:`VehicleError` names the file for anything else."""
    try:
        st = path.stat()
    except OSError:
        raise VehicleError(f"{path}: no such DBC file (vehicle_can.dbc)") from None
    loaded = _load(str(path), st.st_mtime_ns, st.st_size)
    for w in loaded.warnings:
        warn_once(w)
    return loaded


_warned: set[str] = set()


def warn_once(text: str) -> None:
    """Log a DBC warning once per process (several codecs read the same DBC)."""
    if text not in _warned:
        _warned.add(text)
        log.warning("%s", text)


_UNUSED_VAL = re.compile(r"VAL_ (\d+) (\w+)")


@lru_cache(maxsize=8)
def _load(path: str, mtime_ns: int, size: int) -> LoadedDbc:
    import cantools

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise VehicleError(f"{path}: cannot read the DBC file: {exc}") from None
    # DBC files are cp1252 by convention (Vector's tools); cantools reads them the same way.
    text = raw.decode("cp1252", errors="replace")
    warnings: list[str] = []
    for _attempt in range(3):
        try:
            db = cantools.database.load_string(text, database_format="dbc", strict=True)
            return LoadedDbc(db, tuple(warnings))
        except (
            Exception
        ) as exc:  # cantools raises its own ParseError/UnsupportedDatabaseFormatError
            reason = str(exc)
        unused = _UNUSED_VAL.findall(reason) if "unused VAL_" in reason else []
        if unused:
            text = _drop_val_entries(text, {(int(i), s) for i, s in unused})
            where = sorted({int(i) for i, _ in unused})
            owner = (
                "VECTOR__INDEPENDENT_SIG_MSG"
                if where == [INDEPENDENT_SIG_MSG_ID]
                else ", ".join(f"message id {i}" for i in where)
            )
            names = ", ".join(s for _, s in unused)
            warnings.append(
                f"{path}: skipped {len(unused)} unused VAL_ entries of {owner} "
                f"({names}): cantools drops that message, railfbg does not need them"
            )
            continue
        try:
            db = cantools.database.load_string(text, database_format="dbc", strict=False)
        except Exception:
            raise VehicleError(f"{path}: not a valid DBC file: {_first_line(reason)}") from None
        warnings.append(
            f"{path}: loaded without cantools' strict checks ({_first_line(reason)}); the "
            "signals railfbg reads are checked to fit their messages"
        )
        return LoadedDbc(db, tuple(warnings))
    raise VehicleError(f"{path}: not a valid DBC file: {_first_line(reason)}")


def _first_line(text: str) -> str:
    return text.strip().splitlines()[0] if text.strip() else "unknown error"


def _drop_val_entries(text: str, entries: set[tuple[int, str]]) -> str:
    out = []
    for line in text.splitlines(keepends=True):
        parts = line.split(None, 3) if line.startswith("VAL_ ") else []
        if len(parts) >= 3 and parts[1].isdigit() and (int(parts[1]), parts[2]) in entries:
            continue
        out.append(line)
    return "".join(out)


def spn_of(signal: Any) -> int | None:
    """The ``SPN`` attribute of a cantools signal, None if it has none (or 0, the usual
    default of that attribute)."""
    dbc = getattr(signal, "dbc", None)
    attrs = getattr(dbc, "attributes", None) or {}
    attr = attrs.get("SPN")
    if attr is None:
        return None
    try:
        value = int(attr.value)
    except (TypeError, ValueError):
        return None
    return value or None


def find_parameter(
    db: Any, spn: int, source_address: int | None = None
) -> tuple[Any, Any, str] | None:
    """The (message, signal, how) that carries ``spn`` in ``db``, or None.

    Looked for, in order: a signal with that ``SPN`` attribute; for a parameter in
    :data:`PARAMETERS`, the signal at its standard position in a message of its PGN. When
    several messages qualify (one per sender, as K_CCVS/CCVS in Vector's J1939 DBC) the one
    whose identifier has ``source_address`` is preferred, else the first in the file. ``how``
    says which rule found it (for messages to the user)."""
    hits: list[tuple[Any, Any, str]] = []
    for msg in db.messages:
        for sig in msg.signals:
            if spn_of(sig) == spn:
                hits.append((msg, sig, f"SPN {spn} attribute"))
    param = PARAMETERS.get(spn)
    if not hits and param is not None:
        for msg in db.messages:
            if not msg.is_extended_frame or pgn_of(msg.frame_id) != param.pgn:
                continue
            for sig in msg.signals:
                if (
                    sig.byte_order == "little_endian"
                    and sig.start == param.start
                    and sig.length == param.length
                ):
                    hits.append((msg, sig, f"PGN {param.pgn} standard position of SPN {spn}"))
    if not hits:
        return None
    if source_address is not None:
        for hit in hits:
            if hit[0].frame_id & 0xFF == source_address:
                return hit
    return hits[0]
