"""The command line of the ingest part, run as a user would: real files, real subprocesses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from railfbg.ingest import Calibration, Converter, write_capture
from railfbg.sim.interrogator import InterrogatorModel


def railfbg(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "railfbg.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_version_and_help() -> None:
    r = railfbg("--version")
    assert r.returncode == 0 and r.stdout.startswith("railfbg ")
    r = railfbg("--help")
    assert r.returncode == 0
    for cmd in ("ingest-demo", "capture-info", "calibrate"):
        assert cmd in r.stdout


def test_ingest_demo_end_to_end(tmp_path) -> None:
    r = railfbg("ingest-demo", "--out", str(tmp_path), "--duration", "0.1")
    assert r.returncode == 0, r.stderr
    assert "1 damaged" in r.stdout and "2 missing" in r.stdout
    assert (tmp_path / "ingest-demo.png").stat().st_size > 10_000
    rows = [
        ln.split()
        for ln in r.stdout.splitlines()
        if ln.startswith("  left") or ln.startswith("  right")
    ]
    assert len(rows) == 6
    for row in rows:
        err, pred = float(row[-2]), float(row[-1])
        assert abs(err / pred - 1) < 0.1
    info = railfbg("capture-info", str(tmp_path / "ingest-demo.rfbg"))
    assert info.returncode == 0
    d = json.loads(info.stdout)
    assert d["stats"]["bad_frames"] == 1 and d["layout"]["n_channels"] == 16


def test_nonsense_arguments_are_one_line_errors(tmp_path) -> None:
    r = railfbg("ingest-demo", "--duration", "-3")
    assert r.returncode == 2 and "--duration" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "junk.rfbg").write_bytes(b"junk")
    r = railfbg("capture-info", str(tmp_path / "junk.rfbg"))
    assert r.returncode == 1 and "junk.rfbg" in r.stderr and "Traceback" not in r.stderr


def test_calibrate_grating_from_a_wavelength_sweep(tmp_path) -> None:
    model = InterrogatorModel(seed=7, grating_fwhm_nm=0.25)
    cal = model.calibration()
    start = Calibration.load(_save(cal, tmp_path / "start.json"))
    start.grating("s0-z").poly_nm = [0.0, 0.05]  # a wrong guess to be replaced
    _save(start, tmp_path / "guess.json")
    # A tunable-laser sweep: known shifts, noisy counts of the grating's channel pair.
    shifts = np.linspace(-0.35, 0.35, 141)
    all_shifts = np.zeros((shifts.size, 8))
    all_shifts[:, 2] = shifts
    p = model.powers(all_shifts)
    rng = np.random.default_rng(0)
    lo, hi = cal.grating("s0-z").channels
    c_lo = np.rint(p[:, lo] + model.darks[lo] + 3 * rng.standard_normal(shifts.size))
    c_hi = np.rint(p[:, hi] + model.darks[hi] + 3 * rng.standard_normal(shifts.size))
    np.savetxt(
        tmp_path / "sweep.csv",
        np.column_stack([shifts, c_lo, c_hi]),
        delimiter=",",
        header="shift_nm,counts_lo,counts_hi",
        comments="",
    )
    r = railfbg(
        "calibrate",
        "grating",
        "--calibration",
        str(tmp_path / "guess.json"),
        "--grating",
        "s0-z",
        "--sweep",
        str(tmp_path / "sweep.csv"),
        "--degree",
        "3",
        "--out",
        str(tmp_path / "fitted.json"),
    )
    assert r.returncode == 0, r.stderr
    fitted = Calibration.load(tmp_path / "fitted.json").grating("s0-z")
    # The Gaussian model is exactly linear: slope W^2/(8 ln2 s) within the sweep noise.
    assert abs(fitted.poly_nm[1] / model.slope_nm - 1) < 2e-3
    assert abs(fitted.poly_nm[0]) < 2e-4 and abs(fitted.poly_nm[2]) < 2e-3
    assert fitted.ratio_range[0] < -2 and fitted.ratio_range[1] > 2


def test_calibrate_sensitivity_from_a_shaker_run(tmp_path) -> None:
    model = InterrogatorModel(seed=8, cross_axis=0.06)
    cal = model.calibration()
    guess = model.calibration()
    guess.sets[1].sensitivity = [[0.4, 0, 0], [0, 0.4, 0], [0, 0, 0.4]]
    _save(guess, tmp_path / "guess.json")
    n = 60_000
    t = np.arange(n) / 1e6
    accel = np.zeros((n, 6))
    for k, f in enumerate((170.0, 230.0, 290.0)):  # shaker on all three axes at once
        accel[:, 3 + k] = 30 * np.sin(2 * np.pi * f * t + k)

    def shaker_run(name: str, applied: np.ndarray, seed: int) -> subprocess.CompletedProcess[str]:
        """Record a run of ``applied`` acceleration and fit set 1 from it."""
        write_capture(tmp_path / f"{name}.rfbg", model.counts(applied, rng=seed), cal.layout())
        np.savetxt(tmp_path / f"{name}.csv", applied[:, 3:], delimiter=",")
        return railfbg(
            "calibrate", "sensitivity", "--calibration", str(tmp_path / "guess.json"),
            "--set", "1", "--capture", str(tmp_path / f"{name}.rfbg"),
            "--reference", str(tmp_path / f"{name}.csv"), "--out", str(tmp_path / f"{name}.json"),
        )  # fmt: skip

    r = shaker_run("shaker", accel, seed=1)
    assert r.returncode == 0, r.stderr
    fitted = np.array(Calibration.load(tmp_path / "shaker.json").sets[1].sensitivity)
    np.testing.assert_allclose(fitted, model.sensitivity[1], atol=2e-4)
    # And the fitted calibration converts the run back to the applied acceleration.
    back = Converter(Calibration.load(tmp_path / "shaker.json")).process(model.counts(accel, rng=2))
    assert np.sqrt(np.mean((back[:, 3:] - accel[:, 3:]) ** 2)) < 0.3
    # Only one axis excited: a clear error, not a garbage matrix.
    one = accel.copy()
    one[:, 3:5] = 0
    r = shaker_run("one", one, seed=3)
    assert r.returncode == 1 and "three axes" in r.stderr


def _save(cal: Calibration, path: Path) -> Path:
    cal.save(path)
    return path
