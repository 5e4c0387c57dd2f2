"""The Detector pipeline on synthetic signatures: events, positions, stream = batch, files.

The network here is trained on a toy problem (two impulse sizes in noise) to exercise the
pipeline end to end; the physics-based training and evaluation are separate.
"""

from __future__ import annotations

import numpy as np
import pytest

from railfbg.detect.config import FeatureConfig
from railfbg.detect.detector import Detector
from railfbg.detect.events import EventRule
from railfbg.detect.features import features
from railfbg.detect.rbf import ModelFileError, RBFNetwork

FS = 1000.0


def same(a: list, b: list) -> bool:
    """Events equal; positions to 1e-9 m (block-wise odometry sums in another order)."""
    return len(a) == len(b) and all(
        (x.t, x.kind, x.score) == (y.t, y.kind, y.score)
        and (
            (np.isnan(x.position_m) and np.isnan(y.position_m))
            or abs(x.position_m - y.position_m) < 1e-9
        )
        for x, y in zip(a, b, strict=True)
    )


def signature(n: int, at: int, amp: float) -> np.ndarray:
    """A decaying 40 Hz ring-down starting at sample ``at`` (an impact's response)."""
    t = (np.arange(n) - at) / FS
    return np.where(t >= 0, amp * np.exp(-t * 60) * np.sin(2 * np.pi * 40 * t), 0.0)


def toy_signal(rng: np.random.Generator, hits: list[tuple[int, float]], n: int = 6000):
    x = rng.normal(0, 0.3, n)
    y = np.zeros(n)
    for at, amp in hits:
        x += signature(n, at, amp)
        y[at : at + 40] = 0.7 if amp < 30 else 1.0
    return x, y


@pytest.fixture(scope="module")
def detector() -> Detector:
    rng = np.random.default_rng(0)
    xs, ys = [], []
    for k in range(6):
        x, y = toy_signal(rng, [(1000 + 700 * k % 3000, 15.0), (3500 + 300 * k, 60.0)])
        xs.append(features(x, thresholds=[1.0, 2.0, 3.0, 4.0]))
        ys.append(y)
    net = RBFNetwork.fit(np.vstack(xs), np.concatenate(ys), n_hidden=40, seed=1)
    return Detector(
        net,
        FeatureConfig(fs=FS, thresholds=(1.0, 2.0, 3.0, 4.0)),
        EventRule(open_level=0.45, close_level=0.25, hold_samples=60),
    )


def test_finds_both_kinds_at_the_right_time_and_place(detector: Detector) -> None:
    rng = np.random.default_rng(7)
    x, _ = toy_signal(rng, [(2000, 15.0), (4200, 60.0)])
    events = detector.detect(x, FS, speed=20.0)
    assert [e.kind for e in events] == ["crack", "break"]
    for e, at in zip(events, (2.0, 4.2), strict=True):
        assert abs(e.t - at) < 0.05
        assert abs(e.position_m - 20.0 * e.t) < 1e-9
    assert np.isnan(detector.detect(x, FS)[0].position_m)


def test_stream_equals_batch_at_a_higher_input_rate(detector: Detector) -> None:
    # 4 kHz input: resampled to the model's 1 kHz with the decimator's delay compensated.
    rng = np.random.default_rng(8)
    x, _ = toy_signal(rng, [(2000, 15.0), (4200, 60.0)])
    x4 = np.repeat(x, 4) + rng.normal(0, 0.05, 4 * x.size)
    batch = detector.detect(x4, 4 * FS, speed=15.0)
    s = detector.stream(4 * FS)
    events = []
    for lo in range(0, x4.size, 777):
        events += s.process(x4[lo : lo + 777], speed=15.0)
    events += s.flush()
    assert same(events, batch)
    assert [e.kind for e in batch] == ["crack", "break"]
    assert abs(batch[0].t - 2.0) < 0.05 and abs(batch[1].t - 4.2) < 0.05


def test_save_load_and_bad_files(detector: Detector, tmp_path) -> None:
    detector.save(tmp_path / "d.npz")
    back = Detector.load(tmp_path / "d.npz")
    assert back.features == detector.features and back.rule == detector.rule
    x, _ = toy_signal(np.random.default_rng(9), [(3000, 60.0)])
    assert same(back.detect(x, FS), detector.detect(x, FS))
    detector.network.save(tmp_path / "net.npz")  # a bare network is not a detector
    with pytest.raises(ModelFileError, match="format"):
        Detector.load(tmp_path / "net.npz")
    (tmp_path / "trunc.npz").write_bytes((tmp_path / "d.npz").read_bytes()[:300])
    with pytest.raises(ModelFileError, match=r"trunc\.npz"):
        Detector.load(tmp_path / "trunc.npz")
    with pytest.raises(ValueError, match="below the model"):
        detector.detect(x, 500.0)
    with pytest.raises(ValueError, match="speed"):
        detector.detect(x, FS, speed=-3.0)
