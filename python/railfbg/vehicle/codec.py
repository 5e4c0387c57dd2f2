"""CAN frames <-> speed, distance and motion readings, laid out by a DBC (cantools).

cantools parses the DBC and gives each signal's layout; decoding the two or three signals we need
then reads them straight out of the payload integer (one ``int.from_bytes``, a shift and a mask
per signal) instead of ``Message.decode``, which decodes every signal of the message (the tests
check both give the same raw values for random payloads, both byte orders, signed and unsigned).
Multiplexed and float signals go through cantools.

J1939 messages (VFrameFormat J1939PG in the DBC) are matched by their parameter group number:
the priority bits and the source address of the identifier are not part of the match (each
reading carries its sender's ``source``; the odometer picks one sender per parameter), and their parameters' reserved / error /
not-available codes are recognised (J1939-71 5.1.4: for a parameter of n bytes the top byte
0xFB..0xFD is reserved, 0xFE error, 0xFF not available; 2-bit states: 2 error, 3 not available).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import can

from railfbg.vehicle.config import AUTO, VehicleConfig, VehicleError
from railfbg.vehicle.dbc import (
    PARAMETERS,
    find_parameter,
    load_dbc,
    pgn_of,
    spn_of,
    warn_once,
)

if TYPE_CHECKING:
    from cantools.database.can import Message as DbcMessage
else:
    DbcMessage = Any

log = logging.getLogger("railfbg.vehicle")

SPEED, DISTANCE, MOTION = "speed", "distance", "motion"

# SI = DBC value * mul / div for each unit a speed or distance signal may carry in its DBC (km/h
# is divided by 3.6, not multiplied by 1/3.6: that is not exact in binary).
_KMH = (1.0, 3.6)
_SPEED_UNITS = {"km/h": _KMH, "kph": _KMH, "kmh": _KMH, "m/s": (1.0, 1.0), "mph": (0.44704, 1.0)}
_DISTANCE_UNITS = {"m": (1.0, 1.0), "km": (1000.0, 1.0), "mi": (1609.344, 1.0)}


@dataclass(slots=True)
class Reading:
    """One decoded frame of a configured message.

    ``kind`` is "speed", "distance" or "motion"; ``t`` its timestamp (s). ``value`` is the speed
    (m/s) or distance (m), None for motion frames and whenever ``problem`` is set. ``problem`` is
    a J1939 code ("not available", "error", "reserved") or None. ``moving`` and ``reverse`` come
    from the motion message (None when not sent or not available). ``source`` is the J1939 source
    address of the sender (None for a non-J1939 message). Read-only by convention
    (not frozen: one is made per frame, and a frozen dataclass is three times slower to make).
    """

    kind: str
    t: float
    value: float | None = None
    raw: int = 0
    problem: str | None = None
    moving: bool | None = None
    reverse: bool | None = None
    source: int | None = None


@dataclass(frozen=True)
class Undecodable:
    """A frame with a configured identifier that could not be decoded: ``reason`` is short and
    fixed per cause (it keys a counter), ``detail`` says what was seen."""

    kind: str
    t: float
    reason: str
    detail: str


class SignalField:
    """Where one signal sits in its message (from cantools' layout), read without cantools.

    ``scale``/``offset`` are the DBC's; ``unit`` (mul, div) turns the DBC unit into SI (m/s,
    m) as value * mul / div."""

    __slots__ = (
        "div",
        "j1939",
        "length",
        "little",
        "mask",
        "mul",
        "name",
        "offset",
        "scale",
        "shift",
        "signed",
        "size",
    )

    def __init__(
        self,
        message: DbcMessage,
        name: str,
        where: str,
        unit: tuple[float, float] = (1.0, 1.0),
    ) -> None:
        try:
            sig = message.get_signal_by_name(name)
        except KeyError:
            names = sorted(s.name for s in message.signals)
            raise VehicleError(
                f"message {message.name!r} has no signal {name!r} ({where}); it has {names}"
            ) from None
        if sig.is_float or sig.multiplexer_ids:
            raise VehicleError(
                f"signal {message.name}.{name} ({where}) is a float or multiplexed signal, "
                "which the vehicle reader does not support"
            )
        self.name = name
        self.size = message.length
        self.length = sig.length
        self.mask = (1 << sig.length) - 1
        self.signed = sig.is_signed
        self.scale = float(sig.scale)
        self.offset = float(sig.offset)
        self.mul, self.div = unit
        self.j1939 = message.protocol == "j1939"
        self.little = sig.byte_order == "little_endian"
        if self.little:
            self.shift = sig.start
        else:
            # DBC Motorola start bit is the MSB in "sawtooth" numbering; count from the first
            # byte's MSB instead, then the LSB's distance from the end of the big-endian integer.
            msb = 8 * (sig.start // 8) + (7 - sig.start % 8)
            self.shift = 8 * self.size - msb - sig.length
        if self.shift < 0 or (self.little and self.shift + self.length > 8 * self.size):
            raise VehicleError(f"signal {message.name}.{name} does not fit its {self.size} bytes")

    def raw(self, data: bytes | bytearray) -> int:
        """The raw (unscaled) value; ``data`` holds at least ``size`` bytes."""
        word = int.from_bytes(
            data if len(data) == self.size else data[: self.size],
            "little" if self.little else "big",
        )
        raw = (word >> self.shift) & self.mask
        if self.signed and raw >> (self.length - 1):
            raw -= 1 << self.length
        return raw

    def problem(self, raw: int) -> str | None:
        """The J1939 reserved/error/not-available code of ``raw``, or None for a value."""
        if not self.j1939 or self.signed:
            return None
        if self.length == 2:
            return {2: "error", 3: "not available"}.get(raw)
        if self.length == 4:
            return {14: "error", 15: "not available"}.get(raw)
        if self.length % 8 == 0:
            top = raw >> (self.length - 8)
            if top == 0xFF:
                return "not available"
            if top == 0xFE:
                return "error"
            if top >= 0xFB:
                return "reserved"
            return None
        return "not available" if raw == self.mask else None

    @property
    def resolution(self) -> float:
        """One raw step in SI units."""
        return abs(self.to_unit(self.scale))

    def to_unit(self, value_dbc: float) -> float:
        """A value in the DBC's unit in SI."""
        return value_dbc * self.mul / self.div

    def from_si(self, value_si: float) -> float:
        """A value in SI in the DBC's unit."""
        return value_si * self.div / self.mul

    def si(self, raw: int) -> float:
        """The SI value of ``raw``."""
        return self.to_unit(raw * self.scale + self.offset)

    def to_raw(self, value_si: float) -> int:
        """The nearest raw value of ``value_si``; VehicleError if it does not fit the signal."""
        raw = round((self.from_si(value_si) - self.offset) / self.scale)
        if self.signed:
            lo, hi = -(1 << (self.length - 1)), (1 << (self.length - 1)) - 1
        else:
            lo, hi = 0, self.mask
        if not lo <= raw <= hi:
            raise VehicleError(f"{value_si!r} does not fit signal {self.name} (raw {raw})")
        return raw


