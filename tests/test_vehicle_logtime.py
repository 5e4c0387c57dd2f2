"""CAN log time that means what it says: absolute (Unix) timestamps from every python-can
format that carries them, logs that count from their start recognised, and a replay whose CAN
log does not overlap the capture refused with both time ranges named; ``--can-offset-s``."""

from __future__ import annotations

from pathlib import Path

import pytest

from railfbg.cli import main
from railfbg.vehicle import VehicleError, read_log
from railfbg.vehicle.sample import Profile, sample_run, write_log

ROOT = Path(__file__).resolve().parents[1]
CAPTURE = ROOT / "fixtures" / "ingest-small.rfbg"  # 2 ms from 1765000000.000 s Unix
CALIBRATION = ROOT / "fixtures" / "ingest-calibration.json"
CAPTURE_T0 = 1_765_000_000.0
PROFILE = Profile(cruise_mps=12.0, accel_mps2=0.6, brake_mps2=1.0, cruise_s=5.0, standstill_s=1.0)
T0 = CAPTURE_T0 - 10.25  # the log starts 10.25 s before the capture


@pytest.fixture(scope="module")
def frames() -> list:
    return sample_run(PROFILE, t0=T0)


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_every_format_gives_unix_time(suffix: str, frames: list, tmp_path: Path) -> None:
    path = tmp_path / f"run{suffix}"
    write_log(str(path), frames)
    track = read_log(path)
    assert track.absolute
    assert track.first_s == pytest.approx(T0, abs=1e-6)
    assert track.t[0] == pytest.approx(frames[0].timestamp, abs=1e-6)
    assert track.last_s == pytest.approx(max(m.timestamp for m in frames), abs=1e-6)
    track.require_overlap(CAPTURE_T0, CAPTURE_T0 + 0.002, "the capture")


def _relative_asc(frames: list, path: Path) -> None:
    """An .asc as loggers without a clock write it: no ``date`` and no trigger-block time."""
    write_log(str(path), frames)
    lines = path.read_text().splitlines()
    keep = [
        "Begin Triggerblock" if ln.startswith("Begin Triggerblock") else ln
        for ln in lines
        if not ln.startswith("date ")
    ]
    path.write_text("\n".join(keep) + "\n")


def test_a_log_that_counts_from_its_start_is_named_and_offset(frames: list, tmp_path: Path) -> None:
    path = tmp_path / "relative.asc"
    _relative_asc(frames, path)
    track = read_log(path)
    assert not track.absolute and track.first_s == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(VehicleError) as err:
        track.require_overlap(CAPTURE_T0, CAPTURE_T0 + 0.002, "the capture x.rfbg")
    msg = str(err.value)
    assert "0.000 .. 39.000 s (from the log's start, not Unix time)" in msg
    assert "the capture x.rfbg covers 2025-12-06T05:46:40.000+00:00" in msg
    assert "--can-offset-s" in msg
    shifted = read_log(path, offset_s=T0)
    assert not shifted.absolute and shifted.offset_s == T0
    assert shifted.first_s == pytest.approx(T0, abs=1e-6)
    shifted.require_overlap(CAPTURE_T0, CAPTURE_T0 + 0.002, "the capture")


def test_replay_refuses_a_can_log_beside_the_capture_and_takes_an_offset(
    frames: list, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "run.log"
    write_log(str(log), frames)
    base = ["replay", str(CAPTURE), "--calibration", str(CALIBRATION), "--can-log", str(log)]
    assert main([*base, "--json"]) == 0
    capsys.readouterr()
    # an hour off: refused, both ranges named, exit 1 (a failure, not a usage error)
    assert main([*base, "--can-offset-s", "3600"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("railfbg replay: ") and len(err.splitlines()) == 1
    assert "1765003589.750 .. 1765003628.750 s Unix" in err
    assert "1765000000.000 .. 1765000000.002 s Unix" in err and "do not overlap" in err
    rel = tmp_path / "relative.asc"
    _relative_asc(frames, rel)
    assert main([*base[:-1], str(rel)]) == 1
    assert "not Unix time" in capsys.readouterr().err
    assert main([*base[:-1], str(rel), "--can-offset-s", str(T0)]) == 0
