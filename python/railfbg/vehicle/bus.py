"""The vehicle bus live (``VehicleBus``: a reader thread on a python-can bus) and from log files
(``read_log``: .asc, .blf, candump .log and whatever else python-can's ``LogReader`` reads)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from railfbg.vehicle.codec import DISTANCE, SPEED, Reading, VehicleCodec
from railfbg.vehicle.config import VehicleConfig, VehicleError
from railfbg.vehicle.odometer import Odometer, VehicleCounters, VehicleState

# How long the reader thread blocks in recv before it looks at the stop flag (s): the bound on
# how long stop() takes.
_POLL_S = 0.05


class VehicleBus:
    """Reads the vehicle's CAN bus on a thread and answers :meth:`state` / :meth:`position_at`
    from any thread.

    ``bus`` is an already open python-can bus to read (the caller keeps ownership); without it
    :meth:`start` opens ``can.Bus(interface=..., channel=..., bitrate=..., **bus_kwargs)`` from
    the config and :meth:`stop` shuts it down. Receive errors (interface down, driver errors) are
    counted in ``counters.bus_errors`` and retried; they never end the thread. Use as a context
    manager, or call :meth:`start` and :meth:`stop`.
    """

    def __init__(self, config: VehicleConfig | None = None, *, bus: can.BusABC | None = None):
        self.config = config if config is not None else VehicleConfig()
        self._odo = Odometer(codec=VehicleCodec(self.config))
        self._lock = threading.Lock()
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._host_clock = self.config.clock == "host"

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> VehicleBus:
        """Open the bus (unless given one) and start reading. :class:`VehicleError` if the
        interface cannot be opened (naming interface and channel)."""
        if self._thread is not None:
            return self
        if self._given_bus is not None:
            self._bus = self._given_bus
        else:
            cfg = self.config
            kwargs: dict[str, Any] = dict(cfg.bus_kwargs)
            if cfg.bitrate is not None:
                kwargs["bitrate"] = cfg.bitrate
            try:
                self._bus = can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise VehicleError(
                    f"cannot open CAN interface {cfg.interface!r} channel {cfg.channel!r}: {exc}"
                ) from None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="railfbg-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop reading, join the thread and shut the bus down if this object opened it."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join()
        bus, self._bus = self._bus, None
        if bus is not None and self._given_bus is None:
            bus.shutdown()

    def __enter__(self) -> VehicleBus:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """Whether the reader thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        bus = self._bus
        if bus is None:
            return
        while not self._stop.is_set():
            try:
                msg = bus.recv(timeout=_POLL_S)
            except (can.CanError, OSError, ValueError) as exc:
                with self._lock:
                    self._odo.bus_errors += 1
                    self._odo.last_problem = f"receive error: {exc}"
                self._stop.wait(0.2)
                continue
            if msg is None:
                continue
            t = time.time() if self._host_clock else msg.timestamp
            with self._lock:
                self._odo.feed(msg, t)

    # -- queries ------------------------------------------------------------------------------

    def state(self, t: float | None = None) -> VehicleState:
        """The vehicle at ``t`` (s, ``time.time()`` scale; None = now)."""
        now = time.time() if t is None else t
        with self._lock:
            return self._odo.state(now)

    def position_at(self, t: float) -> float | None:
        """Odometry position (m) at ``t`` (s, ``time.time()`` scale) in the last ``history_s``
        seconds; None if unknown."""
        with self._lock:
            return self._odo.position_at(t)

    def counters(self) -> VehicleCounters:
        """A snapshot of the counters."""
        with self._lock:
            return self._odo.counters()


@dataclass(frozen=True)
class VehicleTrack:
    """A log read through the odometer: one row per speed frame.

    ``t`` (s, the log's timestamps plus ``offset_s``: Unix time for every format that carries an
    absolute time, see :func:`iter_log`), ``speed_mps`` (m/s, NaN where the frame was rejected),
    ``position_m`` (m), ``status`` ("fresh" / "implausible"), ``stale`` the stretches (start, end)
    in s with no speed frame for longer than ``stale_s``, ``final`` the state after the last
    frame, ``distance_m`` the first and last distance values (m) if the log has any.
    ``first_s``/``last_s`` (s) bound the timestamps of all its frames (None for an empty log);
    ``absolute`` says whether they are Unix time (False for logs that count from their start,
    such as an .asc without a ``date`` line).
    """

    path: str
    t: npt.NDArray[np.float64]
    speed_mps: npt.NDArray[np.float64]
    position_m: npt.NDArray[np.float64]
    status: tuple[str, ...]
    stale: tuple[tuple[float, float], ...]
    final: VehicleState
    distance_m: tuple[float, float] | None
    messages: dict[str, int]
    first_s: float | None = None
    last_s: float | None = None
    absolute: bool = True
    offset_s: float = 0.0

    def require_overlap(self, start_s: float, end_s: float, what: str) -> None:
        """:class:`VehicleError` naming both time ranges when this log does not overlap
        ``start_s``..``end_s`` (Unix s) of ``what`` (a capture)."""
        if self.first_s is None or self.last_s is None:
            raise VehicleError(f"{self.path}: no CAN frames")
        if self.last_s >= start_s and self.first_s <= end_s:
            return
        hint = (
            " (the log's times count from its start: give --can-offset-s, or write it with "
            "absolute time)"
            if not self.absolute
            else " (an unsynchronised logger? --can-offset-s shifts the log's times)"
        )
        raise VehicleError(
            f"{self.path}: the CAN log covers {time_range(self.first_s, self.last_s)}, "
            f"{what} covers {time_range(start_s, end_s)}: they do not overlap{hint}"
        )


