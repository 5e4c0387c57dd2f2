"""One chain from the engine to the detector: the engine configured from the model feeds the
detector's back end directly, and gives the offline detector's events bit for bit.

The capture is real format (simulated wheel passes -> the interrogator forward model ->
photodiode counts in a .rfbg), replayed through the Rust engine's threads; the offline side is
``Detector.detect`` on the decimated acceleration the engine handed out.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from railfbg.detect.detector import Detector
from railfbg.detect.events import Event
from railfbg.dsp import Chain, WaveletCascade
from railfbg.edge.engine import Engine, EngineConfig, FeatureBlock, ModelMismatch
from railfbg.edge.pipeline import FixedSpeed, Pipeline, load_detector
from railfbg.errors import CalibrationError, RailfbgError
from railfbg.ingest import Calibration, read_capture
from railfbg.sim import Scenario, TrackItem
from railfbg.sim.interrogator import InterrogatorModel
from test_edge import argmax_decisions, sim_capture

FS_IN = 1_000_000
SECONDS = 1.6


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """1.6 s at 1 MS/s, 10 m/s: a 40 mm break on the left rail 4 m in and another on the right
    10 m in (so both axle boxes have events, apart in time: with the shipped model the right
    one is an early break look that its candidate then concludes otherwise)."""
    d = tmp_path_factory.mktemp("chain")
    sc = dict(
        speed=10.0, track_length=24.0, start_position=2.0, duration=SECONDS, output_rate=10_000.0
    )
    left = Scenario(**sc, items=(TrackItem("break", 6.0, gap=0.04),), seed=1)
    right = Scenario(**sc, items=(TrackItem("break", 12.0, gap=0.04),), seed=3)
    return sim_capture(d / "breaks.rfbg", SECONDS, left, right)


class RecordingSpeed:
    """A bench's fixed speed that keeps what it told the pipeline, block by block, so that the
    offline detector is given the very same speed and position arrays."""

    def __init__(self, speed_mps: float) -> None:
        self.inner = FixedSpeed(speed_mps)
        self.blocks: list[tuple[np.ndarray, np.ndarray]] = []

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, p = self.inner.at(t)
        self.blocks.append((s, p))
        return s, p


def _engine_run(
    det: Detector, cap: Path, cal: Path, block_samples: int
) -> tuple[list[FeatureBlock], list[Event], RecordingSpeed]:
    """The car's path: engine (configured from the model) -> pipeline; the events of every
    detection the pipeline made (early and final), in order."""
    cfg = EngineConfig.for_detector(
        det, source=str(cap), calibration=Calibration.load(cal), block_samples=block_samples
    )
    odo = RecordingSpeed(10.0)
    p = Pipeline(det, fleet="f", vehicle="v", columns={"left": 2, "right": 5}, odometry=odo)
    blocks: list[FeatureBlock] = []
    found = []
    with Engine(cfg) as engine:
        for b in engine:
            blocks.append(b)
            found += p.process(b)
    found += p.flush()
    return blocks, [d.event for d in found], odo


def _key(e: Event) -> tuple[object, ...]:
    return (e.t, e.kind, e.score, e.position_m, e.amplitude, e.stage, e.candidate)


def _reported(events: list[Event]) -> list[Event]:
    """The events a pipeline makes an alert of: a "none" conclusion only withdraws an early
    alert, so one with no early event before it says nothing."""
    early = {e.candidate for e in events if e.stage == "early"}
    return [e for e in events if e.kind != "none" or e.candidate in early]


@pytest.mark.parametrize("block_samples", [100, 37])
def test_the_car_path_gives_the_offline_detectors_events_bit_for_bit(
    capture: tuple[Path, Path], block_samples: int
) -> None:
    cap, cal = capture
    shipped, _ = load_detector("default")
    det = argmax_decisions(shipped)  # the comparison needs events on this one capture
    assert det.features.input_scale != 1.0  # the scale is on the path under test
    blocks, car, odo = _engine_run(det, cap, cal, block_samples)
    acc = np.concatenate([b.acceleration for b in blocks])
    speed = np.concatenate([s for s, _ in odo.blocks])
    position = np.concatenate([p for _, p in odo.blocks])
    offline: list[Event] = []
    for col in (2, 5):
        a = np.ascontiguousarray(acc[:, col])
        # Detector.detect on the same decimated acceleration: everything but the position, whose
        # odometry the back end records at block ends (interpolated between), so it is compared
        # against the same front end fed the engine's blocks (bit for bit) and against one
        # whole block to 1 um.
        whole = det.detect(a, det.features.fs, speed=speed, position=position, early=True)
        stream = det.stream(det.features.fs, early=True)
        split = []
        at = 0
        for b in blocks:
            n = b.n
            split += stream.process(a[at : at + n], speed[at : at + n], position[at : at + n])
            at += n
        split += stream.flush()
        assert [_key(e)[:3] + _key(e)[4:] for e in whole] == [
            _key(e)[:3] + _key(e)[4:] for e in split
        ]
        assert np.allclose([e.position_m for e in whole], [e.position_m for e in split], atol=1e-6)
        offline += split
    offline.sort(key=lambda e: (e.t, e.stage != "early"))
    car_sorted = sorted(car, key=lambda e: (e.t, e.stage != "early"))
    # (early events, when the model's early look calls one, are in the comparison too)
    assert ("final", "break") in {(e.stage, e.kind) for e in car}
    assert [_key(e) for e in car_sorted] == [_key(e) for e in _reported(offline)]
    # The left break was found where the wheel met it; the right rail had events too.
    finals = [e.position_m for e in car if e.stage == "final" and e.kind == "break"]
    assert any(abs(x - 4.0) < 0.5 for x in finals)
    assert any(abs(e.position_m - 10.0) < 0.5 for e in offline)


def test_block_details_are_the_cascade_of_the_scaled_acceleration(
    capture: tuple[Path, Path],
) -> None:
    cap, cal = capture
    scale = 1 / 9.80665
    cfg = EngineConfig(source=str(cap), calibration=Calibration.load(cal), input_scale=scale)
    with Engine(cfg) as engine:
        assert engine.info.input_scale == scale
        blocks = list(engine)
    acc = np.concatenate([b.acceleration for b in blocks])
    details = np.concatenate([b.details for b in blocks], axis=2)
    for col in (2, 5):
        x = np.ascontiguousarray(acc[:, col]) * scale
        want = WaveletCascade("db3", 4).process(x).details
        assert np.array_equal(details[col], want)
    # Acceleration itself stays m/s^2: the Python Chain (the same Rust chain, one column) agrees.
    counts = read_capture(cap).counts
    chain = Chain(Calibration.load(cal), column=2, input_scale=scale)
    blk = chain.process(counts)
    assert np.array_equal(blk.acceleration, acc[:, 2])
    assert np.array_equal(blk.cascade.details, details[2])
    assert chain.fs_in == FS_IN and chain.input_scale == scale


def _features(**kw: object) -> SimpleNamespace:
    base: dict[str, object] = dict(
        fs=1000.0, wavelet="db3", levels=4, thresholds=None, input_scale=1.0
    )
    return SimpleNamespace(features=SimpleNamespace(**{**base, **kw}))


@pytest.mark.parametrize(
    ("features", "message"),
    [
        ({"fs": 2e6}, r"m\.npz: the model runs at 2e\+06 Hz, above the interrogator's 1e\+06 Hz"),
        ({"fs": 1000.0001}, r"m\.npz: the engine cannot serve its rate: "),
        ({"wavelet": "haar9"}, r"m\.npz: the engine cannot serve its cascade: .*haar9"),
        ({"levels": 0}, r"m\.npz: the engine cannot serve its cascade: .*levels"),
        ({"levels": 99}, r"m\.npz: the engine cannot serve its cascade: .*levels"),
    ],
)
def test_a_model_the_engine_cannot_serve_is_refused_in_one_line(
    features: dict[str, object], message: str
) -> None:
    cal = InterrogatorModel(seed=3).calibration()
    with pytest.raises(ModelMismatch, match=message) as err:
        EngineConfig.for_detector(
            _features(**features),  # type: ignore[arg-type]
            source="x.rfbg",
            calibration=cal,
            model="m.npz",
        )
    assert "\n" not in str(err.value)
    assert isinstance(err.value, RailfbgError) and isinstance(err.value, ValueError)


def test_the_engine_takes_the_models_rate_wavelet_levels_and_scale() -> None:
    cal = InterrogatorModel(seed=3).calibration()
    det, _ = load_detector("default")
    cfg = EngineConfig.for_detector(det, source="x.rfbg", calibration=cal, pace="recorded")
    fc = det.features
    assert (cfg.fs_out, cfg.wavelet, cfg.levels, cfg.input_scale) == (
        fc.fs,
        fc.wavelet,
        fc.levels,
        fc.input_scale,
    )
    assert cfg.pace == "recorded"
    with pytest.raises(CalibrationError, match="calibration"):
        EngineConfig.for_detector(det, source="x.rfbg", calibration="{}")


def test_a_pipeline_refuses_blocks_at_another_rate_or_with_other_levels() -> None:
    det, _ = load_detector("default")
    with pytest.raises(ValueError, match="blocks at 2000 Hz cannot feed a model that runs at 1000"):
        Pipeline(det, fleet="f", vehicle="v", columns={"left": 2}, fs=2000.0)
    p = Pipeline(det, fleet="f", vehicle="v", columns={"left": 2})
    z = np.zeros((10, 6))
    bad = FeatureBlock(0, 0, 0, z, np.zeros((6, 3, 10)), np.zeros((6, 3, 10)), z > 0)
    with pytest.raises(ValueError, match=r"block 0: details of shape \(6, 3, 10\), expected"):
        p.process(bad)
