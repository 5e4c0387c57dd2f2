"""The Detector: vertical axle-box acceleration in, one Event per defect out.

Pipeline: resample to the model's rate (railfbg.dsp.Decimator, its group delay compensated) ->
aligned features (signal + thresholded db3 scales) -> RBF network output per sample -> hysteresis
events. ``detect`` on a whole signal and ``stream`` on blocks give the same events.

Model files are one .npz: the network's arrays (and the early network's, prefixed ``early/``,
when there is one) and a JSON metadata string holding the format version, the feature
configuration (rate, wavelet, levels, thresholds, input scale) and the event rule. Never pickle.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from railfbg.detect.candidates import Candidate, CandidateConfig, CandidateStream, EarlyCandidate
from railfbg.detect.events import Event, EventRule, EventTracker, Segment, kind_of
from railfbg.detect.features import FeatureStream, ScaleStream, paper_rows
from railfbg.detect.noise import NoiseConfig
from railfbg.detect.rbf import ModelFileError, RBFNetwork, load_npz
from railfbg.dsp import Decimator

FORMAT = "railfbg.detector"
VERSION = 1
DEFAULT_MODEL = Path(__file__).with_name("models") / "default.npz"

FloatArray = npt.NDArray[np.float64]


class Network(Protocol):
    """What a detector needs of its network: inputs per row and an output per row (float64[n])
    or per row and class (float64[n, 3]: none, crack, break)."""

    @property
    def n_inputs(self) -> int: ...
    def predict(self, x: npt.ArrayLike) -> FloatArray: ...


KINDS = ("paper", "event")
CLASSES = ("none", "crack", "break")
"""Output columns of a per-class network."""
SpeedLookup = Callable[[int, int], "FloatArray | None"]
"""(first row index, rows) -> speed in m/s per row at the model rate, or None if unknown."""


@dataclass(frozen=True)
class ThresholdBands:
    """Per-scale thresholds by speed band (model units): band i covers speeds (m/s) from
    ``edges[i]`` to ``edges[i + 1]``; ``fallback`` applies when the speed is unknown or stale
    (calibrated on all speeds together). Written by ``railfbg calibrate-thresholds``."""

    edges: tuple[float, ...]
    thresholds: tuple[tuple[float, ...], ...]
    fallback: tuple[float, ...]

    def __post_init__(self) -> None:
        e = np.asarray(self.edges, dtype=np.float64)
        if e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0) or e[0] < 0:
            raise ValueError(
                f"ThresholdBands.edges must be increasing speeds >= 0, not {self.edges}"
            )
        if len(self.thresholds) != e.size - 1:
            raise ValueError(
                f"ThresholdBands: {len(self.thresholds)} threshold rows for {e.size - 1} bands"
            )
        for row in (*self.thresholds, self.fallback):
            if len(row) != len(self.fallback) or not all(math.isfinite(t) and t >= 0 for t in row):
                raise ValueError(f"ThresholdBands: bad threshold row {row}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ThresholdBands:
        return cls(
            tuple(float(v) for v in d["edges"]),
            tuple(tuple(float(t) for t in row) for row in d["thresholds"]),
            tuple(float(t) for t in d["fallback"]),
        )

    def lookup(self, speed: FloatArray | None, n: int) -> FloatArray:
        """Thresholds float64[n, levels] for ``n`` samples at ``speed`` (m/s per sample, NaN
        where unknown), or the fallback for all when ``speed`` is None."""
        fb = np.asarray(self.fallback, dtype=np.float64)
        if speed is None:
            return np.broadcast_to(fb, (n, fb.size))
        table = np.vstack([np.asarray(self.thresholds, dtype=np.float64), fb])
        band = np.searchsorted(np.asarray(self.edges), speed, side="right") - 1
        band = np.where(np.isfinite(speed), np.clip(band, 0, len(self.thresholds) - 1), -1)
        out: FloatArray = table[band]
        return out


@dataclass(frozen=True)
class FeatureConfig:
    """How inputs are made: rate (Hz), wavelet, levels, the scale from m/s^2 to model units
    (1/9.80665 for g), and ``kind``: ``"paper"`` (the signal and its hard-thresholded scales:
    ``thresholds`` per scale in model units, None = the paper's sigmoid, or ``bands`` by speed)
    or ``"event"`` (candidate events and one feature vector each, railfbg.detect.candidates)."""

    fs: float = 1000.0
    wavelet: str = "db3"
    levels: int = 4
    thresholds: tuple[float, ...] | None = None
    input_scale: float = 1.0
    kind: str = "paper"
    bands: ThresholdBands | None = None
    candidates: CandidateConfig = field(default_factory=CandidateConfig)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fs) and self.fs > 0):
            raise ValueError(f"FeatureConfig.fs must be a positive rate in Hz, not {self.fs}")
        if not (np.isfinite(self.input_scale) and self.input_scale > 0):
            raise ValueError(f"FeatureConfig.input_scale must be positive, not {self.input_scale}")
        if self.thresholds is not None and len(self.thresholds) != self.levels:
            raise ValueError(
                f"FeatureConfig: {len(self.thresholds)} thresholds for {self.levels} levels"
            )
        if self.kind not in KINDS:
            raise ValueError(f"FeatureConfig.kind must be one of {KINDS}, not {self.kind!r}")
        if self.bands is not None and len(self.bands.fallback) != self.levels:
            raise ValueError(f"FeatureConfig: bands for {len(self.bands.fallback)} levels")

    @property
    def n_features(self) -> int:
        if self.kind == "paper":
            return 1 + self.levels
        return CandidateConfig.n_features(self.levels)

    @property
    def lag(self) -> int:
        """Samples (at ``fs``) the decisions can lag the input by (before the event rule)."""
        cascade = ScaleStream(self.wavelet, self.levels).lag
        if self.kind == "event":
            c = self.candidates
            return cascade + c.hold + c.context + c.max_len
        return cascade

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureConfig:
        fc = dict(d)
        if fc.get("thresholds") is not None:
            fc["thresholds"] = tuple(float(t) for t in fc["thresholds"])
        if fc.get("bands") is not None:
            fc["bands"] = ThresholdBands.from_dict(fc["bands"])
        if "candidates" in fc:
            cc = dict(fc["candidates"])
            cc["noise"] = NoiseConfig(**cc.get("noise", {}))
            fc["candidates"] = CandidateConfig(**cc)
        return cls(**fc)


class RowStream:
    """Model-rate samples (model units) in, the paper's input rows out: the same code for
    training, evaluation and detection. ``speed`` gives m/s per returned row (NaN unknown) for
    the speed-band thresholds."""

    def __init__(self, fc: FeatureConfig) -> None:
        self.config = fc
        self._scales = ScaleStream(fc.wavelet, fc.levels)
        self._fixed = FeatureStream(fc.thresholds, fc.wavelet, fc.levels).thresholds
        self.emitted = 0

    def process(self, x: FloatArray, speed: SpeedLookup | None = None) -> FloatArray:
        return self._rows(*self._scales.process(x), speed)

    def flush(self, speed: SpeedLookup | None = None) -> FloatArray:
        rows = self._rows(*self._scales.flush(), speed)
        self.emitted = 0
        return rows

    def _rows(self, xs: FloatArray, ds: FloatArray, speed: SpeedLookup | None) -> FloatArray:
        fc = self.config
        if fc.bands is None:
            t: npt.ArrayLike = self._fixed
        else:
            v = None if speed is None else speed(self.emitted, xs.size)
            t = fc.bands.lookup(v, xs.size)
        rows = paper_rows(xs, ds, t)
        self.emitted += rows.shape[0]
        return rows


@dataclass
class Detector:
    """A trained detector. ``Detector.load()`` for the shipped model, ``load(path)`` another."""

    network: Network
    """The trained RBFNetwork, or any scorer with the same ``predict`` (the baselines)."""
    features: FeatureConfig = field(default_factory=FeatureConfig)
    rule: EventRule = field(default_factory=EventRule)
    meta: dict[str, Any] = field(default_factory=dict)
    early_network: Network | None = None
    """The per-class network for candidates' early looks (event kind only), or None."""

    def __post_init__(self) -> None:
        for what, net in (("network", self.network), ("early network", self.early_network)):
            if net is not None and net.n_inputs != self.features.n_features:
                raise ValueError(
                    f"{what} takes {net.n_inputs} inputs, features give {self.features.n_features}"
                )
        if self.early_network is not None and self.features.kind != "event":
            raise ValueError("an early network needs event features (kind 'event')")

    @classmethod
    def load(cls, path: str | Path | None = None) -> Detector:
        """Read a detector file; ``None`` is the model shipped in the wheel."""
        p = DEFAULT_MODEL if path is None else Path(path)
        if path is None and not p.exists():
            raise FileNotFoundError(
                f"{p}: no default model is shipped yet (train one with "
                "railfbg train and pass its path)"
            )
        arrays, meta = load_npz(p, FORMAT, VERSION)
        try:
            features = FeatureConfig.from_dict(meta["features"])
            rule = EventRule(**meta["rule"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{p}: bad feature or event configuration ({exc})") from None
        network = RBFNetwork.from_arrays(arrays, meta.get("network", {}), str(p))
        early = None
        if "early_network" in meta:
            sub = {k[len("early/") :]: v for k, v in arrays.items() if k.startswith("early/")}
            early = RBFNetwork.from_arrays(sub, meta["early_network"], f"{p} (early network)")
        try:
            return cls(network, features, rule, meta.get("training", {}), early)
        except ValueError as exc:
            raise ModelFileError(f"{p}: {exc}") from None

    def save(self, path: str | Path) -> None:
        """Write the detector as one .npz (arrays + JSON metadata)."""
        if not isinstance(self.network, RBFNetwork):
            raise TypeError(f"only RBF detectors are saved, not {type(self.network).__name__}")
        meta: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "features": asdict(self.features),
            "rule": asdict(self.rule),
            "network": self.network.meta,
            "training": self.meta,
        }
        arrays: dict[str, Any] = dict(self.network.arrays())
        if self.early_network is not None:
            if not isinstance(self.early_network, RBFNetwork):
                raise TypeError("only an RBF early network is saved")
            meta["early_network"] = self.early_network.meta
            arrays.update({f"early/{k}": v for k, v in self.early_network.arrays().items()})
        arrays["meta_json"] = np.array(json.dumps(meta))
        np.savez(Path(path), **arrays)

    def stream(self, fs: float, early: bool = False) -> DetectorStream:
        """An incremental detector for blocks of acceleration sampled at ``fs`` Hz; with
        ``early`` (and an early network), also early break events (see :class:`Event`)."""
        return DetectorStream(self, fs, early)

    def detect(
        self,
        accel: npt.ArrayLike,
        fs: float,
        speed: float | npt.ArrayLike | None = None,
        position: npt.ArrayLike | None = None,
        early: bool = False,
    ) -> list[Event]:
        """Events in vertical axle-box acceleration (m/s^2) sampled at ``fs`` Hz (with
        ``early``, the early break events too: see :meth:`stream`).

        ``speed`` (m/s, a constant or one value per sample; NaN where unknown) selects the
        threshold band and, integrated, gives positions; ``position`` (m per sample, from an
        odometer) gives positions directly. Without either, positions are NaN."""
        s = self.stream(fs, early)
        return s.process(accel, speed, position) + s.flush()


class DetectorStream:
    """Blocks in, events out; identical to ``Detector.detect`` on the concatenated signal."""

    def __init__(self, detector: Detector, fs: float, early: bool = False) -> None:
        fc = detector.features
        if not (np.isfinite(fs) and fs >= fc.fs):
            raise ValueError(f"the signal's rate {fs} Hz is below the model's {fc.fs} Hz")
        self.detector = detector
        self.fs = float(fs)
        self._resample = None if fs == fc.fs else Decimator(fs, fc.fs)
        self._rows = RowStream(fc)
        self._scales = ScaleStream(fc.wavelet, fc.levels)  # the candidate stage's input
        self._cands = (
            CandidateStream(fc.levels, fc.fs, fc.candidates) if fc.kind == "event" else None
        )
        self._events = EventTracker(detector.rule)
        self._early_net = detector.early_network if early else None
        self._early_sent: set[int] = set()  # candidates (first sample) with an early event
        # Odometer (m) and speed (m/s) per input block, bounded (events are never older than
        # the feature lag plus one open event), so memory stays flat on the edge.
        self._position = 0.0
        self._n_in = 0
        self._odo_t: deque[float] = deque(maxlen=8192)
        self._odo_x: deque[float] = deque(maxlen=8192)
        self._spd_end: deque[float] = deque(maxlen=4096)
        self._spd_v: deque[float] = deque(maxlen=4096)

    @property
    def delay_s(self) -> float:
        """Resampler group delay (s): event times are corrected by it."""
        return 0.0 if self._resample is None else self._resample.delay / self.detector.features.fs

    @property
    def undecided_from_s(self) -> float:
        """Stream time (s) before which every event has been reported: nothing still to come
        can start earlier. Known for the candidate stage; 0 (nothing known) otherwise."""
        if self._cands is None:
            return 0.0
        return self._cands.undecided_from / self.detector.features.fs - self.delay_s

    def open_candidate(self) -> tuple[float, float] | None:
        """The open candidate's largest impact so far: (stream time s, amplitude in model
        units), or None (no candidate open, or no candidate stage)."""
        seen = None if self._cands is None else self._cands.open_candidate()
        if seen is None:
            return None
        return seen[1] / self.detector.features.fs - self.delay_s, seen[2]

    @property
    def lag_s(self) -> float:
        """How far (s) the detector's decisions trail the input: resampler delay, cascade
        alignment and the candidate stage, plus the event rule's hold."""
        fc = self.detector.features
        return self.delay_s + (fc.lag + self.detector.rule.hold_samples) / fc.fs

    def process(
        self,
        accel: npt.ArrayLike,
        speed: float | npt.ArrayLike | None = None,
        position: npt.ArrayLike | None = None,
    ) -> list[Event]:
        """Feed a block (m/s^2 at the stream's rate); returns the events that closed. ``speed``
        and ``position`` as :meth:`Detector.detect`, per sample of this block."""
        a = np.ascontiguousarray(accel, dtype=np.float64)
        if a.ndim != 1:
            raise ValueError(f"accel must be 1-D vertical acceleration, not {a.shape}")
        self._track(a.size, speed, position)
        x = a if self._resample is None else self._resample.process(a)
        x = x * self.detector.features.input_scale
        if self._cands is not None:
            return self._classify(self._cands.process(self._scales.process(x)[1]))
        rows = self._rows.process(x, self._speed_of)
        return self._to_events(self._events.process(self._score(rows)))

    def flush(self) -> list[Event]:
        """End of the recording: the events still open."""
        if self._cands is not None:
            cands = self._cands.process(self._scales.flush()[1])
            return self._classify(cands + self._cands.flush())
        rows = self._rows.flush(self._speed_of)
        segs = self._events.process(self._score(rows)) + self._events.flush()
        return self._to_events(segs)

    def _classify(self, items: list[Candidate | EarlyCandidate]) -> list[Event]:
        out: list[Event] = []
        cands = [c for c in items if isinstance(c, Candidate)]
        looks = [c for c in items if isinstance(c, EarlyCandidate)]
        early = {}
        if looks and self._early_net is not None:
            pe = self._early_net.predict(np.vstack([c.features for c in looks]))
            early = {c.start: row for c, row in zip(looks, pe, strict=True)}
        final = {}
        if cands:
            pf = self.detector.network.predict(np.vstack([c.features for c in cands]))
            final = {c.start: row for c, row in zip(cands, pf, strict=True)}
        rule = self.detector.rule
        for c in items:  # in the order they happened: an early look before its candidate
            if isinstance(c, EarlyCandidate):
                row = early.get(c.start)
                if row is not None and int(np.argmax(row)) == CLASSES.index("break"):
                    self._early_sent.add(c.start)
                    s = Segment(c.start, c.at, c.impact, float(row[-1]), "break", c.amplitude)
                    out += self._to_events([s], stage="early")
                continue
            row = final[c.start]
            if row.ndim == 1:  # one output per class: none, crack, break
                k = int(np.argmax(row))
                concludes = c.start in self._early_sent
                self._early_sent.discard(c.start)
                if k > 0 or concludes:
                    s = Segment(c.start, c.end, c.impact, float(row[k]), CLASSES[k], c.amplitude)
                    out += self._to_events([s])
            elif float(row) >= rule.open_level:
                out += self._to_events([Segment(c.start, c.end, c.impact, float(row))])
        return out

    def _score(self, rows: FloatArray) -> FloatArray:
        if rows.shape[0] == 0:
            return np.zeros(0)
        return self.detector.network.predict(rows)

    def _speed_of(self, first: int, n: int) -> FloatArray | None:
        if not self._spd_end:
            return None
        t = (first + np.arange(n)) / self.detector.features.fs - self.delay_s
        ends = np.array(self._spd_end)
        k = np.searchsorted(ends, t, side="right")
        v = np.append(np.array(self._spd_v), np.nan)
        out: FloatArray = v[np.minimum(k, ends.size)]
        return out

    def _track(
        self, n: int, speed: float | npt.ArrayLike | None, position: npt.ArrayLike | None
    ) -> None:
        if n == 0:
            return
        t0, t1 = self._n_in / self.fs, (self._n_in + n) / self.fs
        self._n_in += n
        v = None
        if speed is not None:
            v = np.broadcast_to(np.asarray(speed, dtype=np.float64), (n,))
            if np.any(v < 0) or np.any(np.isinf(v)):
                raise ValueError("speed must be non-negative m/s (NaN where unknown)")
            known = v[np.isfinite(v)]
            self._spd_end.append(t1)
            self._spd_v.append(float(known.mean()) if known.size else float("nan"))
        if position is not None:
            p = np.broadcast_to(np.asarray(position, dtype=np.float64), (n,))
            if not np.all(np.isfinite(p)):
                raise ValueError("position must be finite metres")
            # The given positions are those of the first and last samples (not the block end).
            x0, x1 = float(p[0]), float(p[-1])
            t1 = t0 + (n - 1) / self.fs
        elif v is not None:
            # Integrated speed (unknown stretches add nothing: position is then a lower bound).
            x0 = self._position
            x1 = x0 + float(np.nansum(v)) / self.fs
        else:
            return
        # Block ends only: positions between are interpolated linearly (exact for a speed
        # that is constant within a block, as CAN speed is at block rates).
        self._odo_t.extend((t0, t1))
        self._odo_x.extend((x0, x1))
        self._position = x1

    def _to_events(self, segs: list[Segment], stage: str = "final") -> list[Event]:
        fs = self.detector.features.fs
        out = []
        for s in segs:
            t = s.peak / fs - self.delay_s
            pos = (
                float(np.interp(t, np.array(self._odo_t), np.array(self._odo_x)))
                if self._odo_t
                else float("nan")
            )
            out.append(
                Event(
                    t=t,
                    position_m=pos,
                    kind=s.kind or kind_of(s.score, self.detector.rule),
                    score=s.score,
                    amplitude=s.amplitude,
                    stage=stage,
                    candidate=s.start if self._cands is not None else -1,
                )
            )
        return out
