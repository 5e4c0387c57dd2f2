"""History filters written once (railfbg.alerts.history): the store's SQL, the rules applied in
Python, and the dashboard's alert list give the same alerts on generated data.

Alerts are generated with early alerts concluded by final or withdrawn ones (some of the same
vehicle, one from another car, which must not count), stored in a real SQLite file; filters are
drawn over every rule. The expected standing of each alert is computed here from the generated
links, independently of the store.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from railfbg.alerts.history import RULES, Columns, HistoryFilter
from railfbg.alerts.schema import KINDS, STAGES, Alert
from railfbg.alerts.store import AlertStore
from railfbg.dashboard.api import list_alerts
from railfbg.dashboard.view import FleetView

S = 1_000_000_000
T0 = 1_765_000_000 * S


def _alerts(rng: random.Random, n: int = 160) -> list[Alert]:
    out: list[Alert] = []
    early: list[Alert] = []
    for i in range(n):
        fleet = rng.choice(["f1", "f2"])
        vehicle = rng.choice(["v1", "v2", "v3"])
        stage = rng.choice(["early", "final", "final", "withdrawn"])
        if stage == "withdrawn" and not early:
            stage = "final"  # a withdrawal always names the early alert it withdraws
        revises = None
        if stage != "early" and early and (stage == "withdrawn" or rng.random() < 0.6):
            target = rng.choice(early)
            fleet, vehicle = target.fleet, target.vehicle
            if rng.random() < 0.1:  # another car's alert cannot conclude this one
                vehicle = "v9"
            revises = target.id
        a = Alert.new(
            fleet=fleet,
            vehicle=vehicle,
            side=rng.choice(["left", "right"]),
            kind=rng.choice(KINDS),
            score=rng.random(),
            odometer_m=round(rng.uniform(0, 2000), 1),
            speed_mps=20.0,
            model_version="m",
            threshold_version="t",
            detected_ns=T0 + rng.randrange(0, 3600) * S,
            alert_id=f"a{i:03d}",
            stage=stage,
            revises=revises,
        )
        out.append(a)
        if stage == "early":
            early.append(a)
    return out


def _revised_by(alerts: list[Alert]) -> dict[str, str | None]:
    """Per alert, the earliest alert of its fleet and vehicle that revises it."""
    out: dict[str, str | None] = {}
    for a in alerts:
        by = [
            c for c in alerts if c.revises == a.id and (c.fleet, c.vehicle) == (a.fleet, a.vehicle)
        ]
        out[a.id] = min(by, key=lambda c: (c.detected_ns, c.id)).id if by else None
    return out


def _filters(rng: random.Random, alerts: list[Alert], n: int) -> list[HistoryFilter]:
    values = {
        "fleet": ["f1", "f2", "f3"],
        "vehicle": ["v1", "v2", "v9"],
        "kind": list(KINDS),
        "stage": list(STAGES),
        "since_ns": [a.detected_ns for a in alerts[:20]],
        "until_ns": [a.detected_ns for a in alerts[20:40]],
        "from_m": [a.position.odometer_m for a in alerts[:20]] + [-1.0, 0.0],
        "to_m": [a.position.odometer_m for a in alerts[20:40]] + [2500.0],
    }
    assert set(values) == {r.field for r in RULES}  # every rule is drawn
    out = [HistoryFilter(), HistoryFilter(current=True), HistoryFilter(current=False)]
    for _ in range(n):
        kw: dict[str, object] = {f: rng.choice(v) for f, v in values.items() if rng.random() < 0.3}
        kw["current"] = rng.choice([None, None, True, False])
        out.append(HistoryFilter(**kw))  # type: ignore[arg-type]
    return out


@pytest.fixture(scope="module")
def stored(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Alert]]:
    alerts = _alerts(random.Random(18))
    path = tmp_path_factory.mktemp("history") / "alerts.db"
    store = AlertStore(path)
    rng = random.Random(1)
    order = alerts[:]
    rng.shuffle(order)  # arrival order does not matter
    for i in range(0, len(order), 7):
        store.insert(order[i : i + 7])
    store.close()
    return path, alerts


def test_the_store_and_the_rules_agree(stored: tuple[Path, list[Alert]]) -> None:
    path, alerts = stored
    by = _revised_by(alerts)
    assert sum(v is not None for v in by.values()) >= 10  # the lifecycle is exercised
    store = AlertStore(path, readonly=True)
    try:
        nonempty = 0
        for flt in _filters(random.Random(2), alerts, 300):
            got = [h.alert.id for h in store.history(flt)]
            want = sorted(
                (a for a in alerts if flt.matches(Columns.of(a), by[a.id])),
                key=lambda a: (a.detected_ns, a.id),
            )
            assert got == [a.id for a in want], flt
            assert all(h.revised_by == by[h.alert.id] for h in store.history(flt))
            nonempty += bool(got)
        assert nonempty > 100  # the filters are not all empty
    finally:
        store.close()


def test_the_dashboard_list_agrees_with_the_store(stored: tuple[Path, list[Alert]]) -> None:
    path, alerts = stored
    store = AlertStore(path, readonly=True)
    view = FleetView(path)
    try:
        snap = view.snapshot()
        for flt in _filters(random.Random(3), alerts, 120):
            params = {
                k: [str(v).lower() if isinstance(v, bool) else str(v)]
                for k in (r.field for r in RULES)
                if (v := getattr(flt, k)) is not None
            }
            if flt.current is not None:
                params["current"] = [str(flt.current).lower()]
            if (
                flt.since_ns is not None
                and flt.until_ns is not None
                and flt.since_ns > flt.until_ns
            ) or (flt.from_m is not None and flt.to_m is not None and flt.from_m > flt.to_m):
                continue  # the API refuses an empty range outright (400)
            params["limit"] = ["1000"]
            page = list_alerts(snap, params)
            got = sorted(a["id"] for a in page["alerts"])
            assert page["matched"] == len(got)
            assert got == sorted(h.alert.id for h in store.history(flt)), flt
    finally:
        view.close()
        store.close()


@pytest.mark.parametrize(
    ("params", "want"),
    [
        ({}, HistoryFilter()),
        ({"current": "yes"}, HistoryFilter(current=True)),
        ({"current": "0"}, HistoryFilter(current=False)),
        ({"kind": "break", "from_m": "12.5"}, HistoryFilter(kind="break", from_m=12.5)),
    ],
)
def test_selector_parameters_parse_to_filters(params: dict[str, str], want: HistoryFilter) -> None:
    assert HistoryFilter.from_params(params) == want


def test_sql_values_are_bound_not_formatted() -> None:
    sql, args = HistoryFilter(vehicle="v1'; DROP TABLE alerts; --", to_m=3.0).where()
    assert "DROP" not in sql and args == ["v1'; DROP TABLE alerts; --", 3.0]
