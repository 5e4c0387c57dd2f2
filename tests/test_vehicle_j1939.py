"""railfbg.vehicle with real vendors' J1939 DBCs (fixtures/j1939, see its README): parameters
found by SPN/PGN whatever the names, unit slips corrected, the DBCs cantools refuses loaded
anyway, and one sender per parameter when two send it."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import can
import pytest

from railfbg.vehicle import (
    DEFAULT_DBC,
    FRESH,
    IMPLAUSIBLE,
    Odometer,
    VehicleCodec,
    VehicleConfig,
    VehicleError,
    read_log,
)

ROOT = Path(__file__).resolve().parents[1]
J1939 = ROOT / "fixtures" / "j1939"
VECTOR = J1939 / "vector-j1939-excerpt.dbc"
CSS = J1939 / "css-electronics-j1939-demo.dbc"
CANDUMP = J1939 / "pretty_j1939-candump.log"


def test_the_vector_dbc_loads_with_warnings_naming_what_was_skipped_and_corrected(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import cantools

    # cantools itself refuses the file (the reason railfbg works around)
    with pytest.raises(Exception, match="unused VAL_ entries"):
        cantools.database.load_file(str(VECTOR), strict=True)
    with caplog.at_level(logging.WARNING, logger="railfbg.vehicle"):
        codec = VehicleCodec(VehicleConfig(dbc=str(VECTOR)))
    skipped, slip = codec.warnings
    assert "skipped 4 unused VAL_ entries of VECTOR__INDEPENDENT_SIG_MSG" in skipped
    for name in ("TirePressThresholdDetection", "CTIWheelSensorStatus"):
        assert name in skipped
    assert "HghRslutionTotalVehicleDistance (SPN 917)" in slip and "'km' with factor 5" in slip
    assert "read as 5 m per bit" in slip
    assert slip in caplog.text
    # found by SPN attribute, names as the vendor spells them
    assert codec.found["speed"] == "CCVS.WheelBasedVehicleSpeed (SPN 84 attribute)"
    assert codec.found["distance"] == ("VDHR.HghRslutionTotalVehicleDistance (SPN 917 attribute)")
    assert codec.field("distance").resolution == 5.0
    assert codec.field("speed").resolution == pytest.approx(1 / 256 / 3.6, rel=1e-12)
    assert not codec.has("motion")


def test_a_minute_on_the_vector_dbc_has_no_distance_jumps() -> None:
    """The issue's symptom: 59 of 60 distance frames rejected as a jump when 5 "km" per bit
    was believed. 20 m/s for 60 s, VDHR once a second: the distance signal anchors and
    disciplines the position, and it ends at 1200 m."""
    codec = VehicleCodec(VehicleConfig(dbc=str(VECTOR)))
    odo = Odometer(codec=codec)
    t0 = 1.7e9
    for i in range(601):
        t = t0 + i / 10
        odo.feed(codec.encode_speed(20.0, t))
        if i % 10 == 0:
            odo.feed(codec.encode_distance(1_000_000.0 + 20.0 * i / 10, t))
    st = odo.state()
    c = st.counters
    assert c.distance_frames == 61 and c.implausible == {}
    assert st.position_source == "distance"
    assert st.distance_m == 1_001_200.0
    assert st.position_m == pytest.approx(1200.0, abs=0.01)
    # the frame holds raw = metres / 5, as J1939-71 lays SPN 917 out
    raw = codec.encode_distance(1_000_000.0).data[:4]
    assert int.from_bytes(raw, "little") == 200_000


def test_the_real_candump_gives_total_distance_spn_245() -> None:
    """pretty_j1939's truck log: VD from SA 0x00, bytes 5-8 0x00685CB0 = 6 839 472 x 0.125 km."""
    track = read_log(CANDUMP, VehicleConfig(dbc=str(VECTOR), distance_spns=[245]))
    assert track.final.distance_m == 6_839_472 * 125.0 == 854_934_000.0
    c = track.final.counters
    assert c.frames == 3 and c.ignored == 2 and c.distance_frames == 1
    assert c.senders == {"distance": {"0x00": {"frames": 1, "valid": 1, "used": 1}}}
    assert track.messages["VD"] == 1
    # absolute Unix time from the candump format
    assert track.final.t == pytest.approx(1543509533.000915, abs=1e-6)


def test_the_css_demo_dbc_works_with_defaults() -> None:
    """Speed only (CCVS1 in that file), no distance or motion message: both are left out."""
    codec = VehicleCodec(VehicleConfig(dbc=str(CSS)))
    assert codec.found["speed"] == "CCVS1.WheelBasedVehicleSpeed (SPN 84 attribute)"
    assert codec.found["distance"].startswith("none (no SPN 917")
    assert not codec.has("distance") and not codec.has("motion") and codec.warnings == []
    odo = Odometer(codec=codec)
    for i in range(11):
        odo.feed(codec.encode_speed(10.0, 100.0 + i / 10))
    st = odo.state()
    assert st.status == FRESH and st.speed_mps == pytest.approx(10.0, abs=0.001)
    assert st.position_m == pytest.approx(10.0 * 1.0, abs=0.002)