class _Reader:
    """A configured message as the decoder reads it: the value signals (with the kind each
    gives) and the motion signals, when one message carries several."""

    __slots__ = ("kind", "length", "message", "moving", "name", "simple", "values")

    def __init__(self, kind: str, message: DbcMessage) -> None:
        self.kind = kind
        self.message = message
        self.name: str = message.name
        self.length: int = message.length
        self.values: list[tuple[str, SignalField]] = []
        self.moving: tuple[SignalField | None, SignalField | None] | None = None
        self.simple: SignalField | None = None

    def seal(self) -> None:
        """Pick the one-signal fast path when it applies."""
        self.simple = self.values[0][1] if len(self.values) == 1 and not self.moving else None


_pgn = pgn_of


class VehicleCodec:
    """Decodes frames of the configured messages into :class:`Reading`, and encodes them.

    Raises :class:`VehicleError` naming the file, message or signal if the DBC cannot be read or
    lacks what the config names.
    """

    def __init__(self, config: VehicleConfig | None = None) -> None:
        self.config = config if config is not None else VehicleConfig()
        path = self.config.dbc_path
        loaded = load_dbc(path)
        self.db = loaded.db
        #: What loading and resolving the DBC corrected or skipped, one line each (also logged).
        self.warnings: list[str] = list(loaded.warnings)
        #: kind -> "MESSAGE.SIGNAL (how it was found)", for can-info and run --check.
        self.found: dict[str, str] = {}
        cfg = self.config
        self._by_kind: dict[str, SignalField] = {}
        self._kind_msg: dict[str, DbcMessage] = {}
        self._motion: tuple[SignalField | None, SignalField | None] | None = None
        # lookups: J1939 messages by PGN, others by exact identifier (standard / extended)
        self._pgn: dict[int, _Reader] = {}
        self._ext: dict[int, _Reader] = {}
        self._std: dict[int, _Reader] = {}
        speed = self._resolve(SPEED, cfg.speed_message, cfg.speed_signal, [cfg.speed_spn])
        if speed is None:  # pragma: no cover - _resolve raises for the speed
            raise VehicleError(f"{path}: no speed signal")
        msg, name, spn = speed
        self._add(SPEED, msg, self._field(msg, name, "vehicle_can.speed_signal", spn))
        if cfg.distance_message is not None:
            dist = self._resolve(
                DISTANCE, cfg.distance_message, cfg.distance_signal, list(cfg.distance_spns)
            )
            if dist is not None:
                msg, name, spn = dist
                self._add(DISTANCE, msg, self._field(msg, name, "vehicle_can.distance_signal", spn))
        if cfg.motion_message is not None:
            self._resolve_motion()
        for table in (self._pgn, self._ext, self._std):
            for reader in table.values():
                reader.seal()
        for w in self.warnings[len(loaded.warnings) :]:
            warn_once(w)

    def _add(self, kind: str, message: DbcMessage, field: SignalField | None) -> None:
        j1939 = _j1939(message)
        if j1939:
            table, key = self._pgn, _pgn(message.frame_id)
        elif message.is_extended_frame:
            table, key = self._ext, message.frame_id
        else:
            table, key = self._std, message.frame_id
        reader = table.get(key)
        if reader is not None and reader.message is not message:
            raise VehicleError(
                f"{self.config.dbc_path}: messages {reader.name!r} and {message.name!r} have the "
                f"same identifier (vehicle_can.{kind}_message)"
            )
        if reader is None:
            reader = table[key] = _Reader(kind, message)
        if field is not None:
            reader.values.append((kind, field))
            self._by_kind[kind] = field
        else:
            reader.moving = self._motion
        self._kind_msg[kind] = message

    # -- set-up -------------------------------------------------------------------------------

    def _resolve(
        self, kind: str, msg_name: str, sig_name: str, spns: list[int]
    ) -> tuple[DbcMessage, str, int | None] | None:
        """The message and signal of ``kind`` by name, or ("auto") by SPN / PGN; None when an
        optional kind (distance) is not in the DBC. VehicleError names what was looked for."""
        path = self.config.dbc_path
        where_m, where_s = f"vehicle_can.{kind}_message", f"vehicle_can.{kind}_signal"
        sa = self.config.source_for(kind)
        wanted = " or ".join(f"SPN {n} ({_param_name(n)})" for n in spns)
        if msg_name != AUTO:
            msg = self._message(msg_name, where_m)
            if sig_name != AUTO:
                sig = _signal(msg, sig_name)
                self.found[kind] = f"{msg.name}.{sig_name} (by name)"
                return msg, sig_name, spn_of(sig) if sig is not None else None
            for n in spns:
                hit = find_parameter(_OneMessage(msg), n)
                if hit is not None:
                    self.found[kind] = f"{msg.name}.{hit[1].name} ({hit[2]})"
                    return msg, hit[1].name, n
            names = sorted(sg.name for sg in msg.signals)
            raise VehicleError(
                f"{path}: message {msg.name!r} ({where_m}) has no signal with {wanted}; name it "
                f"with {where_s} (it has {names})"
            )
        if sig_name != AUTO:
            carriers = [m for m in self.db.messages if _signal(m, sig_name) is not None]
            if not carriers:
                raise VehicleError(
                    f"{path}: no message has a signal {sig_name!r} ({where_s}); set {where_m} "
                    'or leave both "auto" to find it by SPN'
                )
            by_sa = [m for m in carriers if sa is not None and m.frame_id & 0xFF == sa]
            msg = (by_sa or carriers)[0]
            self.found[kind] = f"{msg.name}.{sig_name} (by signal name)"
            return msg, sig_name, spn_of(_signal(msg, sig_name))
        for n in spns:
            hit = find_parameter(self.db, n, sa)
            if hit is not None:
                self.found[kind] = f"{hit[0].name}.{hit[1].name} ({hit[2]})"
                return hit[0], hit[1].name, n
        if kind == SPEED:
            raise VehicleError(
                f'{path}: no signal for {wanted} ({where_m} and {where_s} are "auto": looked '
                "for an SPN attribute and the standard J1939 position); name them in the config "
                '(for example speed_message = "CCVS1", speed_signal = '
                '"WheelBasedVehicleSpeed")'
            )
        self.found[kind] = f"none (no {wanted} in the DBC)"
        return None

    def _resolve_motion(self) -> None:
        cfg = self.config
        msg: DbcMessage | None = None
        names: list[str | None] = []
        for opt, spn in ((cfg.motion_signal, 1611), (cfg.direction_signal, 1619)):
            if opt is None:
                names.append(None)
                continue
            if opt != AUTO:
                if msg is None and cfg.motion_message == AUTO:
                    carriers = [m for m in self.db.messages if _signal(m, opt) is not None]
                    msg = carriers[0] if carriers else None
                names.append(opt)
                continue
            if msg is None:
                if cfg.motion_message not in (AUTO, None):
                    msg = self._message(cfg.motion_message, "vehicle_can.motion_message")
                else:
                    hit = find_parameter(self.db, spn, cfg.source_for(MOTION))
                    msg = hit[0] if hit is not None else None
            hit = find_parameter(_OneMessage(msg), spn) if msg is not None else None
            names.append(hit[1].name if hit is not None else None)
        if msg is None and cfg.motion_message not in (AUTO, None):
            msg = self._message(cfg.motion_message, "vehicle_can.motion_message")
        if msg is None or not any(names):
            self.found[MOTION] = "none (no SPN 1611/1619 in the DBC)"
            return
        moving = (
            SignalField(msg, names[0], "vehicle_can.motion_signal")
            if names[0] is not None
            else None
        )
        reverse = (
            SignalField(msg, names[1], "vehicle_can.direction_signal")
            if names[1] is not None
            else None
        )
        self._motion = (moving, reverse)
        self.found[MOTION] = f"{msg.name}." + "/".join(n for n in names if n)
        self._add(MOTION, msg, None)

    def _message(self, name: str, where: str) -> DbcMessage:
        try:
            msg: DbcMessage = self.db.get_message_by_name(name)
        except KeyError:
            names = sorted(m.name for m in self.db.messages)
            shown = names if len(names) <= 30 else [*names[:30], f"... {len(names) - 30} more"]
            raise VehicleError(
                f"{self.config.dbc_path}: no message {name!r} ({where}); it has {shown}"
            ) from None
        return msg

    def _field(
        self, message: DbcMessage, name: str, where: str, spn: int | None = None
    ) -> SignalField:
        sig = _signal(message, name)
        units = _SPEED_UNITS if where.endswith("speed_signal") else _DISTANCE_UNITS
        unit = (sig.unit or "").strip() if sig is not None else ""
        label = f"{self.config.dbc_path}: signal {message.name}.{name}"
        param = PARAMETERS.get(spn) if spn is not None else None
        if sig is not None and param is not None:
            fixed = _unit_slip(float(sig.scale), unit, units, param.si_per_bit)
            if fixed is not None and fixed != unit:
                self.warnings.append(
                    f"{label} (SPN {param.spn}) is declared in {unit or 'no unit'!r} with factor "
                    f"{sig.scale:g}: J1939-71 gives {_si_text(param.si_per_bit, units)} per bit, "
                    f"so it is read as {sig.scale:g} {fixed} per bit"
                )
                unit = fixed
            elif fixed is None and unit in units:
                per_bit = float(sig.scale) * units[unit][0] / units[unit][1]
                self.warnings.append(
                    f"{label} (SPN {param.spn}) has {per_bit:g} SI units per bit where J1939-71 "
                    f"gives {param.si_per_bit:g}: the DBC is followed"
                )
        if sig is not None and unit not in units:
            raise VehicleError(
                f"{label} ({where}) has unit {unit!r}; expected one of {sorted(units)}"
            )
        return SignalField(
            message, name, f"{self.config.dbc_path}, {where}", units.get(unit, (1.0, 1.0))
        )

    def has(self, kind: str) -> bool:
        """Whether a ``kind`` ("speed", "distance", "motion") message is in use."""
        return kind in self._kind_msg

    def field(self, kind: str) -> SignalField:
        """The value signal of ``kind`` ("speed" or "distance")."""
        try:
            return self._by_kind[kind]
        except KeyError:
            raise VehicleError(f"no {kind} message is configured") from None

    def message(self, kind: str) -> DbcMessage:
        """The DBC message configured for ``kind`` ("speed", "distance", "motion")."""
        try:
            return self._kind_msg[kind]
        except KeyError:
            raise VehicleError(f"no {kind} message is configured") from None

    # -- decoding -----------------------------------------------------------------------------

    def decode(
        self, msg: can.Message, t: float | None = None
    ) -> Reading | Undecodable | tuple[Reading, ...] | None:
        """Decode one frame: None for an identifier that is not configured,
        :class:`Undecodable` for a malformed one, a :class:`Reading` (a tuple of them
        when one message carries two kinds). ``t`` overrides the frame's timestamp (s)."""
        aid = msg.arbitration_id
        if msg.is_extended_id:
            tg = self._pgn.get(_pgn(aid))
            if tg is None:
                tg = self._ext.get(aid)
                if tg is None:
                    return None
                source = None
            else:
                source = aid & 0xFF
        else:
            source = None
            tg = self._std.get(aid)
            if tg is None:
                return None
        ts = msg.timestamp if t is None else t
        data = msg.data
        if len(data) < tg.length or msg.is_error_frame or msg.is_remote_frame:
            return self._bad(tg, msg, ts)
        f = tg.simple
        if f is not None:
            raw = f.raw(data)
            problem = f.problem(raw)
            return Reading(tg.kind, ts, None if problem else f.si(raw), raw, problem, source=source)
        out: list[Reading] = []
        for kind, f in tg.values:
            raw = f.raw(data)
            problem = f.problem(raw)
            out.append(
                Reading(kind, ts, None if problem else f.si(raw), raw, problem, source=source)
            )
        if tg.moving is not None:
            out.append(self._motion_reading(tg.moving, data, ts, source))
        return out[0] if len(out) == 1 else tuple(out)

    @staticmethod
    def _motion_reading(
        fields: tuple[SignalField | None, SignalField | None],
        data: bytes | bytearray,
        ts: float,
        source: int | None,
    ) -> Reading:
        flags: list[bool | None] = []
        raw_moving = 0
        for i, f in enumerate(fields):
            if f is None:
                flags.append(None)
                continue
            raw = f.raw(data)
            if i == 0:
                raw_moving = raw
            flags.append(None if f.problem(raw) else raw != 0)
        return Reading(MOTION, ts, None, raw_moving, None, flags[0], flags[1], source)

    @staticmethod
    def _bad(tg: _Reader, msg: can.Message, ts: float) -> Undecodable:
        if msg.is_error_frame:
            return Undecodable(tg.kind, ts, "error frame", f"{tg.name}: error frame")
        if msg.is_remote_frame:
            return Undecodable(tg.kind, ts, "remote frame", f"{tg.name}: remote frame")
        return Undecodable(
            tg.kind,
            ts,
            "short frame",
            f"{tg.name} (id 0x{msg.arbitration_id:X}): {len(msg.data)} data bytes, "
            f"the DBC says {tg.length}",
        )

    # -- encoding -----------------------------------------------------------------------------

    def encode(
        self,
        kind: str,
        raw: dict[str, int],
        timestamp: float = 0.0,
        source_address: int | None = None,
    ) -> can.Message:
        """A frame of the ``kind`` message with the given raw signal values; every other signal
        is all ones (J1939 "not available") in a J1939 message, zero otherwise."""
        dbc = self.message(kind)
        j1939 = _j1939(dbc)
        values = {s.name: ((1 << s.length) - 1 if j1939 else 0) for s in dbc.signals}
        values.update(raw)
        data = dbc.encode(values, scaling=False, padding=j1939, strict=False)
        aid = dbc.frame_id
        sa = source_address if source_address is not None else self.config.source_for(kind)
        if j1939 and sa is not None:
            aid = (aid & ~0xFF) | (sa & 0xFF)
        return can.Message(
            timestamp=timestamp,
            arbitration_id=aid,
            is_extended_id=dbc.is_extended_frame,
            data=data,
            dlc=len(data),
        )

    def encode_speed(
        self,
        speed_mps: float | None,
        timestamp: float = 0.0,
        *,
        raw: int | None = None,
        source_address: int | None = None,
    ) -> can.Message:
        """A speed frame for ``speed_mps`` (m/s, rounded to the DBC resolution; None = "not
        available"); ``raw`` sets the raw value instead (error codes, out-of-range values)."""
        f = self.field(SPEED)
        if raw is None:
            if speed_mps is None:
                raw = f.mask
            else:
                if not speed_mps >= 0.0:
                    raise VehicleError(f"speed must be a number >= 0 m/s, got {speed_mps!r}")
                raw = f.to_raw(speed_mps)
        return self.encode(SPEED, {f.name: raw}, timestamp, source_address)

    def encode_distance(
        self,
        distance_m: float | None,
        timestamp: float = 0.0,
        *,
        raw: int | None = None,
        source_address: int | None = None,
    ) -> can.Message:
        """A distance frame for ``distance_m`` (m, rounded down to the DBC resolution as an
        odometer counts; None = "not available"); ``raw`` sets the raw value instead."""
        f = self._by_kind.get(DISTANCE)
        if f is None:
            raise VehicleError("no distance message is configured (vehicle_can.distance_message)")
        if raw is None:
            if distance_m is None:
                raw = f.mask
            else:
                if not distance_m >= 0.0:
                    raise VehicleError(f"distance must be a number >= 0 m, got {distance_m!r}")
                raw = int((f.from_si(distance_m) - f.offset) // f.scale)
                if raw > f.mask:
                    raise VehicleError(f"{distance_m!r} m does not fit signal {f.name}")
        return self.encode(DISTANCE, {f.name: raw}, timestamp, source_address)

    def encode_motion(
        self,
        moving: bool | None,
        reverse: bool | None = False,
        timestamp: float = 0.0,
        *,
        source_address: int | None = None,
    ) -> can.Message:
        """A motion frame: ``moving`` (False = standstill) and ``reverse`` (None = not
        available)."""
        if self._motion is None:
            raise VehicleError("no motion message is configured (vehicle_can.motion_message)")
        raw: dict[str, int] = {}
        for f, flag in zip(self._motion, (moving, reverse), strict=True):
            if f is not None:
                raw[f.name] = f.mask if flag is None else int(flag)
        return self.encode(MOTION, raw, timestamp, source_address)

    def frames(
        self,
        speeds: Iterable[float | None],
        distances: Iterable[float | None] | None = None,
        rate_hz: float = 10.0,
        *,
        t0: float = 0.0,
        distance_every: int | None = None,
    ) -> Iterator[can.Message]:
        """Speed frames at ``rate_hz`` from ``t0`` (s), one per entry of ``speeds`` (m/s), and a
        distance frame (m) after every ``distance_every``-th speed frame (default: once a
        second, as VDHR is sent) taken from ``distances`` at the same index."""
        if not rate_hz > 0:
            raise VehicleError(f"rate_hz must be > 0, got {rate_hz!r}")
        every = distance_every if distance_every is not None else max(1, round(rate_hz))
        dist_iter = iter(distances) if distances is not None else None
        for i, v in enumerate(speeds):
            t = t0 + i / rate_hz
            yield self.encode_speed(v, t)
            if dist_iter is not None:
                d = next(dist_iter, None)
                if i % every == 0:
                    yield self.encode_distance(d, t)


def _j1939(message: DbcMessage) -> bool:
    return bool(message.protocol == "j1939" and message.is_extended_frame)


def _signal(message: DbcMessage, name: str) -> Any:
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        return None


class _OneMessage:
    """A stand-in database holding one message, to search it with :func:`find_parameter`."""

    def __init__(self, message: DbcMessage) -> None:
        self.messages = [message]


def _param_name(spn: int) -> str:
    p = PARAMETERS.get(spn)
    return p.name.lower() if p is not None else "a parameter"


def _unit_slip(
    scale: float, unit: str, units: dict[str, tuple[float, float]], si_per_bit: float
) -> str | None:
    """The unit that makes ``scale`` the J1939 resolution ``si_per_bit``: ``unit`` itself when
    the DBC is right, another when it names the wrong one (SPN 917 "km" with factor 5: 5 m),
    None when no unit does (a non-standard scale)."""

    def per_bit(u: str) -> float:
        mul, div = units[u]
        return scale * mul / div

    def close(a: float) -> bool:
        return abs(a - si_per_bit) <= 1e-9 * si_per_bit

    if unit in units and close(per_bit(unit)):
        return unit
    for u in units:
        if close(per_bit(u)):
            return u
    return None


def _si_text(si_per_bit: float, units: dict[str, tuple[float, float]]) -> str:
    if "m/s" in units:
        return f"{si_per_bit * 3.6:g} km/h"
    return f"{si_per_bit:g} m"


@lru_cache(maxsize=1)
def default_codec() -> VehicleCodec:
    """The codec of the default config (the packaged J1939 DBC)."""
    return VehicleCodec()


def encode_speed(
    speed_mps: float | None, timestamp: float = 0.0, *, raw: int | None = None
) -> can.Message:
    """A CCVS1 WheelBasedVehicleSpeed frame (packaged DBC) for ``speed_mps`` (m/s)."""
    return default_codec().encode_speed(speed_mps, timestamp, raw=raw)


def encode_distance(
    distance_m: float | None, timestamp: float = 0.0, *, raw: int | None = None
) -> can.Message:
    """A VDHR HiResTotalVehicleDistance frame (packaged DBC) for ``distance_m`` (m)."""
    return default_codec().encode_distance(distance_m, timestamp, raw=raw)


def encode_motion(
    moving: bool | None, reverse: bool | None = False, timestamp: float = 0.0
) -> can.Message:
    """A TCO1 frame (packaged DBC): vehicle motion and direction."""
    return default_codec().encode_motion(moving, reverse, timestamp)


def play(
    bus: can.BusABC,
    speeds: Sequence[float | None] | Iterable[float | None],
    distances: Iterable[float | None] | None = None,
    rate_hz: float = 10.0,
    *,
    distance_every: int | None = None,
    realtime: bool = True,
    codec: VehicleCodec | None = None,
) -> int:
    """Send :meth:`VehicleCodec.frames` on ``bus``, paced at ``rate_hz`` (speed frames per
    second) when ``realtime`` (else as fast as the bus takes them). Returns frames sent."""
    c = codec if codec is not None else default_codec()
    start = time.monotonic()
    sent = 0
    for msg in c.frames(speeds, distances, rate_hz, distance_every=distance_every):
        if realtime:
            delay = start + msg.timestamp - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        msg.timestamp = time.time()
        bus.send(msg)
        sent += 1
    return sent