#: Timestamps below this (s) are not Unix time of a real recording (before 1973): the log
#: counts from its own start.
_EPOCH_FLOOR_S = 1e8


def time_range(a: float, b: float) -> str:
    """``a``..``b`` (s) as text: UTC dates for Unix times, seconds otherwise."""
    if a >= _EPOCH_FLOOR_S:
        import datetime as dt

        def iso(t: float) -> str:
            return dt.datetime.fromtimestamp(t, dt.timezone.utc).isoformat(timespec="milliseconds")

        return f"{iso(a)} .. {iso(b)} ({a:.3f} .. {b:.3f} s Unix)"
    return f"{a:.3f} .. {b:.3f} s (from the log's start, not Unix time)"


def iter_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a log file (python-can: .asc, .blf, .log candump, .csv, .trc, ...), with
    absolute timestamps where the format carries them: .asc from its ``date`` line (python-can
    would count from 0), .blf from its header's start time, candump .log as written (Unix
    time). :class:`VehicleError` names the file, and the frame number if it breaks off."""
    p = Path(path)
    if not p.is_file():
        raise VehicleError(f"{p}: no such CAN log file")
    try:
        reader: Any
        if p.suffix.lower() == ".asc":
            reader = can.ASCReader(str(p), relative_timestamp=False)
        else:
            reader = can.LogReader(str(p))
    except Exception as exc:  # python-can's readers raise their own (BLFParseError, struct.error)
        raise VehicleError(f"{p}: cannot read as a CAN log: {exc}") from None
    n = 0
    try:
        with reader:
            for msg in reader:
                n += 1
                yield msg
    except Exception as exc:  # whatever a reader raises on junk, one line naming file and frame
        if isinstance(exc, VehicleError):
            raise
        raise VehicleError(f"{p}: unreadable after frame {n}: {exc}") from None


def read_log(
    path: str | Path,
    config: VehicleConfig | None = None,
    *,
    offset_s: float = 0.0,
    progress: Any = None,
) -> VehicleTrack:
    """Read a CAN log through an :class:`Odometer`, one row per speed frame. ``messages``
    counts frames per DBC message name (other identifiers as hex). ``offset_s`` (s) is added
    to every timestamp (a logger whose clock was off). ``progress`` is called with the bytes
    read so far (approximate) and the file size."""
    odo = Odometer(config)
    codec = odo.codec
    rows_t: list[float] = []
    rows_v: list[float] = []
    rows_p: list[float] = []
    status: list[str] = []
    stale: list[tuple[float, float]] = []
    messages: dict[str, int] = {}
    d_first: float | None = None
    last_speed_t: float | None = None
    stale_s = odo.config.stale_s
    first_s: float | None = None
    last_s: float | None = None
    size = Path(path).stat().st_size if Path(path).is_file() else 0
    for n, msg in enumerate(iter_log(path)):
        t = msg.timestamp + offset_s
        if first_s is None or t < first_s:
            first_s = t
        if last_s is None or t > last_s:
            last_s = t
        if progress is not None and n % 4096 == 0:
            # python-can readers do not say where they are; ~40 bytes a frame in every format
            progress(min(size, n * 40), size)
        out = odo.feed(msg, t)
        if out is None:
            name = f"0x{msg.arbitration_id:X}"
        else:
            first = out[0] if isinstance(out, tuple) else out
            name = codec.message(first.kind).name
        messages[name] = messages.get(name, 0) + 1
        readings = out if isinstance(out, tuple) else (out,)
        for r in readings:
            if not isinstance(r, Reading):
                continue
            if r.kind == DISTANCE and r.value is not None and d_first is None:
                d_first = r.value
            if r.kind != SPEED:
                continue
            if last_speed_t is not None and r.t - last_speed_t > stale_s:
                stale.append((last_speed_t, r.t))
            if last_speed_t is None or r.t >= last_speed_t:
                last_speed_t = r.t
            st, v, x = odo.sample(r.t)
            rows_t.append(r.t)
            rows_v.append(v if v is not None else math.nan)
            rows_p.append(x)
            status.append(st)
    if progress is not None:
        progress(size, size)
    final = odo.state()
    dist = None if d_first is None or final.distance_m is None else (d_first, final.distance_m)
    return VehicleTrack(
        path=str(path),
        t=np.asarray(rows_t, dtype=np.float64),
        speed_mps=np.asarray(rows_v, dtype=np.float64),
        position_m=np.asarray(rows_p, dtype=np.float64),
        status=tuple(status),
        stale=tuple(stale),
        final=final,
        distance_m=dist,
        messages=messages,
        first_s=first_s,
        last_s=last_s,
        absolute=first_s is None or first_s - offset_s >= _EPOCH_FLOOR_S,
        offset_s=offset_s,
    )
