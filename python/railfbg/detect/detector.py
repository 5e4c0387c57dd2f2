"""The Detector: vertical axle-box acceleration in, one Event per defect out.

Front end (here: :class:`DetectorStream`): resample to the model's rate (railfbg.dsp.Decimator,
its group delay compensated), scale to model units, the db3 cascade. Back end
(railfbg.detect.backend): the cascade's columns aligned with the signal, candidates, networks,
events. On the car the engine computes the front end's blocks and feeds a back end directly
(``Detector.backend``); offline, ``detect`` on a whole signal and ``stream`` on blocks give the
same events.

Model files are one .npz: the network's arrays (and the early network's, prefixed ``early/``,
when there is one) and a JSON metadata string holding the format version, the feature
configuration (rate, wavelet, levels, thresholds, input scale), the event rule and the decision
(calibration and operating points, railfbg.detect.classes). Never pickle.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from railfbg.detect.backend import DetectorBackend
from railfbg.detect.classes import Calibration, Decision, OperatingPoint
from railfbg.detect.config import FeatureConfig, Network
from railfbg.detect.events import Event, EventRule
from railfbg.detect.memory import RunMemory
from railfbg.detect.rbf import Committee, ModelFileError, RBFNetwork, load_npz, network_from_arrays
from railfbg.detect.trackmap import TrackMap
from railfbg.dsp import Decimator, WaveletCascade

FORMAT = "railfbg.detector"
VERSION = 2
"""2: the decision (calibration, operating points) is stored; version 1 files still load."""
DEFAULT_MODEL = Path(__file__).with_name("models") / "default.npz"

FloatArray = npt.NDArray[np.float64]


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
    decision: Decision = field(default_factory=Decision)
    """The final network's calibration and operating point (argmax when uncalibrated)."""
    early_decision: Decision = field(default_factory=Decision)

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
        arrays, meta = load_npz(p, FORMAT, (1, VERSION))
        try:
            features = FeatureConfig.from_dict(meta["features"])
            rule = EventRule(**meta["rule"])
            decision = _decision(meta.get("decision"))
            early_decision = _decision(meta.get("early_decision"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{p}: bad feature, event or decision settings ({exc})") from None
        network = network_from_arrays(arrays, meta.get("network", {}), str(p))
        early = None
        if "early_network" in meta:
            sub = {k[len("early/") :]: v for k, v in arrays.items() if k.startswith("early/")}
            early = network_from_arrays(sub, meta["early_network"], f"{p} (early network)")
        try:
            return cls(
                network, features, rule, meta.get("training", {}), early, decision, early_decision
            )
        except ValueError as exc:
            raise ModelFileError(f"{p}: {exc}") from None

    def save(self, path: str | Path) -> None:
        """Write the detector as one .npz (arrays + JSON metadata)."""
        if not isinstance(self.network, (RBFNetwork, Committee)):
            raise TypeError(f"only RBF detectors are saved, not {type(self.network).__name__}")
        meta: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "features": asdict(self.features),
            "rule": asdict(self.rule),
            "network": self.network.meta,
            "decision": _decision_dict(self.decision),
            "early_decision": _decision_dict(self.early_decision),
            "training": self.meta,
        }
        arrays: dict[str, Any] = dict(self.network.arrays())
        if self.early_network is not None:
            if not isinstance(self.early_network, (RBFNetwork, Committee)):
                raise TypeError("only an RBF early network is saved")
            meta["early_network"] = self.early_network.meta
            arrays.update({f"early/{k}": v for k, v in self.early_network.arrays().items()})
        arrays["meta_json"] = np.array(json.dumps(meta))
        np.savez(Path(path), **arrays)

    def backend(self, early: bool = False, delay_s: float = 0.0) -> DetectorBackend:
        """The back end alone, for blocks the engine (or a front end) computed: see
        :class:`railfbg.detect.backend.DetectorBackend`. ``early`` (with an early network)
        also gives early break events; ``delay_s`` is taken off event times."""
        return DetectorBackend(
            self.features,
            self.rule,
            self.network,
            self.early_network if early else None,
            self.decision,
            self.early_decision,
            delay_s,
        )

    def stream(
        self,
        fs: float,
        early: bool = False,
        track_map: TrackMap | None = None,
        rail: str = "",
        struck: str = "all",
    ) -> DetectorStream:
        """An incremental detector for blocks of acceleration sampled at ``fs`` Hz; with
        ``early`` (and an early network), also early break events (see :class:`Event`). With
        ``track_map``, the stream is one run against it (see :meth:`detect`); ``flush`` ends
        the run and updates the map."""
        return DetectorStream(self, fs, early, track_map, rail, struck=struck)

    def detect(
        self,
        accel: npt.ArrayLike,
        fs: float,
        speed: float | npt.ArrayLike | None = None,
        position: npt.ArrayLike | None = None,
        track_map: TrackMap | None = None,
        early: bool = False,
        rail: str = "",
        struck: str = "all",
    ) -> list[Event]:
        """Events in vertical axle-box acceleration (m/s^2) sampled at ``fs`` Hz (with
        ``early``, the early break events too: see :meth:`stream`).

        ``speed`` (m/s, a constant or one value per sample; NaN where unknown) selects the
        threshold band and, integrated, gives positions; ``position`` (m per sample, from an
        odometer) gives positions directly. Without either, positions are NaN.

        ``track_map`` (railfbg.detect.TrackMap): the call is one run over (part of) the line
        on ``rail`` ("left", "right", "" unknown). Positions are aligned on the map's landmarks
        (events report the corrected position), ``Event.known``/``change`` are set from the
        map as it was before the run, and then the map learns every candidate of the run
        (railfbg.detect.memory). With a map, every event is judged on the whole run's alignment
        (a stream judges each as it comes, on the alignment so far). ``struck``: which of the
        map's struck-like-a-feature calls are made (railfbg.detect.memory.STRUCK_FORMS: "all",
        "breaks", "off"). Without a map, nothing of this runs."""
        s = DetectorStream(self, fs, early, track_map, rail, defer=True, struck=struck)
        return s.process(accel, speed, position) + s.flush()


def _decision(d: dict[str, Any] | None) -> Decision:
    if d is None:
        return Decision()
    cal = d.get("calibration")
    vig = d.get("vigilant")
    return Decision(
        None if cal is None else Calibration.from_dict(cal),
        OperatingPoint(**d.get("point", {})),
        None if vig is None else OperatingPoint(**vig),
    )


def _decision_dict(d: Decision) -> dict[str, Any]:
    return {
        "calibration": None if d.calibration is None else d.calibration.to_dict(),
        "point": asdict(d.point),
        "vigilant": None if d.vigilant is None else asdict(d.vigilant),
    }


class DetectorStream:
    """The front end (resampling, input scale, cascade) and a back end: blocks in, events out;
    identical to ``Detector.detect`` on the concatenated signal. With ``track_map``, one run
    against the map (railfbg.detect.memory; ``defer`` holds the events until ``flush`` and
    judges them on the whole run's alignment, as ``detect`` does)."""

    def __init__(
        self,
        detector: Detector,
        fs: float,
        early: bool = False,
        track_map: TrackMap | None = None,
        rail: str = "",
        defer: bool = False,
        struck: str = "all",
    ) -> None:
        fc = detector.features
        if not (np.isfinite(fs) and fs >= fc.fs):
            raise ValueError(f"the signal's rate {fs} Hz is below the model's {fc.fs} Hz")
        self.detector = detector
        self.fs = float(fs)
        self._resample = None if fs == fc.fs else Decimator(fs, fc.fs)
        delay_s = 0.0 if self._resample is None else self._resample.delay / fc.fs
        self._cascade = WaveletCascade(fc.wavelet, fc.levels, [0.0] * fc.levels)
        self.backend = detector.backend(early, delay_s)
        self._n_in = 0
        self.memory: RunMemory | None = None
        """The run against a track map (None without one)."""
        if track_map is not None:
            self.memory = RunMemory(
                track_map,
                fc,
                rail,
                self.backend.odometry.position,
                defer=defer,
                decision=self.backend.decision,
                struck=struck,
            )
            self.backend.observer = self.memory.seen

    @property
    def delay_s(self) -> float:
        """Resampler group delay (s): event times are corrected by it."""
        return self.backend.delay_s

    @property
    def undecided_from_s(self) -> float:
        """Stream time (s) before which every event has been reported (see the back end)."""
        return self.backend.undecided_from_s

    def open_candidate(self) -> tuple[float, float] | None:
        """The open candidate's largest impact so far: (stream time s, amplitude in model
        units), or None."""
        return self.backend.open_candidate()

    @property
    def lag_s(self) -> float:
        """How far (s) the detector's decisions trail the input: resampler delay, cascade
        alignment and the candidate stage, plus the event rule's hold."""
        return self.delay_s + self.backend.lag_s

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
        odo = self.backend.odometry
        t0 = self._n_in / self.fs
        odo.track(t0, a.size, self.fs, speed, position)
        self._n_in += a.size
        x = a if self._resample is None else self._resample.process(a)
        x = x * self.detector.features.input_scale
        events = self.backend.feed(x, self._cascade.process(x).details)
        if self.memory is None:
            return events
        if a.size:
            self.memory.span(odo.position(t0))
            self.memory.span(odo.position((self._n_in - 1) / self.fs))
        return self.memory.annotate(events)

    def flush(self) -> list[Event]:
        """End of the recording: the events still open (with a track map: the run ends, and
        the map learns what it saw)."""
        z = np.zeros(max(self._cascade.delays))
        events = self.backend.flush((z, self._cascade.process(z).details))
        if self.memory is None:
            return events
        events = self.memory.annotate(events, final=True)
        return events + self.memory.finish()
