"""Inputs: wheel envelope, irregularity PSDs and seeds, labels, broken rail, scenario errors, CLI."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.signal import welch

from railfbg.cli import main
from railfbg.sim import Irregularity, Scenario, SimResult, TrackItem, simulate
from railfbg.sim.irregularity import generate, psd
from railfbg.sim.profile import LABELS, build_profile, labels_at, wheel_envelope


def test_envelope_bridges_a_sharp_notch_with_the_circle_sag() -> None:
    r, length = 0.4826, 0.03
    x = np.arange(-0.2, 0.2, 1e-4)
    depth = np.where(np.abs(x) <= length / 2, 5e-3, 0.0)
    centre, contact = wheel_envelope(x, depth, r)
    sag = r - np.sqrt(r**2 - (length / 2) ** 2)
    assert centre.max() == pytest.approx(sag, rel=2e-3)
    # Over the notch the wheel rests on its edges, not the bottom.
    mid = np.argmin(np.abs(x))
    assert abs(abs(contact[mid]) - length / 2) < 2e-4
    # A gentle profile is followed, up to the contact-angle offset r * slope^2 / 2.
    amp, lam = 1e-3, 2.0
    smooth = amp * np.sin(2 * np.pi * x / lam)
    c2, _ = wheel_envelope(x, smooth, r)
    bound = r * (amp * 2 * np.pi / lam) ** 2 / 2
    assert np.max(np.abs(c2 - smooth)) < 1.05 * bound
    assert np.max(np.abs(c2 - smooth)) > 0.5 * bound


def test_envelope_is_the_exhaustive_minimum_on_a_rough_track_with_sharp_items() -> None:
    # The compiled scan skips blocks and limits its reach by the local span; it must give
    # exactly what trying every surface point within the wheel radius gives (first minimum
    # wins, the point under the wheel unless something is strictly lower).
    r, dx = 0.4826, 1e-3
    x = np.arange(3000) * dx
    rough = generate(Irregularity("fra", track_class=2), 3.0, dx, seed=3)[: x.size]
    items = (TrackItem("crack", 0.8), TrackItem("battered_joint", 1.5), TrackItem("squat", 2.3))
    depth = build_profile(items, 0.0, float(x[-1]), dx, r, rough).depth
    centre, contact = wheel_envelope(x, depth, r)
    reach = int(r / dx)
    s = np.arange(-reach, reach + 1) * dx
    lift = r - np.sqrt(np.maximum(r * r - s * s, 0.0))
    for i in range(x.size):
        j = np.arange(max(0, i - reach), min(x.size, i + reach + 1))
        c = depth[j] + lift[j - i + reach]
        k = int(np.argmin(c))
        best, arg = (c[k], j[k]) if c[k] < depth[i] else (depth[i], i)
        assert centre[i] == best, i
        assert contact[i] == x[arg], i


@pytest.mark.parametrize(
    "spec", [Irregularity("fra", track_class=4), Irregularity("ore", grade="high")]
)
def test_irregularity_psd_matches_standard(spec: Irregularity) -> None:
    step = 0.05
    prof = generate(spec, 20000.0, step, seed=3)
    f, pxx = welch(prof, fs=1 / step, nperseg=4096)
    omega = 2 * np.pi * f
    est = pxx / (2 * np.pi)  # one-sided per (cycle/m) -> per (rad/m)
    band = (omega > 2 * np.pi / 20.0) & (omega < 2 * np.pi / 1.0)
    ratio = est[band] / psd(spec, omega[band])
    assert np.exp(np.mean(np.log(ratio))) == pytest.approx(1.0, abs=0.08)
    assert np.all((ratio > 0.4) & (ratio < 2.2))


@pytest.mark.parametrize(
    ("rail", "coef"),
    [
        # Table 1 of J. Traffic Transp. Eng. 2002(3), transport.chd.edu.cn/article/id/200203006:
        # S(f) = A (f^2 + B f + C) / (f^4 + D f^3 + E f^2 + F f + G), mm^2/(1/m), f in 1/m.
        ("left", (0.1270, -2.1531, 1.5503, 4.9835, 1.3891, -0.0327, 0.0018)),
        ("right", (0.3326, -1.3757, 0.5497, 2.4907, 0.4057, 0.0858, -0.0014)),
    ],
)
def test_chinese_trunk_line_profile_matches_the_published_fit_in_its_own_units(
    rail: str, coef: tuple[float, ...]
) -> None:
    a, b, c, d, e, f_, g = coef
    step = 0.05
    spec = Irregularity("chinese", grade=rail)
    prof_mm = generate(spec, 20000.0, step, seed=5) * 1e3
    f, pxx = welch(prof_mm, fs=1 / step, nperseg=4096)  # mm^2 per (cycle/m)
    band = (f > 1 / 40.0) & (f < 1 / 1.0)
    fb = f[band]
    ref = a * (fb**2 + b * fb + c) / (fb**4 + d * fb**3 + e * fb**2 + f_ * fb + g)
    ratio = pxx[band] / ref
    assert np.exp(np.mean(np.log(ratio))) == pytest.approx(1.0, abs=0.08)
    assert np.all((ratio > 0.4) & (ratio < 2.2))
    # RMS over the generated band (0.5-50 m) against the integral of the published fit (mm).
    var, _ = quad(
        lambda x: a * (x * x + b * x + c) / (x**4 + d * x**3 + e * x * x + f_ * x + g),
        1 / spec.max_wavelength,
        1 / spec.min_wavelength,
        limit=200,
    )
    assert float(np.std(prof_mm)) == pytest.approx(np.sqrt(var), rel=0.1)


def test_chinese_spectrum_needs_a_rail_and_a_bounded_band() -> None:
    base = Scenario(track_length=8.0, start_position=3.0, duration=0.05)
    with pytest.raises(ValueError, match=r"irregularity\.grade"):
        replace(base, irregularity=Irregularity("chinese")).validate()
    with pytest.raises(ValueError, match=r"irregularity\.max_wavelength"):
        replace(
            base, irregularity=Irregularity("chinese", grade="right", max_wavelength=80.0)
        ).validate()


def test_high_speed_ballastless_profile_matches_the_piecewise_power_law() -> None:
    # TB/T 3352-2014 vertical profile, written out in the standard's units: S = A / f^n in
    # mm^2/(1/m), f in 1/m, switching at 0.0187, 0.0474, 0.1533 1/m.
    segments = [(0.005, 1.0544e-5, 3.3891), (0.0187, 3.5588e-3, 1.9271),
                (0.0474, 1.9784e-2, 1.3643), (0.1533, 3.9488e-4, 3.4516)]  # fmt: skip
    edges = [lo for lo, _, _ in segments] + [0.5]

    def published(f: np.ndarray) -> np.ndarray:
        k = np.searchsorted(edges, f, side="right") - 1
        return np.array([segments[i][1] / x ** segments[i][2] for i, x in zip(k, f, strict=True)])

    step = 0.25
    spec = Irregularity("tbt3352", min_wavelength=2.0, max_wavelength=200.0)
    prof_mm = generate(spec, 200_000.0, step, seed=3) * 1e3
    f, pxx = welch(prof_mm, fs=1 / step, nperseg=8192)  # mm^2 per (cycle/m)
    band = (f > 1 / 150.0) & (f < 1 / 2.5)
    ratio = pxx[band] / published(f[band])
    assert np.exp(np.mean(np.log(ratio))) == pytest.approx(1.0, abs=0.08)
    assert np.all((ratio > 0.4) & (ratio < 2.2))
    # RMS against the closed-form integral of the power law over 2-200 m (1.22 mm).
    var = sum(
        a * (hi ** (1 - n) - lo ** (1 - n)) / (1 - n)
        for (lo, a, n), hi in zip(segments, edges[1:], strict=True)
    )
    assert float(np.std(prof_mm)) == pytest.approx(np.sqrt(var), rel=0.1)
    # The standard defines 2-200 m only: a scenario asking for shorter waves is refused.
    base = Scenario(track_length=8.0, start_position=3.0, duration=0.05)
    with pytest.raises(ValueError, match=r"2\.\.200 m for psd 'tbt3352'"):
        replace(base, irregularity=Irregularity("tbt3352")).validate()
    replace(base, irregularity=spec).validate()


def test_irregularity_is_reproducible_from_seed() -> None:
    spec = Irregularity("fra", track_class=3)
    a = generate(spec, 100.0, 0.01, seed=11)
    np.testing.assert_array_equal(a, generate(spec, 100.0, 0.01, seed=11))
    assert not np.allclose(a, generate(spec, 100.0, 0.01, seed=12))
    s = Scenario(track_length=8.0, start_position=3.0, duration=0.05, irregularity=spec, seed=5)
    r1, r2 = simulate(s), simulate(s)
    np.testing.assert_array_equal(r1.acceleration["wheel"], r2.acceleration["wheel"])


def test_labels_name_what_is_under_the_wheel() -> None:
    items = (TrackItem("bolted_joint", 2.0), TrackItem("crack", 2.1, length=0.02))
    x = np.array([1.0, 2.05, 2.11, 3.1])
    lab = [LABELS[i] for i in labels_at(items, x)]
    assert lab == ["none", "bolted_joint", "crack", "none"]


@pytest.fixture(scope="module")
def broken() -> SimResult:
    # The paper's case: 102 mm gap, 15.65 m/s, the wheel 6.48 m (0.414 s) from the free end.
    return simulate(
        Scenario(
            speed=15.65,
            preset="paper",
            track_length=20.0,
            start_position=6.4,
            duration=0.5,
            items=(TrackItem("break", position=6.4 + 6.48, gap=0.102),),
        )
    )


def test_broken_rail_transfers_the_wheel_at_the_geometry_of_eq16(broken: SimResult) -> None:
    r = broken
    r_w, gap = 0.4826, 0.102
    x_end = 6.4 + 6.48
    # Before the gap: one contact on the left rail, whose end dips under the approaching wheel.
    before = r.x < x_end - 0.3
    assert np.all(r.contact_count[before] == 1)
    # First right-rail contact: where the circle through the wheel's lowest point reaches the
    # corner B (eq. 16), with h_b the wheel's drop below B at that moment.
    k = int(np.argmax(r.contact_count == 2)) if np.any(r.contact_count == 2) else None
    assert k is not None
    h_b = r.rail_deflection[k] * -1 + 0  # the left rail end's deflection, m down
    x_e = -gap + np.sqrt(2 * r_w * h_b - h_b**2)
    assert x_end - r.x[k] == pytest.approx(x_e, abs=0.02 + 15.65 / 1000)
    # After the transfer the wheel rides the right rail, with an impact and a dip.
    after = r.x > x_end + gap + 0.05
    assert np.all(r.contact_count[after] >= 1)
    w = r.info["wheel_load"]
    assert r.contact_force.max() > 1.2 * w
    assert r.t[np.argmax(np.abs(r.acceleration["wheel"]))] == pytest.approx(0.414, abs=0.01)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"speed": -3.0}, "speed"),
        ({"preset": "tgv"}, "preset"),
        ({"output_rate": 0.0}, "output_rate"),
        ({"items": [{"kind": "break", "position": 3.0, "gap": 0.3}]}, "items[0].gap"),
        ({"items": [{"kind": "pothole", "position": 3.0}]}, "items[0].kind"),
        ({"items": [{"kind": "crack", "position": 3.0, "depth": 2.0}]}, "items[0].depth"),
        ({"irregularity": {"psd": "fra", "track_class": 9}}, "irregularity.track_class"),
        ({"colour": "red"}, "colour"),
        ({"duration": 100.0}, "duration"),
    ],
)
def test_nonsense_scenarios_are_refused_by_name(change: dict[str, object], field: str) -> None:
    data: dict[str, object] = {"speed": 20.0, "track_length": 10.0, **change}
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        Scenario.from_dict(data)


def test_override_of_unknown_parameter_is_refused() -> None:
    s = Scenario(track_length=5.0, duration=0.01, overrides={"vehicle.mass": 3.0})
    with pytest.raises(ValueError, match=r"vehicle\.mass"):
        simulate(s)


def test_cli_simulate_writes_npz_and_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scen = tmp_path / "s.toml"
    scen.write_text(
        'speed = 20.0\npreset = "freight_empty"\ntrack_length = 8.0\nstart_position = 3.0\n'
        'duration = 0.15\nseed = 1\n\n[[items]]\nkind = "squat"\nposition = 4.5\n'
        "depth = 0.8e-3\nlength = 0.05\n"
    )
    out, png = tmp_path / "run.npz", tmp_path / "run.png"
    assert main(["simulate", str(scen), "-o", str(out), "--plot", str(png)]) == 0
    r = SimResult.load(out)
    assert r.t.size == 151 and r.fs == 1000.0
    assert "squat" in {r.label_names[i] for i in r.labels}
    assert r.items[0]["kind"] == "squat"
    assert png.stat().st_size > 10000
    bad = tmp_path / "bad.toml"
    bad.write_text("speed = 'fast'\n")
    assert main(["simulate", str(bad), "-o", str(out)]) == 1
    assert "speed" in capsys.readouterr().err


def test_squat_excites_the_wheel_more_than_smooth_track() -> None:
    base = dict(speed=25.0, track_length=8.0, start_position=3.0, duration=0.12)
    smooth = simulate(Scenario(**base))  # type: ignore[arg-type]
    squat = simulate(Scenario(**base, items=(TrackItem("squat", 4.5, depth=1e-3, length=0.05),)))  # type: ignore[arg-type]
    assert (
        np.abs(squat.acceleration["wheel"]).max() > 5 * np.abs(smooth.acceleration["wheel"]).max()
    )
    assert squat.contact_force.max() > 1.1 * squat.info["wheel_load"]


def test_profile_carries_break_structure_not_depth() -> None:
    p = build_profile((TrackItem("break", 1.0, gap=0.05),), 0.0, 2.0, 1e-3, 0.48)
    assert np.all(p.depth == 0.0)


def test_a_seed_is_one_track_whatever_the_pass() -> None:
    from railfbg.sim import build_model

    irr = Irregularity("fra", track_class=4)
    a = build_model(Scenario(speed=10.0, track_length=30.0, start_position=2.0, duration=1.0,
                             irregularity=irr, seed=9))  # fmt: skip
    b = build_model(Scenario(speed=25.0, track_length=30.0, start_position=8.0, duration=0.6,
                             irregularity=irr, seed=9))  # fmt: skip
    x = np.linspace(9.0, 17.0, 500)  # inside both passes' profiles
    np.testing.assert_allclose(np.interp(x, a.profile.x, a.profile.depth),
                               np.interp(x, b.profile.x, b.profile.depth), atol=1e-9)  # fmt: skip


def test_unconverged_steps_are_reported_not_hidden() -> None:
    from railfbg.sim import Numerics

    # One Newton correction per step is enough on smooth track (the residual-based test
    # accepts it); the impact on a crack's edge is not.
    s = Scenario(track_length=6.0, start_position=2.0, duration=0.01,
                 items=(TrackItem("crack", position=2.05, depth=1e-3, length=0.02),),
                 numerics=Numerics(max_iterations=1))  # fmt: skip
    with pytest.warns(RuntimeWarning, match="did not converge"):
        r = simulate(s)
    assert r.info["newton_failures"] > 0
    with pytest.raises(ValueError, match=r"numerics\.max_iterations"):
        Scenario.from_dict({"numerics": {"max_iterations": 0}})


def test_cli_parser_does_not_import_the_simulator() -> None:
    # `railfbg --help` must not pay for numba and scipy.signal (about a second).
    import subprocess
    import sys

    code = (
        "import sys, railfbg.cli as c; c.build_parser(); "
        "print(sorted(m for m in sys.modules if m.startswith(('railfbg.sim.', 'numba', "
        "'scipy.signal'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"  # --help imports no command module at all
