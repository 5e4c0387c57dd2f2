"""The two-stage detector's parts: running noise level, candidates, their features, chunking."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import pywt
from hypothesis import given, settings
from hypothesis import strategies as st

from railfbg.detect.candidates import (
    Candidate,
    CandidateConfig,
    CandidateStream,
    EarlyCandidate,
    event_features,
)
from railfbg.detect.config import FeatureConfig
from railfbg.detect.detector import Detector
from railfbg.detect.features import ScaleStream
from railfbg.detect.noise import MAD_TO_SIGMA, NoiseConfig, NoiseStream
from railfbg.detect.rbf import RBFNetwork

FS = 1000.0


def _details(x: np.ndarray) -> np.ndarray:
    s = ScaleStream()
    return np.vstack([s.process(x)[1], s.flush()[1]])


def test_scale_stream_lines_up_with_pywt_swt() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=1024)
    d = _details(x)
    swt = pywt.swt(x, "db3", level=4, norm=False, trim_approx=True)
    inner = slice(150, 1024 - 150)
    for j in range(4):
        np.testing.assert_allclose(d[inner, j], swt[-1 - j][inner], atol=1e-9)


def test_noise_level_is_the_mad_and_a_spike_does_not_move_it() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(0.0, [1.0, 2.0, 4.0, 8.0], size=(4000, 4))
    cfg = NoiseConfig(block=50, history=40)
    _, sigma = NoiseStream(4, cfg).process(d)
    # After the history fills, sigma is the median of the recent blocks' MAD/0.6745.
    np.testing.assert_allclose(sigma[-1], [1.0, 2.0, 4.0, 8.0], rtol=0.08)
    block = d[-50:]
    np.testing.assert_allclose(
        np.median(np.abs(block), axis=0) * MAD_TO_SIGMA,
        NoiseStream(4, NoiseConfig(block=50, history=1)).process(block)[1][0],
    )
    spiked = d.copy()
    spiked[3000:3050] *= 50.0  # one block of a large event
    _, s2 = NoiseStream(4, cfg).process(spiked)
    np.testing.assert_allclose(s2[3049], sigma[3049], rtol=0.05)


def test_the_finer_scales_are_floored_relative_to_the_coarsest() -> None:
    rng = np.random.default_rng(4)
    # Fine scales 1000 and 30 times quieter than the coarsest, one 10 times louder.
    d = rng.normal(0.0, [0.004, 0.1, 40.0, 4.0], size=(4000, 4))
    _, plain = NoiseStream(4, NoiseConfig()).process(d)
    _, floored = NoiseStream(4, NoiseConfig(coarse_ratio=0.05)).process(d)
    np.testing.assert_allclose(plain[-1], [0.004, 0.1, 40.0, 4.0], rtol=0.08)
    # max(level, 0.05 x the coarsest's level), the coarsest itself untouched.
    want = np.maximum(plain[-1], 0.05 * plain[-1, 3])
    want[3] = plain[-1, 3]
    np.testing.assert_allclose(floored[-1], want, rtol=1e-12)
    assert floored[-1, 0] == pytest.approx(0.05 * plain[-1, 3])
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="coarse_ratio"):
            NoiseConfig(coarse_ratio=bad)


def test_noise_level_comes_from_earlier_blocks_and_holds_nothing_back() -> None:
    rng = np.random.default_rng(3)
    d = rng.normal(0.0, 1.0, size=(1000, 2)) * np.linspace(1.0, 3.0, 1000)[:, None]
    cfg = NoiseConfig(block=50, history=4)
    ns = NoiseStream(2, cfg)
    first, _ = ns.process(d[:30])
    assert first.shape[0] == 0 and ns.held == 30  # the first block is held until complete
    out_d, out_s = ns.process(d[30:77])
    assert out_d.shape[0] == 77 and ns.held == 0  # after it, every sample comes out at once
    rest_d, rest_s = ns.process(d[77:])
    sigma = np.vstack([out_s, rest_s])
    np.testing.assert_array_equal(np.vstack([out_d, rest_d]), d)
    mads = [np.median(np.abs(d[i : i + 50]), axis=0) * MAD_TO_SIGMA for i in range(0, 1000, 50)]
    for k in range(1, 20):  # block k: the median of the (up to) 4 blocks before it
        np.testing.assert_allclose(sigma[50 * k], np.median(mads[max(k - 4, 0) : k], axis=0))
        np.testing.assert_array_equal(sigma[50 * k + 49], sigma[50 * k])
    np.testing.assert_allclose(sigma[0], mads[0])


def test_candidates_find_each_impact_where_it_is() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 0.01, 6000)
    hits = [1500, 3200, 4700]
    for k in hits:
        x[k] += 1.0  # an impulse: 100 sigma
    cs = CandidateStream(4, FS, CandidateConfig())
    d = _details(x)
    items = cs.process(d) + cs.flush()
    cands = [c for c in items if isinstance(c, Candidate)]
    impacts = [c.impact for c in cands]
    for k in hits:
        assert min(abs(i - k) for i in impacts) <= 2
    assert len(cands) == len(hits)  # noise alone never reached tau (4.69 sigma) here
    # Each candidate's early look comes before it, 20 samples after its first impact (the
    # aligned coarse scales open the candidate ~25 samples before the impulse itself).
    looks = [c for c in items if isinstance(c, EarlyCandidate)]
    assert len(looks) == len(cands)
    for look, cand in zip(looks, cands, strict=True):
        assert items.index(look) < items.index(cand)
        assert look.start == cand.start < look.impact
        assert abs(look.impact - cand.impact) <= 2
        assert -3 <= look.at - CandidateConfig().early - cand.impact <= 0  # first hit, peak
        np.testing.assert_array_equal(look.features, cand.early_features)


def test_noise_alone_rarely_makes_a_candidate() -> None:
    x = np.random.default_rng(2).normal(size=60_000)  # one minute at 1 kHz
    cs = CandidateStream(4, FS, CandidateConfig())
    n = sum(isinstance(c, Candidate) for c in cs.process(_details(x)) + cs.flush())
    # tau = sqrt(2 ln(60 fs)): about one crossing per scale per minute for Gaussian noise.
    assert cs.tau == math.sqrt(2 * math.log(60_000))
    assert n <= 8


def test_event_features_of_a_known_span() -> None:
    u = np.zeros((100, 4))
    a = np.full((100, 4), 0.5)
    u[20, 0], u[60, 0] = 10.0, 8.0  # two impacts on the finest scale
    u[30, 3] = 6.0  # coarse scale peaks 10 samples after the first impact
    f = event_features(u, a, 4.0, FS, CandidateConfig(features=1))
    assert f[0] == np.log1p(10.0)
    assert f[3] == np.log1p(6.0)
    assert f[4] == np.log10(0.5 + 1e-6)
    assert f[12] == 2 / 100  # fraction above tau on scale 1
    assert math.isclose(f[16 + 3], (30 - 20) / FS)  # lag of scale 4's peak
    assert math.isclose(f[-3], math.log(100 / FS))
    assert f[-2] == 2  # two separate impacts
    assert math.isclose(f[-1], 1.0, rel_tol=1e-9)  # all coarse energy after the first impact


def test_event_features_v2_of_a_known_span() -> None:
    # Scale 1: an impact of 2 g at sample 20 and a second of 1 g at 60; scale 4: 0.1 g
    # everywhere but 1 g at 30 and a ring of 0.5 g over 40-59 (6-36 samples after its peak).
    m = 100
    u = np.zeros((m, 4))
    a = np.full((m, 4), 0.1)
    a[20, 0], a[60, 0] = 2.0, 1.0
    u[20, 0], u[60, 0] = 10.0, 8.0
    a[30, 3], u[30, 3] = 1.0, 6.0
    a[40:60, 3] = 0.5
    u[5, 3] = 2.0  # coarse activity before the first impact
    f = event_features(u, a, 4.0, FS, CandidateConfig(features=2))
    assert f.size == CandidateConfig(features=2).n_features(4) == 25
    assert f[0] == np.log1p(10.0) and f[3] == np.log1p(6.0)
    assert f[4] == np.log10(2.0 + 1e-6) and f[7] == np.log10(1.0 + 1e-6)
    e = (a**2).sum(axis=0)
    np.testing.assert_allclose(f[8:12], e / e.sum())
    # Scale 4's ring-down: samples 36-65 after a peak at 30 hold 20 x 0.25 + 10 x 0.01; the
    # peak's window 27-33 holds 1 + 6 x 0.01.
    assert math.isclose(f[15], math.log10((20 * 0.25 + 10 * 0.01 + 1e-12) / (1.06 + 1e-12)))
    assert math.isclose(f[16 + 3], (30 - 20) / FS)  # lag of scale 4's peak
    assert math.isclose(f[-5], math.log(m / FS))
    assert f[-4] == 2  # two separate impacts
    assert math.isclose(f[-2], (60 - 20) / FS)  # from the first impact to the other
    assert math.isclose(f[-1], math.log1p(4.0 / 17))  # mean u^2 of scale 4 over 0..16
    # Set 3 is set 2 and the energy map: each scale's share of its energy per window around
    # the finest scale's impact at 20 (windows clipped to the span).
    f3 = event_features(u, a, 4.0, FS, CandidateConfig(features=3))
    np.testing.assert_array_equal(f3[:25], f)
    from railfbg.detect.candidates import ENERGY_WINDOWS

    for w, (lo, hi) in enumerate(ENERGY_WINDOWS):
        seg = (a[max(20 + lo, 0) : max(20 + hi, 0)] ** 2).sum(axis=0)
        np.testing.assert_allclose(f3[25 + 4 * w : 25 + 4 * (w + 1)], seg / e)


def _event_detector() -> Detector:
    fc = FeatureConfig(kind="event")
    n = CandidateConfig().n_features(4)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, n))
    # A toy rule on the finest scale's peak (log10 g, input 0): above 2 g a break, above 1 g a
    # crack; the networks learn it well enough to call the test signal's impacts.
    y = np.eye(3)[(x[:, 0] > 0).astype(int) + (x[:, 0] > 0.3).astype(int)]
    early = RBFNetwork.fit(x, y, n_hidden=8, seed=1, balance=True)
    return Detector(
        RBFNetwork.fit(x, y, n_hidden=12, seed=0, balance=True), fc, early_network=early
    )


@settings(max_examples=15, deadline=None)
@given(cuts=st.lists(st.integers(0, 8000), max_size=6), early=st.booleans())
def test_event_detector_streams_like_batch(cuts: list[int], early: bool) -> None:
    det = _event_detector()
    rng = np.random.default_rng(5)
    x = rng.normal(0.0, 0.05, 8000)
    for k in (900, 2500, 2540, 6100, 7990):
        x[k] += rng.uniform(1, 5)
    whole = det.detect(x, FS, position=np.arange(x.size) * 0.02, early=early)
    if early:  # the early events are there, and each is concluded by one final event
        firsts = [e.candidate for e in whole if e.stage == "early"]
        assert firsts and all(
            sum(f.stage == "final" and f.candidate == c for f in whole) == 1 for c in firsts
        )
    else:
        assert all(e.stage == "final" and e.kind != "none" for e in whole)
    s = det.stream(FS, early)
    bounds = [0, *sorted(cuts), x.size]
    pos = np.arange(x.size) * 0.02
    parts = []
    for lo, hi in itertools.pairwise(bounds):
        parts += s.process(x[lo:hi], position=pos[lo:hi])
    parts += s.flush()

    # The same events; positions to a nm (interpolated between other block ends).
    def key(es: list) -> list:
        return [dataclasses.replace(e, position_m=round(e.position_m, 9)) for e in es]

    assert key(parts) == key(whole)


def test_event_model_file_round_trip(tmp_path) -> None:
    det = _event_detector()
    det.save(tmp_path / "m.npz")
    back = Detector.load(tmp_path / "m.npz")
    assert back.features == det.features
    x = np.random.default_rng(6).normal(0.0, 0.05, 3000)
    x[1000] += 3.0
    assert back.detect(x, FS, 12.0) == det.detect(x, FS, 12.0)  # NaN positions without speed
    assert back.detect(x, FS, 10.0, early=True) == det.detect(x, FS, 10.0, early=True)
    assert back.early_network is not None and det.early_network is not None
    f = np.random.default_rng(7).normal(size=(5, CandidateConfig().n_features(4)))
    np.testing.assert_array_equal(back.early_network.predict(f), det.early_network.predict(f))
