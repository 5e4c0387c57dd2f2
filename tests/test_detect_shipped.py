"""The shipped model on passes it never saw: break recall must not fall as the signal gets
cleaner (a detector leaning on noise-relative amplitudes does exactly that), and the model file
carries its calibration and operating points."""

from __future__ import annotations

import numpy as np
import pytest

from railfbg.detect.corpus import draw_physics
from railfbg.detect.dataset import add_noise
from railfbg.detect.detector import Detector
from railfbg.sim import Scenario, simulate

SNRS = (3.0, 10.0, 30.0, 100.0, None)  # None: the clean signal


@pytest.fixture(scope="module")
def breaks() -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Eight free-ended breaks of 20-100 mm at 8-30 m/s over randomised track and vehicles
    (seeds the training corpus does not use)."""
    rng = np.random.default_rng(20261216)
    out = []
    for i in range(8):
        speed = float(rng.uniform(8.0, 30.0))
        phys = draw_physics(rng)
        at = 2.0 + speed * 0.5
        scen = Scenario.from_dict(
            {
                "speed": speed,
                "overrides": phys["overrides"],
                "track_length": 4.0 + speed,
                "start_position": 2.0,
                "duration": 1.0,
                "seed": 900 + i,
                "items": [{"kind": "break", "position": at, "gap": float(rng.uniform(0.02, 0.1))}],
                "irregularity": {"psd": "fra", "track_class": 5},
            }
        )
        r = simulate(scen)
        out.append((np.asarray(r.acceleration["wheel"]), r.x, at))
    return out


def test_break_recall_does_not_fall_as_the_signal_gets_cleaner(breaks) -> None:
    det = Detector.load()
    found = []
    for snr in SNRS:
        n = 0
        for k, (a, x, at) in enumerate(breaks):
            noisy = add_noise(a - a.mean(), snr, np.random.default_rng([k, 7]))
            events = det.detect(noisy, 1000.0, position=x)
            n += any(e.kind == "break" and abs(e.position_m - at) < 3.0 for e in events)
        found.append(n)
    assert found == sorted(found), f"breaks called a break at SNR {SNRS}: {found}"
    assert found[-1] >= 1


def test_the_shipped_model_is_calibrated_with_its_operating_points() -> None:
    det = Detector.load()
    assert det.decision.calibration is not None
    cal = det.meta["calibration"]["final"]
    budget = cal["budget"]
    assert cal["break_per_1000_features"] <= budget["break_per_1000_features"]
    assert cal["break_per_100km"] <= budget["break_per_100km"]
    assert 0 < det.decision.point.break_min <= 1
