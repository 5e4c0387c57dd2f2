"""Alerts for the lifecycle tests: an id, a time, a stage and what it revises."""

from __future__ import annotations

from railfbg.alerts import Alert


def staged_alert(
    alert_id: str,
    t_s: float,
    *,
    t0_ns: int,
    stage: str = "final",
    revises: str | None = None,
    kind: str = "break",
    vehicle: str = "v1",
    odo: float = 1000.0,
    score: float = 0.9,
) -> Alert:
    """An alert of fleet f1, left rail, detected ``t_s`` seconds after ``t0_ns``."""
    return Alert.new(
        fleet="f1",
        vehicle=vehicle,
        side="left",
        kind=kind,
        score=score,
        odometer_m=odo,
        speed_mps=20.0,
        model_version="m",
        threshold_version="t",
        detected_ns=int(t0_ns + t_s * 1e9),
        alert_id=alert_id,
        stage=stage,
        revises=revises,
    )
