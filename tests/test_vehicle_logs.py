"""railfbg.vehicle from real log files written by python-can (.asc, .blf, candump .log): odometry
against the closed form of the run, the distance signal, stale stretches, damaged frames, the
fixture log and ``railfbg can-info``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from railfbg.cli import main
from railfbg.vehicle import VehicleConfig, VehicleError, read_log
from railfbg.vehicle.sample import (
    FIXTURE_DAMAGED_EVERY,
    FIXTURE_PROFILE,
    FIXTURE_SILENCE,
    Profile,
    sample_run,
    write_log,
)

ROOT = Path(__file__).resolve().parents[1]
FIXTURE_LOG = ROOT / "fixtures" / "vehicle-run.log"
PROFILE = Profile(cruise_mps=12.0, accel_mps2=0.6, brake_mps2=1.0, cruise_s=5.0, standstill_s=1.0)
T0 = 5000.0
SILENCE = (12.0, 13.0)  # during the 0.6 m/s^2 ramp (1 .. 21 s)


@pytest.fixture(scope="module")
def frames() -> list:
    return sample_run(PROFILE, t0=T0, silence=SILENCE, damaged_every=37)


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_speed_odometry_from_logs_matches_the_closed_form(
    suffix: str, frames: list, tmp_path: Path
) -> None:
    path = tmp_path / f"run{suffix}"
    write_log(str(path), frames)
    track = read_log(path, VehicleConfig(distance_message=None))
    rel = track.t - track.t[0]  # .asc and .blf store times relative to the start
    ok = np.array([s == "fresh" for s in track.status])
    assert ok.all()
    # Trapezoid integration of a piecewise-linear speed with corners on sample times is exact;
    # what is left is the 1/256 km/h quantisation (< 0.0006 m/s) integrated over the run.
    want = np.array([PROFILE.position(t) for t in rel])
    np.testing.assert_allclose(track.position_m, want, atol=0.03)
    ramp = (rel > 1.0) & (rel < 21.0)  # constant acceleration: x = a (t - 1)^2 / 2
    np.testing.assert_allclose(track.position_m[ramp], 0.3 * (rel[ramp] - 1.0) ** 2, atol=0.03)
    np.testing.assert_allclose(
        track.speed_mps, [round(PROFILE.speed(t) * 921.6) / 921.6 for t in rel], atol=1e-12
    )
    assert track.final.position_m == pytest.approx(PROFILE.position(PROFILE.duration_s), abs=0.03)
    # the silent second is one stale stretch, bridged
    assert len(track.stale) == 1
    a, b = track.stale[0]
    assert (a - track.t[0], b - track.t[0]) == (pytest.approx(11.9), pytest.approx(13.0))
    damaged = sum(1 for m in frames if m.arbitration_id == 0x18FEF100 and m.dlc == 4)
    c = track.final.counters
    assert damaged > 0 and c.undecodable == {"CCVS1: short frame": damaged}
    assert c.gaps_bridged == 1 and c.stale_stretches == 1
    assert track.messages["CCVS1"] == sum(1 for m in frames if m.arbitration_id == 0x18FEF100)
    # with no distance message configured, VDHR is just another identifier
    others = (0x0CF00400, 0x18FEC1EE)
    assert c.ignored == sum(1 for m in frames if m.arbitration_id in others)


def test_odometry_follows_the_distance_signal(frames: list, tmp_path: Path) -> None:
    path = tmp_path / "run.blf"
    write_log(str(path), frames)
    track = read_log(path)
    assert track.final.position_source == "distance"
    assert track.distance_m is not None
    d0, d1 = track.distance_m
    assert d1 - d0 == pytest.approx(PROFILE.position(PROFILE.duration_s), abs=5.0)
    assert track.final.position_m == pytest.approx(d1 - d0, abs=5.0)
    assert track.final.moving is False and track.final.reverse is False  # stopped, forward


def test_the_fixture_log(tmp_path: Path) -> None:
    track = read_log(FIXTURE_LOG)
    end = FIXTURE_PROFILE.position(FIXTURE_PROFILE.duration_s)
    assert end == 412.5
    assert track.final.position_m == pytest.approx(end, abs=5.0)
    assert len(track.stale) == 1
    gap = track.stale[0][1] - track.stale[0][0]
    assert gap == pytest.approx(FIXTURE_SILENCE[1] - FIXTURE_SILENCE[0] + 0.1)
    n_speed = track.messages["CCVS1"]
    assert track.final.counters.undecodable == {
        "CCVS1: short frame": n_speed // FIXTURE_DAMAGED_EVERY
    }
    assert float(np.nanmax(track.speed_mps)) == pytest.approx(15.0, abs=1e-3)


def test_unreadable_logs_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(VehicleError, match=r"missing\.asc: no such CAN log file"):
        read_log(tmp_path / "missing.asc")
    odd = tmp_path / "run.xyz"
    odd.write_text("hello")
    with pytest.raises(VehicleError, match=r"run\.xyz: cannot read as a CAN log"):
        read_log(odd)


def test_can_info_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["can-info", str(FIXTURE_LOG), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["position_source"] == "distance"
    assert info["speed_mps"]["max"] == pytest.approx(15.0, abs=1e-3)
    assert len(info["stale"]) == 1 and info["counters"]["undecodable"]
    assert info["messages"]["TCO1"] > info["messages"]["CCVS1"] > info["messages"]["VDHR"]
    png = tmp_path / "run.png"
    assert main(["can-info", str(FIXTURE_LOG), "--distance", "none", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "odometry     412.5 m (from speed)" in out and "1 stretches" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["can-info", str(tmp_path / "nope.log")]) == 1
    assert "nope.log: no such CAN log file" in capsys.readouterr().err
    assert main(["can-info", str(FIXTURE_LOG), "--speed", "CCVS1.Nope"]) == 1
    assert "no signal 'Nope'" in capsys.readouterr().err
    assert main(["can-info", str(FIXTURE_LOG), "--dbc", str(tmp_path / "x.dbc")]) == 1
    assert "x.dbc: no such DBC file" in capsys.readouterr().err
