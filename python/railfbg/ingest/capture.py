"""Capture files and datagram frames (the format is in docs/formats.md; the code is Rust).

``read_capture`` loads a whole capture; ``CaptureReader`` streams one in blocks of whole frames in
constant memory (a 60 s, 16-channel capture is 1.9 GB). Damaged frames are skipped with their byte
offset recorded (``on_error="resync"``, the default) or end the read with a ``FrameError`` that
carries everything read before it (``on_error="stop"``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg import _core

FrameError = _core.FrameError

#: Frame status codes in ``FrameTable.status``.
STATUS_OK, STATUS_GAP, STATUS_DUPLICATE, STATUS_LATE, STATUS_STALE = range(5)


@dataclass
class FrameTable:
    """One row per delivered frame (duplicates are dropped and only counted)."""

    offset: npt.NDArray[np.uint64]
    """Byte offset of the frame in the file."""
    sequence: npt.NDArray[np.uint64]
    timestamp_ns: npt.NDArray[np.uint64]
    """Time of the frame's first sample, ns since the Unix epoch (UTC)."""
    first_sample: npt.NDArray[np.uint64]
    """Index of the frame's first sample in the counts it came with."""
    n_samples: npt.NDArray[np.uint64]
    status: npt.NDArray[np.uint64]
    """0 in order, 1 after a gap, 3 late (reordered), 4 stale."""
    missing_before: npt.NDArray[np.uint64]
    """Frames skipped just before this one."""

    @classmethod
    def from_rows(cls, rows: npt.NDArray[np.uint64]) -> FrameTable:
        return cls(*(np.ascontiguousarray(rows[:, i]) for i in range(7)))

    @classmethod
    def concat(cls, tables: list[FrameTable], sample_offsets: list[int]) -> FrameTable:
        if not tables:
            return cls.from_rows(np.zeros((0, 7), dtype=np.uint64))
        cols = []
        for name in (
            "offset",
            "sequence",
            "timestamp_ns",
            "first_sample",
            "n_samples",
            "status",
            "missing_before",
        ):
            parts = [getattr(t, name) for t in tables]
            if name == "first_sample":
                parts = [p + np.uint64(o) for p, o in zip(parts, sample_offsets, strict=True)]
            cols.append(np.concatenate(parts))
        return cls(*cols)

    def __len__(self) -> int:
        return len(self.sequence)


@dataclass
class CaptureBlock:
    """Whole frames read in one go by ``CaptureReader``."""

    counts: npt.NDArray[np.uint16]
    """uint16[n, channels], sample-major."""
    frames: FrameTable


@dataclass
class Capture:
    """A capture read whole."""

    path: str
    layout: dict[str, Any] | None
    """Interrogator id, sample rate (Hz), channel count and grating map; None without a frame."""
    created_ns: int
    counts: npt.NDArray[np.uint16]
    frames: FrameTable
    stats: dict[str, int]
    """frames, samples, bad_frames, bytes_skipped, gaps, missing_frames, duplicates, late, stale."""
    errors: list[tuple[int, str]] = field(default_factory=list)
    """Damaged regions: (byte offset, message)."""

    @property
    def sample_rate_hz(self) -> int:
        return int(self.layout["sample_rate_hz"]) if self.layout else 0

    @property
    def n_samples(self) -> int:
        return int(self.counts.shape[0])

    def sample_times_ns(self) -> npt.NDArray[np.int64]:
        """Timestamp of every sample, ns (UTC), from its frame's timestamp and the sample rate."""
        t = np.empty(self.n_samples, dtype=np.int64)
        rate = self.sample_rate_hz or 1
        for ts, first, n in zip(
            self.frames.timestamp_ns, self.frames.first_sample, self.frames.n_samples, strict=True
        ):
            k = np.arange(int(n), dtype=np.int64)
            t[int(first) : int(first) + int(n)] = int(ts) + k * 1_000_000_000 // rate
        return t


class CaptureError(FrameError):
    """A damaged frame in ``on_error="stop"`` mode; ``partial`` holds what was read before it."""

    def __init__(self, message: str, partial: Capture) -> None:
        super().__init__(message)
        self.partial = partial


