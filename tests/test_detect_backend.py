"""The back end fed with cascade blocks computed outside (as the engine does on the car) gives
the same events, bit for bit, as ``Detector.detect`` on the same signal."""

from __future__ import annotations

import numpy as np
import pytest

from railfbg.detect.detector import Detector
from railfbg.dsp import WaveletCascade

FS = 1000.0


def impacts(rng: np.random.Generator, n: int = 8000) -> np.ndarray:
    """Rough-track noise with three decaying impacts of 3, 15 and 60 g (m/s^2)."""
    x = rng.normal(0.0, 2.0, n)
    t = np.arange(n) / FS
    for at, amp in ((2.0, 30.0), (4.0, 150.0), (6.0, 600.0)):
        dt = t - at
        x += np.where(dt >= 0, amp * np.exp(-dt * 80) * np.sin(2 * np.pi * 120 * dt), 0.0)
    return x


@pytest.mark.parametrize("block", [1, 37, 100, 8000])
def test_backend_on_outside_blocks_equals_detect(block: int) -> None:
    det = Detector.load()
    x = impacts(np.random.default_rng(3))
    # Detect's stream, watched: every candidate the back end closes and the network's outputs
    # on it (whatever the model then calls), and the events.
    seen_want: list[tuple[int, str, list[float]]] = []
    s = det.stream(FS, early=True)
    s.backend.observer = lambda c, k, t, pos, y: seen_want.append((c.start, k, list(y)))
    want = s.process(x, speed=20.0) + s.flush()
    assert [(e.t, e.kind, e.score, e.stage) for e in want] == [
        (e.t, e.kind, e.score, e.stage) for e in det.detect(x, FS, speed=20.0, early=True)
    ]
    assert len(seen_want) >= 3, (
        "the signal must raise candidates for the comparison to mean anything"
    )
    fc = det.features
    cascade = WaveletCascade(fc.wavelet, fc.levels, [0.0] * fc.levels)
    be = det.backend(early=True)
    seen_got: list[tuple[int, str, list[float]]] = []
    be.observer = lambda c, k, t, pos, y: seen_got.append((c.start, k, list(y)))
    got = []
    for i in range(0, x.size, block):
        xs = x[i : i + block] * fc.input_scale
        got += be.process(xs, cascade.process(xs).details, speed=20.0)
    z = np.zeros(max(cascade.delays))
    got += be.flush((z, cascade.process(z).details))
    assert seen_got == seen_want
    assert [(e.t, e.kind, e.score, e.stage, e.candidate) for e in got] == [
        (e.t, e.kind, e.score, e.stage, e.candidate) for e in want
    ]
    np.testing.assert_allclose([e.position_m for e in got], [e.position_m for e in want], atol=1e-9)


def test_backend_refuses_misshapen_details() -> None:
    be = Detector.load().backend()
    with pytest.raises(ValueError, match="details"):
        be.process(np.zeros(10), np.zeros((3, 10)))
