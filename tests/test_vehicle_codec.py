"""railfbg.vehicle codec and config: the DBC layout against cantools and independent bit
arithmetic, J1939 codes and identifiers, malformed frames, clear errors for bad DBCs/configs."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railfbg.vehicle import (
    DEFAULT_DBC,
    Odometer,
    Reading,
    SignalField,
    Undecodable,
    VehicleCodec,
    VehicleConfig,
    VehicleError,
    encode_distance,
    encode_motion,
    encode_speed,
)

ROOT = Path(__file__).resolve().parents[1]
FIXTURE_DBC = ROOT / "fixtures" / "vehicle.dbc"

# A non-J1939 DBC with Motorola and signed signals, to check the layout reader beyond Intel.
MIXED_DBC = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 291 Mixed: 8 A
 SG_ SpeedBE : 7|16@0+ (0.01,0) [0|655.35] "m/s" A
 SG_ Signed12 : 19|12@0- (1,0) [-2048|2047] "" A
 SG_ OddLE : 37|13@1- (0.5,-3) [0|0] "m" A
 SG_ Tail : 50|14@1+ (1,0) [0|16383] "" A
"""


def _mixed(tmp_path: Path) -> Path:
    p = tmp_path / "mixed.dbc"
    p.write_text(MIXED_DBC)
    return p


def test_fixture_is_the_packaged_dbc() -> None:
    assert FIXTURE_DBC.read_bytes() == DEFAULT_DBC.read_bytes()
    db = cantools.database.load_file(str(FIXTURE_DBC))
    ccvs1 = db.get_message_by_name("CCVS1")
    assert ccvs1.frame_id == 0x18FEF100 and ccvs1.is_extended_frame
    assert ccvs1.protocol == "j1939"
    sig = ccvs1.get_signal_by_name("WheelBasedVehicleSpeed")
    assert (sig.start, sig.length, sig.scale, sig.unit) == (8, 16, 1 / 256, "km/h")
    vdhr = db.get_message_by_name("VDHR")
    assert (vdhr.frame_id >> 8) & 0xFFFF == 65217  # PGN 0xFEC1
    assert vdhr.get_signal_by_name("HiResTotalVehicleDistance").scale == 5


@pytest.mark.parametrize("kmh", [0.0, 0.003, 1.0, 36.0, 99.99, 120.0, 179.9])
def test_speed_round_trip_exact_to_the_dbc_resolution(kmh: float) -> None:
    msg = encode_speed(kmh / 3.6, 12.5)
    raw = round(kmh * 256)  # independent: 1/256 km/h per bit
    assert msg.arbitration_id == 0x18FEF100 and msg.is_extended_id and msg.dlc == 8
    assert int.from_bytes(msg.data[1:3], "little") == raw  # bytes 2-3 of the J1939 PG
    assert msg.data[0] == 0xFF and bytes(msg.data[3:]) == b"\xff" * 5  # others not available
    r = VehicleCodec().decode(msg)
    assert isinstance(r, Reading) and r.kind == "speed" and r.t == 12.5
    assert r.raw == raw and r.problem is None
    assert r.value == raw / 256 / 3.6


@pytest.mark.parametrize(
    ("raw", "problem"),
    [
        (0xFAFF, None),
        (0xFB00, "reserved"),
        (0xFDFF, "reserved"),
        (0xFE00, "error"),
        (0xFE7F, "error"),
        (0xFF00, "not available"),
        (0xFFFF, "not available"),
    ],
)
def test_j1939_codes(raw: int, problem: str | None) -> None:
    r = VehicleCodec().decode(encode_speed(None, raw=raw))
    assert isinstance(r, Reading) and r.problem == problem
    assert (r.value is None) == (problem is not None)
    if problem is None:
        assert r.value == pytest.approx(250.996 / 3.6, abs=1e-4)