def test_a_dbc_without_spn_attributes_is_read_by_pgn_and_standard_position(
    tmp_path: Path,
) -> None:
    """The packaged DBC with its SPN attributes removed and its messages and signals renamed:
    the defaults still find speed, distance and motion by PGN and J1939-71 position."""
    text = DEFAULT_DBC.read_text()
    text = "\n".join(ln for ln in text.splitlines() if '"SPN"' not in ln)
    for old, new in (
        ("CCVS1", "Vendor_FEF1"),
        ("WheelBasedVehicleSpeed", "Spd"),
        ("VDHR", "Vendor_FEC1"),
        ("HiResTotalVehicleDistance", "Odo"),
        ("TCO1", "Vendor_FE6C"),
    ):
        text = re.sub(rf"\b{old}\b", new, text)
    path = tmp_path / "renamed.dbc"
    path.write_text(text)
    codec = VehicleCodec(VehicleConfig(dbc=str(path)))
    assert codec.found["speed"] == "Vendor_FEF1.Spd (PGN 65265 standard position of SPN 84)"
    assert codec.found["distance"] == "Vendor_FEC1.Odo (PGN 65217 standard position of SPN 917)"
    assert codec.found["motion"] == "Vendor_FE6C.VehicleMotion/DirectionIndicator"
    # frames of the packaged DBC decode the same through the renamed one
    default = VehicleCodec()
    got = codec.decode(default.encode_speed(12.5, 1.0))
    assert got is not None and not isinstance(got, tuple)
    assert getattr(got, "value", None) == default.decode(default.encode_speed(12.5)).value  # type: ignore[union-attr]


def test_names_still_win_and_a_missing_speed_parameter_is_named(tmp_path: Path) -> None:
    codec = VehicleCodec(VehicleConfig(speed_message="TCO1", speed_signal="TachographVehicleSpeed"))
    assert codec.found["speed"] == "TCO1.TachographVehicleSpeed (by name)"
    only_eec1 = tmp_path / "eec1.dbc"
    only_eec1.write_text(
        CSS.read_text()
        .replace(
            ' SG_ WheelBasedVehicleSpeed : 8|16@1+ (0.00390625,0) [0|250.996] "km/h"',
            ' SG_ WheelBasedVehicleSpeed : 8|8@1+ (1,0) [0|250] "km/h"',
        )
        .replace('BA_ "SPN" SG_ 2566844926 WheelBasedVehicleSpeed 84;', "")
    )
    with pytest.raises(VehicleError, match=r"no signal for SPN 84 \(wheel-based vehicle speed\)"):
        VehicleCodec(VehicleConfig(dbc=str(only_eec1)))
    with pytest.raises(VehicleError, match=r"message 'EEC1' .* has no signal with SPN 84"):
        VehicleCodec(VehicleConfig(dbc=str(CSS), speed_message="EEC1"))


# -- two senders --------------------------------------------------------------------------


def _two_senders(codec: VehicleCodec, n: int, t0: float = 50.0) -> list[can.Message]:
    """A real truck's bus: CCVS1 from the engine (SA 0x00, 12 m/s) and from the cab
    controller (SA 0x31, speed 0xFFFF "not available"), interleaved at 10 Hz each."""
    out = []
    for i in range(n):
        t = t0 + i / 10
        out.append(codec.encode_speed(12.0, t, source_address=0x00))
        out.append(codec.encode_speed(None, t + 0.003, source_address=0x31))
    return out


def test_a_second_sender_with_not_available_speed_is_ignored() -> None:
    codec = VehicleCodec()
    odo = Odometer(codec=codec)
    statuses = []
    for msg in _two_senders(codec, 50):
        odo.feed(msg)
        statuses.append(odo.state(msg.timestamp).status)
    assert set(statuses) == {FRESH}
    c = odo.counters()
    assert c.implausible == {} and c.speed_accepted == 50
    assert c.chosen_senders == {"speed": "0x00"}
    assert c.senders["speed"] == {
        "0x00": {"frames": 50, "valid": 50, "used": 50},
        "0x31": {"frames": 50, "valid": 0, "used": 0},
    }
    assert odo.state().position_m == pytest.approx(12.0 * 4.9, abs=0.01)


def test_a_configured_sender_is_used_even_when_it_says_not_available() -> None:
    codec = VehicleCodec(VehicleConfig(speed_source_address=0x31))
    odo = Odometer(codec=codec)
    for msg in _two_senders(codec, 10):
        odo.feed(msg)
    c = odo.counters()
    assert odo.state().status == IMPLAUSIBLE
    assert c.implausible == {"speed: not available": 10} and c.speed_accepted == 0
    assert c.senders["speed"]["0x00"]["used"] == 0


def test_a_silent_sender_is_replaced_and_never_mixed() -> None:
    """SA 0x00 at 10 m/s stops after 2 s; SA 0x17 sends 30 m/s throughout (a tachograph with
    another calibration): 0x17 is taken only after sender_timeout_s without 0x00."""
    codec = VehicleCodec(VehicleConfig(sender_timeout_s=1.0))
    odo = Odometer(codec=codec)
    speeds = []
    for i in range(60):
        t = 10.0 + i / 10
        if i < 20:
            odo.feed(codec.encode_speed(10.0, t, source_address=0x00))
        odo.feed(codec.encode_speed(30.0, t + 0.001, source_address=0x17))
        st = odo.state(t + 0.002)
        speeds.append(st.speed_mps)
    c = odo.counters()
    assert c.sender_switches == 1 and c.chosen_senders == {"speed": "0x17"}
    # 10 m/s until 0x00 has been silent stale_s; none until the timeout; 0x17's 30 m/s after
    # three frames (a 20 m/s step from the last accepted value needs a reseed)
    assert all(v == pytest.approx(10.0, abs=0.01) for v in speeds[:24])
    assert speeds[24:31] == [None] * 7
    assert all(v == pytest.approx(30.0, abs=0.01) for v in speeds[31:])
    assert c.speed_reseeds == 1 and c.senders["speed"]["0x17"]["used"] == 60 - 29
