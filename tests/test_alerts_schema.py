"""The alert schema: round trip, tolerance of newer versions, refusal with a reason."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railfbg.alerts import Alert, AlertError, Excerpt, parse_alert
from railfbg.alerts.schema import (
    MAX_DETECTED_NS,
    MAX_EXCERPT,
    MAX_PAYLOAD_BYTES,
    MIN_DETECTED_NS,
    parse_alert_key,
)


def sample(**kw: object) -> Alert:
    args: dict[str, object] = dict(
        fleet="f1",
        vehicle="car-0042",
        side="left",
        kind="break",
        score=0.93,
        odometer_m=12345.6,
        speed_mps=22.2,
        model_version="rbf-2026.12",
        threshold_version="sigmoid-3",
        detected_ns=1_765_000_000_123_456_789,
        lat_deg=48.1,
        lon_deg=11.5,
        excerpt=Excerpt(fs_hz=1000.0, t0_ns=1_765_000_000_000_000_000, samples=(0.1, -2.5, 3.0)),
    )
    args.update(kw)
    return Alert.new(**args)  # type: ignore[arg-type]


def test_round_trip_keeps_every_field() -> None:
    a = sample()
    b = parse_alert(a.to_json())
    assert b == a
    assert b.key == "railfbg/alert/f1/car-0042/left"
    assert b.detected_ns == 1_765_000_000_123_456_789  # integer ns survive JSON exactly


@settings(max_examples=200, deadline=None)
@given(
    score=st.floats(0, 1),
    odo=st.floats(-1e7, 1e7),
    speed=st.floats(0, 120),
    ns=st.integers(MIN_DETECTED_NS, MAX_DETECTED_NS),
    samples=st.lists(st.floats(-1e6, 1e6), max_size=64),
    kind=st.sampled_from(["crack", "break"]),
    side=st.sampled_from(["left", "right"]),
)
def test_round_trip_any_valid_alert(
    score: float, odo: float, speed: float, ns: int, samples: list[float], kind: str, side: str
) -> None:
    a = sample(
        score=score,
        odometer_m=odo,
        speed_mps=speed,
        detected_ns=ns,
        kind=kind,
        side=side,
        excerpt=Excerpt(1000.0, ns, tuple(samples)),
    )
    assert parse_alert(a.to_json()) == a


def test_unknown_fields_from_a_newer_version_are_tolerated_and_kept() -> None:
    d = json.loads(sample().to_json())
    d["version"] = 3
    d["track_id"] = "L-17"
    d["position"]["gnss_fix"] = "rtk"
    a = parse_alert(json.dumps(d).encode())
    assert a.version == 3
    assert a.extra == {"track_id": "L-17"}
    assert json.loads(a.to_json())["track_id"] == "L-17"


@pytest.mark.parametrize(
    ("change", "reason", "field"),
    [
        ({"id": None}, "missing_field", "id"),
        ({"detected_ns": None}, "missing_field", "detected_ns"),
        ({"score": "0.9"}, "bad_field", "score"),
        ({"score": 1.5}, "bad_field", "score"),
        ({"score": False}, "bad_field", "score"),
        ({"kind": "squat"}, "bad_field", "kind"),
        ({"side": "middle"}, "bad_field", "side"),
        ({"vehicle": "a/b"}, "bad_field", "vehicle"),
        ({"vehicle": "*"}, "bad_field", "vehicle"),
        ({"detected_ns": 12.5}, "bad_field", "detected_ns"),
        ({"detected_ns": -1}, "bad_field", "detected_ns"),
        ({"speed_mps": -3}, "bad_field", "speed_mps"),
        ({"position": {"odometer_m": 1.0, "lat_deg": 10.0}}, "bad_field", "lat_deg"),
        ({"position": {"odometer_m": 1.0, "lat_deg": 91.0, "lon_deg": 0.0}}, "bad_field", "WGS84"),
        ({"position": {}}, "missing_field", "position.odometer_m"),
        ({"excerpt": {"fs_hz": 1000.0, "t0_ns": 0, "samples": ["x"]}}, "bad_field", "samples[0]"),
        (
            {"excerpt": {"fs_hz": 1e3, "t0_ns": 0, "samples": [0.0] * (MAX_EXCERPT + 1)}},
            "bad_field",
            "excerpt.samples",
        ),
        ({"schema": "something.else"}, "bad_schema", "schema"),
        ({"version": "1"}, "bad_field", "version"),
        ({"version": 0}, "bad_field", "version"),
    ],
)
def test_missing_or_malformed_fields_are_rejected_with_a_reason(
    change: dict[str, object], reason: str, field: str
) -> None:
    d = json.loads(sample().to_json())
    for k, v in change.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    with pytest.raises(AlertError) as exc:
        parse_alert(json.dumps(d).encode())
    assert exc.value.reason == reason
    assert field in str(exc.value)


def test_not_json_oversized_and_not_an_object() -> None:
    for payload, reason in [
        (b"\x00\x01\x02", "bad_json"),
        (b"\xc3\x28", "bad_json"),
        (b'"just a string"', "bad_type"),
        (b"null", "bad_type"),
        (b" " * (MAX_PAYLOAD_BYTES + 1), "oversized"),
    ]:
        with pytest.raises(AlertError) as exc:
            parse_alert(payload)
        assert exc.value.reason == reason, payload[:20]


def test_edge_refuses_to_build_an_invalid_alert() -> None:
    with pytest.raises(AlertError, match="score"):
        sample(score=2.0)


def test_alert_keys() -> None:
    assert parse_alert_key("railfbg/alert/f1/v1/right") == ("f1", "v1", "right")
    for bad in ["railfbg/alert/f1/v1", "railfbg/alert/f1/v1/up", "railfbg/x/f1/v1/left"]:
        with pytest.raises(AlertError) as exc:
            parse_alert_key(bad)
        assert exc.value.reason == "bad_key" and bad in str(exc.value)


@pytest.mark.parametrize(
    ("stage", "revises"),
    [("early", None), ("final", None), ("final", "e" * 32), ("withdrawn", "e" * 32)],
)
def test_round_trip_of_each_stage(stage: str, revises: str | None) -> None:
    a = sample(stage=stage, revises=revises)
    d = json.loads(a.to_json())
    assert d["version"] == 3
    assert d["stage"] == stage
    assert ("revises" in d) == (revises is not None)
    b = parse_alert(a.to_json())
    assert b == a
    assert (b.stage, b.revises) == (stage, revises)
    assert b.extra == {}


def test_a_version_1_message_without_stage_is_final() -> None:
    d = json.loads(sample().to_json())
    d["version"] = 1
    del d["stage"]
    a = parse_alert(json.dumps(d).encode())
    assert (a.version, a.stage, a.revises) == (1, "final", None)
    # Written back out it says what it is.
    assert json.loads(a.to_json())["stage"] == "final"


@pytest.mark.parametrize(
    ("change", "reason", "field"),
    [
        ({"stage": "tentative"}, "bad_field", "stage"),
        ({"stage": None}, "bad_field", "stage"),
        ({"stage": 1}, "bad_field", "stage"),
        ({"revises": ""}, "bad_field", "revises"),
        ({"revises": 17}, "bad_field", "revises"),
        ({"revises": "x" * 129}, "bad_field", "revises"),
        ({"stage": "early", "revises": "e" * 32}, "bad_field", "early"),
        ({"stage": "withdrawn"}, "missing_field", "revises"),
        ({"stage": "withdrawn", "revises": None}, "missing_field", "revises"),
        ({"stage": "final", "revises": "SELF"}, "bad_field", "own id"),
        ({"stage": "withdrawn", "revises": "SELF"}, "bad_field", "own id"),
    ],
)
def test_lifecycle_fields_are_checked(change: dict[str, object], reason: str, field: str) -> None:
    d = json.loads(sample().to_json())
    for k, v in change.items():
        d[k] = d["id"] if v == "SELF" else v
    with pytest.raises(AlertError) as exc:
        parse_alert(json.dumps(d).encode())
    assert exc.value.reason == reason
    assert field in str(exc.value)


def test_edge_refuses_to_build_an_inconsistent_lifecycle() -> None:
    with pytest.raises(AlertError, match="withdrawn"):
        sample(stage="withdrawn")
    with pytest.raises(AlertError, match="early"):
        sample(stage="early", revises="e" * 32)
    with pytest.raises(AlertError, match="own id"):
        sample(stage="final", alert_id="a" * 32, revises="a" * 32)