def test_distance_and_motion_round_trip() -> None:
    codec = VehicleCodec()
    m = encode_distance(123_457.9, 3.0)
    assert int.from_bytes(m.data[:4], "little") == 123_457 // 5  # an odometer counts down
    r = codec.decode(m)
    assert isinstance(r, Reading) and r.kind == "distance" and r.value == 123_455.0
    assert isinstance(codec.decode(encode_distance(None)), Reading)
    assert codec.decode(encode_distance(None)).problem == "not available"  # type: ignore[union-attr]
    for moving, reverse in [(True, False), (False, False), (True, True), (None, None)]:
        r = codec.decode(encode_motion(moving, reverse))
        assert isinstance(r, Reading) and r.kind == "motion"
        assert (r.moving, r.reverse) == (moving, reverse)
    with pytest.raises(VehicleError, match="speed must be"):
        encode_speed(-1.0)


def _every_signal(db: cantools.database.Database) -> list[tuple[object, SignalField]]:
    out = []
    for m in db.messages:
        for s in m.signals:
            out.append((m, SignalField(m, s.name, "test")))
    return out


@settings(max_examples=150, deadline=None)
@given(data=st.binary(min_size=8, max_size=8))
def test_layout_matches_cantools_on_random_payloads(data: bytes) -> None:
    for db in DATABASES:
        for m, f in _every_signal(db):
            ref = m.decode(data, decode_choices=False, scaling=False)  # type: ignore[attr-defined]
            assert f.raw(data) == ref[f.name], (f.name, data.hex())
            scaled = m.decode(data, decode_choices=False)  # type: ignore[attr-defined]
            assert f.si(f.raw(data)) == pytest.approx(scaled[f.name])


DATABASES = (
    cantools.database.load_file(str(DEFAULT_DBC)),
    cantools.database.load_string(MIXED_DBC, "dbc"),
)


def test_non_j1939_dbc_motorola_speed_in_mps(tmp_path: Path) -> None:
    cfg = VehicleConfig(
        dbc=str(_mixed(tmp_path)),
        speed_message="Mixed",
        speed_signal="SpeedBE",
        distance_message="Mixed",
        distance_signal="OddLE",
        motion_message=None,
    )
    codec = VehicleCodec(cfg)
    data = bytes([0x12, 0x34, 0, 0, 0, 0, 0, 0])
    out = codec.decode(can.Message(arbitration_id=291, is_extended_id=False, data=data))
    assert isinstance(out, tuple) and [r.kind for r in out] == ["speed", "distance"]
    assert out[0].value == pytest.approx(0x1234 * 0.01)  # big endian, m/s unit
    assert out[0].problem is None  # not J1939: 0xFFxx is a value here
    # the same id as an extended frame is another identifier
    assert codec.decode(can.Message(arbitration_id=291, is_extended_id=True, data=data)) is None


def test_identifier_matching_by_pgn_and_source_address() -> None:
    codec = VehicleCodec()
    m = encode_speed(10.0)
    for aid in (0x18FEF117, 0x0CFEF1FE, 0x1CFEF100):  # other source address / priority
        other = can.Message(arbitration_id=aid, is_extended_id=True, data=m.data)
        assert isinstance(codec.decode(other), Reading)
    assert codec.decode(can.Message(arbitration_id=0x18FEF200, data=m.data)) is None  # PGN+1
    assert (
        codec.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=m.data)) is None
    )
    # the decoder reports the sender; the odometer takes the configured one only
    got = codec.decode(can.Message(arbitration_id=0x18FEF117, data=m.data))
    assert isinstance(got, Reading) and got.source == 0x17
    only = Odometer(VehicleConfig(source_address=0x17))
    only.feed(m)
    assert only.counters().speed_frames == 0
    only.feed(can.Message(arbitration_id=0x18FEF117, data=m.data))
    c = only.counters()
    assert c.speed_frames == 1 and c.chosen_senders["speed"] == "0x17"
    assert c.senders["speed"] == {
        "0x00": {"frames": 1, "valid": 1, "used": 0},
        "0x17": {"frames": 1, "valid": 1, "used": 1},
    }
    assert only.codec.encode_speed(1.0).arbitration_id == 0x18FEF117


