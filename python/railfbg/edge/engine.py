"""The real-time chain's Python face: the Rust engine (crates/engine) on its own threads.

An acquisition thread reads the interrogator (UDP datagrams, or a capture file at its recorded
pace or as fast as possible), puts datagrams back in order and pushes photodiode counts into a
ring; a DSP thread converts them to acceleration, decimates every column (1 MS/s -> 1 kHz by
default) and runs the wavelet cascade on each (on the acceleration times ``input_scale``, the
model's unit), and hands :class:`FeatureBlock` s to Python through a bounded queue. Nothing here
runs per sample in Python. :meth:`EngineConfig.for_detector` configures it from a model.

Timing: a block's ``t0_ns`` is the time of its first output sample, the first frame's timestamp
plus ``(m - decimator_delay) / fs_out`` for the block's absolute output sample ``m`` (the
decimator's group delay is taken out, so ``t0_ns`` is when the signal happened). A sequence gap
is filled with invalid samples so that time stays aligned; output samples whose decimation
filter saw one are ``valid == False``.

End of stream: :meth:`Engine.next_block` returns None on a timeout and raises
:class:`EndOfStream` once a finished stream (end of a capture, or after :meth:`Engine.stop`) has
handed out its last block; iterating an :class:`Engine` simply stops there.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from railfbg import _core
from railfbg.errors import EndOfStream, EngineError, RailfbgError

__all__ = [
    "MALFORMED_CAUSES",
    "EndOfStream",
    "Engine",
    "EngineConfig",
    "EngineCounters",
    "EngineError",
    "EngineInfo",
    "FeatureBlock",
    "ModelMismatch",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Rejection causes in :attr:`EngineCounters.malformed`.
MALFORMED_CAUSES = ("bad_magic", "crc", "truncated", "header", "layout")


class _HasJson(Protocol):
    def to_json(self) -> str: ...


class _Features(Protocol):
    """What :meth:`EngineConfig.for_detector` reads of ``detector.features``."""

    @property
    def fs(self) -> float: ...
    @property
    def wavelet(self) -> str: ...
    @property
    def levels(self) -> int: ...
    @property
    def thresholds(self) -> tuple[float, ...] | None: ...
    @property
    def input_scale(self) -> float: ...


class _Detector(Protocol):
    @property
    def features(self) -> _Features: ...


class ModelMismatch(RailfbgError, ValueError):
    """A detector model the engine cannot serve (its rate, wavelet or levels); one line."""


@dataclass(frozen=True)
class EngineConfig:
    """What an :class:`Engine` runs on. Values are checked here (and again in Rust).

    Attributes:
        source: ``"udp://host:port"`` (port 0 picks a free one) or a capture file path.
        calibration: a ``railfbg.ingest.Calibration`` (anything with ``to_json()``) or its JSON.
        pace: for a capture, ``"recorded"`` (frame timestamps) or ``"max"`` (as fast as the DSP
            goes, losing nothing: the reader and the DSP wait instead of dropping).
        fs_out: decimated rate, Hz.
        block_samples: output samples per :class:`FeatureBlock` (100 = 0.1 s at 1 kHz).
        wavelet, levels: the cascade (``"db3"``, 4).
        thresholds: per-level hard thresholds in the cascade input's unit (m/s^2 times
            ``input_scale``); None = the paper's sigmoid.
        input_scale: factor applied to the decimated acceleration before the cascade only
            (a model's ``features.input_scale``, e.g. 1/9.80665 for a model in g): a block's
            ``acceleration`` stays m/s^2, its ``details`` are of ``acceleration * input_scale``.
        queue_blocks: blocks queued for Python before blocks are dropped (counted).
        jitter_datagrams: early datagrams the jitter buffer holds before giving up on a missing
            one (about 4 ms at 1 MS/s in 256-sample datagrams for the default 16).
        ring_samples: ring capacity between the threads, samples (None = 1048576, 1 s).
        recv_buffer_bytes: kernel receive buffer to ask for (the granted size is in
            :attr:`EngineCounters.socket_buffer_bytes`).
        max_gap_samples: longest gap filled with invalid samples (None = 10 s); a longer one
            restarts the time base at the next frame.
    """

    source: str
    calibration: _HasJson | str
    pace: Literal["recorded", "max"] = "max"
    fs_out: float = 1e3
    block_samples: int = 100
    wavelet: str = "db3"
    levels: int = 4
    thresholds: Sequence[float] | None = None
    input_scale: float = 1.0
    queue_blocks: int = 64
    jitter_datagrams: int = 16
    ring_samples: int | None = None
    recv_buffer_bytes: int = 32 << 20
    max_gap_samples: int | None = None

    def __post_init__(self) -> None:
        src = str(self.source)
        if not src:
            raise ValueError("EngineConfig.source: empty (udp://host:port or a capture path)")
        if self.pace not in ("recorded", "max"):
            raise ValueError(f"EngineConfig.pace: {self.pace!r}, expected 'recorded' or 'max'")
        if not (math.isfinite(self.fs_out) and self.fs_out > 0):
            raise ValueError(f"EngineConfig.fs_out: {self.fs_out} must be positive")
        if not (math.isfinite(self.input_scale) and self.input_scale > 0):
            raise ValueError(f"EngineConfig.input_scale: {self.input_scale} must be positive")
        for name in ("block_samples", "levels", "queue_blocks", "jitter_datagrams"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"EngineConfig.{name}: {v!r} must be an integer >= 1")
        if self.thresholds is not None:
            t = list(self.thresholds)
            if len(t) != self.levels or not all(math.isfinite(x) and x >= 0 for x in t):
                raise ValueError(
                    f"EngineConfig.thresholds: {t!r} must be {self.levels} finite values >= 0"
                )
        for name in ("ring_samples", "max_gap_samples"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 0):
                raise ValueError(f"EngineConfig.{name}: {v!r} must be an integer >= 0 or None")
        if self.recv_buffer_bytes < 0:
            raise ValueError(f"EngineConfig.recv_buffer_bytes: {self.recv_buffer_bytes} < 0")

    def calibration_json(self) -> str:
        c = self.calibration
        return c if isinstance(c, str) else c.to_json()

    @classmethod
    def for_detector(
        cls,
        detector: _Detector,
        *,
        source: str,
        calibration: _HasJson | str,
        model: str = "model",
        **kw: Any,
    ) -> EngineConfig:
        """The engine that feeds ``detector``'s back end: rate, wavelet, levels, thresholds and
        input scale from ``detector.features``; ``kw`` are the other fields (pace, block size,
        queues). ``model`` names the model in errors.

        Raises :class:`ModelMismatch` (one line naming the model and what) when the engine
        cannot serve the model: a rate above the interrogator's or one the decimator cannot
        reach (not ``fs_in * up / down`` with ``up <= 1000``), a wavelet the engine does not
        have, levels out of range; a bad calibration raises ``CalibrationError``.
        """
        f = detector.features
        cal_json = calibration if isinstance(calibration, str) else calibration.to_json()
        fs_in = float(_core.calibration_layout(cal_json)["sample_rate_hz"])
        if f.fs > fs_in:
            raise ModelMismatch(
                f"{model}: the model runs at {f.fs:g} Hz, above the interrogator's {fs_in:g} Hz"
            )
        for what, build in (
            ("rate", lambda: _core.Decimator(fs_in, float(f.fs))),
            ("cascade", lambda: _core.WaveletCascade(f.wavelet, int(f.levels))),
        ):
            try:
                build()
            except ValueError as exc:
                raise ModelMismatch(f"{model}: the engine cannot serve its {what}: {exc}") from None
        thresholds = None if f.thresholds is None else tuple(float(t) for t in f.thresholds)
        return cls(
            source=source,
            calibration=calibration,
            fs_out=float(f.fs),
            wavelet=f.wavelet,
            levels=int(f.levels),
            thresholds=thresholds,
            input_scale=float(f.input_scale),
            **kw,
        )


@dataclass(frozen=True)
class FeatureBlock:
    """One block of the engine's output.

    Attributes:
        index: block number in the stream, from 0 (a dropped block keeps its number).
        t0_ns: time of the first output sample, ns since the Unix epoch (decimator delay out).
        first_sample: its output-sample index since the stream (or its last restart) began.
        acceleration: float64[n, columns], decimated acceleration, m/s^2 (set 0 x, y, z, ...).
        details: float64[columns, levels, n], cascade details d_j (row j-1) of the acceleration
            times the engine's ``input_scale`` (m/s^2 when it is 1); column k from sample k.
        thresholded: float64[columns, levels, n], |d_j| where |d_j| >= T(j), else 0.
        valid: bool[n, columns], False where the output's decimation filter saw an invalid
            input sample (converter NaN or gap fill).
    """

    index: int
    t0_ns: int
    first_sample: int
    acceleration: FloatArray
    details: FloatArray
    thresholded: FloatArray
    valid: BoolArray

    @property
    def n(self) -> int:
        """Output samples in the block."""
        return int(self.acceleration.shape[0])


@dataclass(frozen=True)
class EngineCounters:
    """Every engine counter (see crates/engine counters.rs for the exact meaning of each)."""

    datagrams: int
    bytes: int
    frames: int
    samples: int
    malformed: dict[str, int]
    last_error: str
    gaps: int
    gap_datagrams: int
    gap_samples: int
    restarts: int
    reordered: int
    duplicates: int
    late: int
    invalid: dict[str, int]
    invalid_samples: int
    ring_overrun_samples: int
    queue_drops: int
    blocks: int
    frames_written: int
    socket_buffer_bytes: int
    cpu_acquire_ns: int | None
    cpu_dsp_ns: int | None
    thread_error: str
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EngineCounters:
        names = set(cls.__dataclass_fields__) - {"extra"}
        return cls(
            **{k: v for k, v in d.items() if k in names},
            extra={k: v for k, v in d.items() if k not in names},
        )

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())


@dataclass(frozen=True)
class EngineInfo:
    """Figures fixed when the engine starts."""

    fs_in: float
    """Input (interrogator) rate, Hz."""
    fs_out: float
    """Decimated rate, Hz."""
    columns: int
    n_channels: int
    levels: int
    block_samples: int
    decimator_delay: float
    """Decimator group delay, output samples."""
    cascade_delays: list[int]
    """Per level, the cascade's delay against pywt.swt, output samples."""
    thresholds: list[float]
    """Per level, in the cascade input's unit (m/s^2 times ``input_scale``)."""
    input_scale: float
    """Factor from m/s^2 to the cascade input's unit."""
    local_addr: str | None
    """The bound ``host:port`` for a UDP source."""


def _block(t: tuple[Any, ...]) -> FeatureBlock:
    return FeatureBlock(*t)


class Engine:
    """The running engine. Start it with a config; iterate (or call :meth:`next_block`) for
    blocks; :meth:`stop` (or the ``with`` block's end) stops and joins the threads."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        t = config.thresholds
        self._inner = _core.Engine(
            str(config.source),
            config.calibration_json(),
            pace=config.pace,
            fs_out=float(config.fs_out),
            block_samples=config.block_samples,
            wavelet=config.wavelet,
            levels=config.levels,
            thresholds=None if t is None else [float(x) for x in t],
            input_scale=float(config.input_scale),
            queue_blocks=config.queue_blocks,
            jitter_datagrams=config.jitter_datagrams,
            ring_samples=config.ring_samples,
            recv_buffer_bytes=config.recv_buffer_bytes,
            max_gap_samples=config.max_gap_samples,
        )
        i = self._inner.info()
        self.info = EngineInfo(
            fs_in=float(i["fs_in"]),
            fs_out=float(i["fs_out"]),
            columns=int(i["columns"]),
            n_channels=int(i["n_channels"]),
            levels=int(i["levels"]),
            block_samples=int(i["block_samples"]),
            decimator_delay=float(i["decimator_delay"]),
            cascade_delays=[int(x) for x in i["cascade_delays"]],
            thresholds=[float(x) for x in i["thresholds"]],
            input_scale=float(i["input_scale"]),
            local_addr=i["local_addr"],
        )

    @classmethod
    def replay(cls, capture: Path | str, calibration: _HasJson | str, **kw: Any) -> Engine:
        """An engine on a capture file (``pace="max"`` unless given)."""
        return cls(EngineConfig(source=str(capture), calibration=calibration, **kw))

    def next_block(self, timeout_s: float = 0.5) -> FeatureBlock | None:
        """The next block, or None if none came within ``timeout_s`` seconds.

        Raises :class:`EndOfStream` when the stream has ended and every block was handed out,
        :class:`EngineError` if a thread failed. The GIL is released while waiting.
        """
        t = self._inner.next_block(float(timeout_s))
        return None if t is None else _block(t)

    def __iter__(self) -> Iterator[FeatureBlock]:
        """Blocks until the end of the stream (waits through quiet spells)."""
        while True:
            try:
                b = self.next_block(0.5)
            except EndOfStream:
                return
            if b is not None:
                yield b

    def counters(self) -> EngineCounters:
        """A snapshot of every counter."""
        return EngineCounters.from_dict(self._inner.counters())

    @property
    def running(self) -> bool:
        """Whether the engine's threads are still running."""
        return bool(self._inner.running)

    def stop(self) -> None:
        """Stop reading, deliver the last partial block and join the threads. Blocks already
        queued stay readable until :class:`EndOfStream`."""
        self._inner.stop()

    def __enter__(self) -> Engine:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
