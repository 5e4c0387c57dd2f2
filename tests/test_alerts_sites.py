"""Fleet view: grouping alerts of different passes into sites."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from railfbg.alerts import Alert, group_sites
from railfbg.alerts.sites import distance_m

S = 1_000_000_000


def at(vehicle: str, odo: float, t_s: float, kind: str = "crack", **kw: object) -> Alert:
    return Alert.new(
        fleet=str(kw.pop("fleet", "f1")),
        vehicle=vehicle,
        side="left",
        kind=kind,
        score=0.8,
        odometer_m=odo,
        speed_mps=20.0,
        model_version="m",
        threshold_version="t",
        detected_ns=int(1_765_000_000 * S + t_s * S),
        **kw,  # type: ignore[arg-type]
    )


def test_alerts_within_a_few_metres_are_one_site() -> None:
    alerts = [
        at("v1", 1000.0, 0),
        at("v1", 1001.5, 0.2),  # same pass: both axle boxes within a second
        at("v1", 999.0, 3600),  # v1 again an hour later: a second pass
        at("v2", 1002.0, 7200, kind="break"),
        at("v3", 5000.0, 10),  # far away: its own site
    ]
    sites = group_sites(alerts, radius_m=5.0)
    assert len(sites) == 2
    s, lone = sites
    assert (s.alerts, s.vehicles, s.passes, s.confirmed, s.kind) == (4, 2, 3, True, "break")
    assert abs(s.odometer_m - 1000.625) < 1e-9
    assert (lone.alerts, lone.vehicles, lone.passes, lone.confirmed) == (1, 1, 1, False)


def test_one_vehicle_many_passes_is_not_confirmed() -> None:
    sites = group_sites([at("v1", 200.0, h * 3600) for h in range(5)])
    assert len(sites) == 1
    assert (sites[0].passes, sites[0].vehicles, sites[0].confirmed) == (5, 1, False)


def test_lat_lon_is_used_when_known() -> None:
    # Same odometer reading but 100 m apart on the ground (0.0009 deg latitude ~ 100 m).
    a = at("v1", 10.0, 0, lat_deg=48.0, lon_deg=11.0)
    b = at("v2", 10.0, 60, lat_deg=48.0009, lon_deg=11.0)
    c = at("v3", 900.0, 120, lat_deg=48.00001, lon_deg=11.00001)  # ~1.3 m from a
    sites = group_sites([a, b, c], radius_m=5.0)
    assert sorted(s.alerts for s in sites) == [1, 2]


def test_fleets_are_never_mixed_and_order_does_not_matter() -> None:
    alerts = [at("v1", 100.0, 0), at("v2", 100.0, 5, fleet="f2"), at("v3", 103.0, 9)]
    one = group_sites(alerts)
    two = group_sites(list(reversed(alerts)))
    assert [(s.fleet, s.alerts, s.alert_ids) for s in one] == [
        (s.fleet, s.alerts, s.alert_ids) for s in two
    ]
    assert [(s.fleet, s.vehicles) for s in one] == [("f1", 2), ("f2", 1)]


def brute_force(alerts: list[Alert], radius_m: float) -> list[list[str]]:
    """The grouping rule without any index: nearest site centre within the radius, else new."""
    groups: list[list[Alert]] = []
    for a in sorted(alerts, key=lambda x: (x.detected_ns, x.id)):
        best, best_d = None, radius_m
        for g in groups:
            if g[0].fleet != a.fleet:
                continue
            geo = [m for m in g if m.position.lat_deg is not None]
            odo = sum(m.position.odometer_m for m in g) / len(g)
            lat = sum(m.position.lat_deg for m in geo) / len(geo) if geo else None  # type: ignore[misc]
            lon = sum(m.position.lon_deg for m in geo) / len(geo) if geo else None  # type: ignore[misc]
            d = distance_m(a, odo, lat, lon)
            if d <= best_d:
                best, best_d = g, d
        if best is None:
            groups.append([a])
        else:
            best.append(a)
    return sorted(sorted(m.id for m in g) for g in groups)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["v1", "v2", "v3"]),
            st.floats(0, 200),
            st.booleans(),
            st.floats(-0.0005, 0.0005),
            st.sampled_from(["f1", "f2"]),
        ),
        max_size=60,
    ),
    st.sampled_from([1.0, 5.0, 20.0]),
)
def test_indexed_grouping_equals_brute_force(
    points: list[tuple[str, float, bool, float, str]], radius_m: float
) -> None:
    alerts = [
        at(v, odo, i, fleet=fleet, **({"lat_deg": 60.0 + dl, "lon_deg": 10.0 - dl} if geo else {}))
        for i, (v, odo, geo, dl, fleet) in enumerate(points)
    ]
    got = sorted(s.alert_ids for s in group_sites(alerts, radius_m=radius_m))
    assert got == brute_force(alerts, radius_m)


def test_one_id_from_two_vehicles_is_two_alerts() -> None:
    # Ids are per vehicle: the same id from v1 and v2 at one place is two passes of a site.
    sites = group_sites([at("v1", 1000.0, 0, alert_id="x"), at("v2", 1001.0, 600, alert_id="x")])
    (s,) = sites
    assert (s.alerts, s.vehicles, s.passes, s.confirmed) == (2, 2, 2, True)
    assert s.alert_ids == ["x", "x"] and s.alert_keys == ["f1/v1/x", "f1/v2/x"]


def test_a_conclusion_replaces_only_its_own_vehicles_early_alert() -> None:
    from railfbg.alerts.identity import AlertKey
    from railfbg.alerts.sites import conclusions

    early1 = at("v1", 1000.0, 0, kind="break", alert_id="e", stage="early")
    early2 = at("v2", 3000.0, 5, kind="break", alert_id="e", stage="early")
    final1 = at("v1", 1000.0, 1, alert_id="c", stage="final", revises="e")
    got = conclusions([early1, early2, final1])
    assert got == {AlertKey("f1", "v1", "e"): AlertKey("f1", "v1", "c")}
    sites = group_sites([early1, early2, final1])
    assert [(s.odometer_m, s.alert_keys, s.kind) for s in sites] == [
        (1000.0, ["f1/v1/c"], "crack"),
        (3000.0, ["f1/v2/e"], "break"),
    ]