def test_malformed_frames_are_undecodable_with_reason() -> None:
    codec = VehicleCodec()
    short = can.Message(arbitration_id=0x18FEF100, data=b"\xff\x00\x10", dlc=3)
    u = codec.decode(short, 4.0)
    assert isinstance(u, Undecodable) and u.reason == "short frame" and u.t == 4.0
    assert "CCVS1" in u.detail and "3 data bytes" in u.detail and "8" in u.detail
    remote = can.Message(arbitration_id=0x18FEF100, is_remote_frame=True, dlc=8)
    assert codec.decode(remote).reason == "remote frame"  # type: ignore[union-attr]
    err = can.Message(arbitration_id=0x18FEF100, is_error_frame=True, data=bytes(8))
    assert codec.decode(err).reason == "error frame"  # type: ignore[union-attr]


def test_bad_dbc_path_and_names_are_clear_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.dbc"
    with pytest.raises(VehicleError, match=r"nope\.dbc: no such DBC file"):
        VehicleCodec(VehicleConfig(dbc=str(missing)))
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text("BO_ this is not a DBC\n SG_ ???\n")
    with pytest.raises(VehicleError, match=r"garbage\.dbc: not a valid DBC"):
        VehicleCodec(VehicleConfig(dbc=str(garbage)))
    with pytest.raises(VehicleError, match=r"vehicle\.dbc: no message 'CCVS9'.*speed_message"):
        VehicleCodec(VehicleConfig(speed_message="CCVS9"))
    with pytest.raises(VehicleError, match=r"no signal 'Speed'.*speed_signal.*WheelBased"):
        VehicleCodec(VehicleConfig(speed_message="CCVS1", speed_signal="Speed"))
    with pytest.raises(VehicleError, match=r"no message has a signal 'Speed'.*speed_signal"):
        VehicleCodec(VehicleConfig(speed_signal="Speed"))
    with pytest.raises(VehicleError, match=r"no message 'VDHX'.*distance_message"):
        VehicleCodec(VehicleConfig(distance_message="VDHX"))
    with pytest.raises(VehicleError, match=r"CCVS1.CruiseCtrlSetSwitch.*unit ''"):
        VehicleCodec(VehicleConfig(speed_message="CCVS1", speed_signal="CruiseCtrlSetSwitch"))


def test_config_from_dict_names_the_field() -> None:
    cfg = VehicleConfig.from_dict(
        {"interface": "virtual", "channel": "x", "stale_s": 1, "distance_message": "none"}
    )
    assert cfg.stale_s == 1.0 and cfg.distance_message is None
    assert VehicleConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(VehicleError, match=r"vehicle_can: unknown field\(s\) \['stale'\]"):
        VehicleConfig.from_dict({"stale": 1.0})
    with pytest.raises(VehicleError, match=r"vehicle_can\.stale_s must be a number"):
        VehicleConfig.from_dict({"stale_s": "fast"})
    with pytest.raises(VehicleError, match=r"edge\.vehicle_can\.max_accel_mps2"):
        VehicleConfig.from_dict({"max_accel_mps2": -3}, where="edge.vehicle_can")
    with pytest.raises(VehicleError, match=r"vehicle_can\.bitrate"):
        VehicleConfig(bitrate=True)  # type: ignore[arg-type]
    with pytest.raises(VehicleError, match=r"vehicle_can\.source_address"):
        VehicleConfig(source_address=254)
    with pytest.raises(VehicleError, match=r"vehicle_can\.speed_message"):
        VehicleConfig.from_dict({"speed_message": ""})
    with pytest.raises(VehicleError, match="must be a table"):
        VehicleConfig.from_dict([1, 2])