class CaptureReader:
    """Stream a capture in blocks of whole frames: ``for block in CaptureReader(path): ...``.

    Memory is one block (``max_samples`` samples, rounded up to whole frames).
    """

    def __init__(
        self, path: str | Path, *, on_error: str = "resync", max_samples: int = 65536
    ) -> None:
        if max_samples < 1:
            raise ValueError(f"max_samples must be at least 1, not {max_samples}")
        self.path = str(path)
        self.max_samples = max_samples
        self._inner = _core.CaptureReader(self.path, on_error)

    @property
    def layout(self) -> dict[str, Any] | None:
        return self._inner.layout

    @property
    def created_ns(self) -> int:
        return self._inner.created_ns

    def stats(self) -> dict[str, int]:
        return self._inner.stats()

    def errors(self) -> list[tuple[int, str]]:
        return self._inner.errors()

    def read_block(self) -> CaptureBlock | None:
        got = self._inner.read_block(self.max_samples)
        if got is None:
            return None
        counts, rows = got
        return CaptureBlock(counts=counts, frames=FrameTable.from_rows(rows))

    def __iter__(self) -> Iterator[CaptureBlock]:
        while (block := self.read_block()) is not None:
            yield block


def read_capture(path: str | Path, *, on_error: str = "resync") -> Capture:
    """Read a whole capture file into memory (stream big ones with ``CaptureReader``)."""
    reader = CaptureReader(path, on_error=on_error, max_samples=1 << 20)
    counts: list[npt.NDArray[np.uint16]] = []
    tables: list[FrameTable] = []
    offsets: list[int] = []
    n = 0

    def build() -> Capture:
        layout = reader.layout
        nc = int(layout["n_channels"]) if layout else 0
        allc = np.concatenate(counts) if counts else np.zeros((0, nc), dtype=np.uint16)
        return Capture(
            path=str(path),
            layout=layout,
            created_ns=reader.created_ns,
            counts=allc,
            frames=FrameTable.concat(tables, offsets),
            stats=reader.stats(),
            errors=reader.errors(),
        )

    try:
        for block in reader:
            counts.append(block.counts)
            tables.append(block.frames)
            offsets.append(n)
            n += block.counts.shape[0]
    except FrameError as exc:
        raise CaptureError(str(exc), build()) from None
    return build()


class CaptureWriter:
    """Write a capture file: ``with CaptureWriter(path, layout) as w: w.write(counts)``."""

    def __init__(
        self, path: str | Path, layout: dict[str, Any], *, created_ns: int | None = None
    ) -> None:
        self.path = str(path)
        self.layout = layout
        self._next_t0: int | None = None
        self._inner = _core.CaptureWriter(
            self.path, layout, time.time_ns() if created_ns is None else created_ns
        )

    def write(
        self,
        counts: npt.NDArray[np.uint16],
        *,
        samples_per_frame: int = 256,
        t0_ns: int | None = None,
    ) -> None:
        """Append counts uint16[n, channels] as numbered frames. ``t0_ns`` is the time of the
        first sample (ns, UTC); by default it follows on from the previous call."""
        c = np.ascontiguousarray(counts, dtype=np.uint16)
        if c.ndim != 2:
            raise ValueError(f"counts must be 2-D (samples, channels), not {c.shape}")
        if t0_ns is None:
            t0_ns = self._next_t0 if self._next_t0 is not None else time.time_ns()
        self._inner.write_counts(c, samples_per_frame, t0_ns)
        self._next_t0 = t0_ns + c.shape[0] * 1_000_000_000 // int(self.layout["sample_rate_hz"])

    def write_frame(self, sequence: int, timestamp_ns: int, counts: npt.NDArray[np.uint16]) -> None:
        """Append one frame with an explicit sequence number and timestamp."""
        self._inner.write_frame(sequence, timestamp_ns, np.ascontiguousarray(counts, np.uint16))

    def write_raw(self, data: bytes) -> None:
        """Append bytes verbatim (a recorded datagram)."""
        self._inner.write_raw(data)

    def close(self) -> None:
        self._inner.close()

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def write_capture(
    path: str | Path,
    counts: npt.NDArray[np.uint16],
    layout: dict[str, Any],
    *,
    samples_per_frame: int = 256,
    t0_ns: int = 0,
    created_ns: int | None = None,
) -> None:
    """Write counts uint16[n, channels] to a new capture file."""
    with CaptureWriter(path, layout, created_ns=created_ns) as w:
        w.write(counts, samples_per_frame=samples_per_frame, t0_ns=t0_ns)


def encode_frame(
    layout: dict[str, Any], sequence: int, timestamp_ns: int, counts: npt.NDArray[np.uint16]
) -> bytes:
    """One frame (a UDP datagram's payload)."""
    return _core.encode_frame(
        layout, sequence, timestamp_ns, np.ascontiguousarray(counts, dtype=np.uint16)
    )


def decode_frame(data: bytes) -> tuple[dict[str, Any], int, int, npt.NDArray[np.uint16]]:
    """Decode one datagram: (layout, sequence, timestamp_ns, counts uint16[n, channels])."""
    return _core.decode_frame(data)
