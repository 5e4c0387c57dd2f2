"""Early alerts and their conclusions at the wayside: store, history rows, sites, migration.

Real SQLite files on disk; the same pairs are stored in both arrival orders and must give the
same answers.
"""

from __future__ import annotations

import functools
import sqlite3
from pathlib import Path

import pytest

from alerts_helpers.legacy import old_database
from alerts_helpers.lifecycle import staged_alert
from railfbg.alerts import Alert, AlertStore, HistoryFilter, group_sites
from railfbg.alerts.identity import AlertKey
from railfbg.alerts.sites import conclusions, standing

S = 1_000_000_000
T0 = 1_765_000_000 * S


alert = functools.partial(staged_alert, t0_ns=T0, vehicle="v1")


def revised_by(store: AlertStore, flt: HistoryFilter | None = None) -> dict[str, str | None]:
    return {h.alert.id: h.revised_by for h in store.history(flt or HistoryFilter())}


def site_summary(alerts: list[Alert]) -> list[tuple[float, str, int, list[str]]]:
    return [(s.odometer_m, s.kind, s.alerts, s.alert_ids) for s in group_sites(alerts)]


EARLY = alert("e1", 0.0, stage="early", score=0.7)
FINAL = alert("f1c", 0.2, stage="final", revises="e1", kind="crack", odo=1000.4, score=0.8)
WITHDRAWN = alert("w1", 0.2, stage="withdrawn", revises="e1", odo=1000.4, score=0.1)
OTHER = alert("o1", 3600.0, vehicle="v2", odo=1001.0)  # an ordinary alert, another car, later


@pytest.mark.parametrize("conclusion", [FINAL, WITHDRAWN], ids=["final", "withdrawn"])
def test_both_arrival_orders_give_the_same_history_and_sites(
    tmp_path: Path, conclusion: Alert
) -> None:
    results = []
    for name, order in (("in-order", [EARLY, conclusion]), ("reversed", [conclusion, EARLY])):
        store = AlertStore(tmp_path / f"{name}.db")
        for a in [*order, OTHER]:  # one commit each: they arrive apart
            assert store.insert([a]) == [True]
        assert store.insert([EARLY, conclusion]) == [False, False]  # resends are stored once
        rows = store.history(HistoryFilter())
        current = store.query(HistoryFilter(current=True))
        results.append(
            (
                [(h.alert.id, h.alert.stage, h.alert.revises, h.revised_by) for h in rows],
                [a.id for a in current],
                site_summary(store.query(HistoryFilter())),
                site_summary(current),
            )
        )
        store.close()
    assert results[0] == results[1]
    history, current_ids, sites_all, sites_current = results[0]
    assert (EARLY.id, "early", None, conclusion.id) in history
    assert (conclusion.id, conclusion.stage, "e1", None) in history
    assert (OTHER.id, "final", None, None) in history
    # The sites of the whole store and of the alerts that stand are the same sites.
    assert sites_all == sites_current
    if conclusion is FINAL:
        assert current_ids == ["f1c", "o1"]
        # The concluded early is replaced by its conclusion: the site is the crack and o1.
        assert sites_all == [(pytest.approx(1000.7), "break", 2, ["f1c", "o1"])]
    else:
        assert current_ids == ["o1"]
        assert sites_all == [(1001.0, "break", 1, ["o1"])]


def test_withdrawn_removes_the_site_and_an_unconcluded_early_counts(tmp_path: Path) -> None:
    store = AlertStore(tmp_path / "w.db")
    store.insert([EARLY])
    # While the conclusion is in flight the early alert is a site of its own: nothing missed.
    sites = group_sites(store.query(HistoryFilter(current=True)))
    assert [(s.kind, s.alert_ids) for s in sites] == [("break", ["e1"])]
    assert revised_by(store) == {"e1": None}
    store.insert([WITHDRAWN])
    assert group_sites(store.query(HistoryFilter(current=True))) == []
    assert group_sites(store.query(HistoryFilter())) == []
    assert revised_by(store) == {"e1": "w1", "w1": None}
    store.close()


def test_stage_and_current_filters(tmp_path: Path) -> None:
    store = AlertStore(tmp_path / "f.db")
    e2 = alert("e2", 10.0, stage="early", odo=2000.0)  # not concluded yet
    store.insert([EARLY, FINAL, e2, OTHER])
    assert [a.id for a in store.query(HistoryFilter(stage="early"))] == ["e1", "e2"]
    assert [a.id for a in store.query(HistoryFilter(stage="early", current=True))] == ["e2"]
    assert [a.id for a in store.query(HistoryFilter(stage="final"))] == ["f1c", "o1"]
    # kind=break leaves out the crack that concluded e1, yet e1 still does not stand.
    assert [a.id for a in store.query(HistoryFilter(kind="break", current=True))] == ["e2", "o1"]
    flt = HistoryFilter.from_params({"stage": "early", "current": "true", "vehicle": "v1"})
    assert (flt.stage, flt.current, flt.vehicle) == ("early", True, "v1")
    assert HistoryFilter.from_params({"current": "0"}).current is False
    assert HistoryFilter.from_params({}).current is None
    # current=false: the alerts that no longer stand (as the dashboard's filter has it).
    assert [a.id for a in store.query(HistoryFilter(current=False))] == ["e1"]
    store.close()


@pytest.mark.parametrize(
    ("params", "what"),
    [({"stage": "tentative"}, "stage='tentative'"), ({"current": "maybe"}, "current='maybe'")],
)
def test_bad_lifecycle_parameters_name_themselves(params: dict[str, str], what: str) -> None:
    with pytest.raises(ValueError, match=what):
        HistoryFilter.from_params(params)


def test_a_car_cannot_conclude_another_cars_alert(tmp_path: Path) -> None:
    store = AlertStore(tmp_path / "x.db")
    intruder = alert("w9", 1.0, stage="withdrawn", revises="e1", vehicle="v2")
    store.insert([EARLY, intruder])
    assert revised_by(store) == {"e1": None, "w9": None}
    assert [a.id for a in store.query(HistoryFilter(current=True))] == ["e1"]
    assert conclusions([EARLY, intruder]) == {}
    assert [a.id for a in standing([EARLY, intruder])] == ["e1"]
    store.close()


def test_a_second_conclusion_does_not_depend_on_arrival(tmp_path: Path) -> None:
    # A buggy edge concluding one early alert twice: the earliest conclusion is the one.
    late = alert("f2", 0.5, revises="e1", odo=1000.2)
    for n, order in enumerate(([EARLY, FINAL, late], [late, EARLY, FINAL], [FINAL, late, EARLY])):
        store = AlertStore(tmp_path / f"two-{n}.db")
        for a in order:
            store.insert([a])
        assert revised_by(store)["e1"] == "f1c"
        assert conclusions(order) == {AlertKey.of(EARLY): AlertKey.of(FINAL)}
        store.close()


def test_a_version_1_file_is_readable_as_it_is_and_migrated_in_place(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    old_database(db, [alert("old-1", 0.0), alert("old-2", 5.0, kind="crack", odo=3000.0)])
    # Read-only (railfbg alerts --db on a file the collector has not opened since): no change.
    ro = AlertStore(db, readonly=True)
    assert revised_by(ro) == {"old-1": None, "old-2": None}
    assert [a.stage for a in ro.query(HistoryFilter(stage="final", current=True))] == ["final"] * 2
    assert ro.query(HistoryFilter(stage="early")) == []
    ro.close()
    con = sqlite3.connect(db)
    assert "stage" not in {r[1] for r in con.execute("PRAGMA table_info(alerts)")}
    con.close()

    store = AlertStore(db)
    con = sqlite3.connect(db)
    cols = {r[1]: r for r in con.execute("PRAGMA table_info(alerts)")}
    assert cols["stage"][2:5] == ("TEXT", 1, "'final'")  # type, NOT NULL, default
    assert cols["revises"][2] == "TEXT"
    assert "alerts_revises" in {r[1] for r in con.execute("PRAGMA index_list(alerts)")}
    assert con.execute("SELECT id, stage, revises FROM alerts ORDER BY id").fetchall() == [
        ("old-1", "final", None),
        ("old-2", "final", None),
    ]
    con.close()
    old = store.query(HistoryFilter())
    assert [(a.id, a.version, a.stage, a.revises) for a in old] == [
        ("old-1", 1, "final", None),
        ("old-2", 1, "final", None),
    ]
    # New alerts go into the migrated table and the lifecycle works there.
    assert store.insert([FINAL, EARLY]) == [True, True]
    assert revised_by(store) == {"old-1": None, "e1": "f1c", "f1c": None, "old-2": None}
    assert [a.id for a in store.query(HistoryFilter(current=True))] == ["old-1", "f1c", "old-2"]
    store.close()
    # Opening it again finds nothing left to migrate.
    AlertStore(db).close()


def test_conclusions_are_looked_up_through_the_revises_index(tmp_path: Path) -> None:
    # SQLite would rather take the (vehicle, detected_ns) index for the ORDER BY and scan every
    # row of the vehicle for every row read: the query plan must name the revises index.
    from railfbg.alerts.store import _REVISED_BY

    store = AlertStore(tmp_path / "plan.db")
    many = [alert(f"n{i}", 10.0 + i, odo=2000.0 + i, vehicle=f"v{i % 3}") for i in range(600)]
    store.insert([EARLY, FINAL, OTHER, *many])
    store.close()
    con = sqlite3.connect(tmp_path / "plan.db")
    con.execute("ANALYZE")  # with statistics too (an administrator may have run it)
    where, args = HistoryFilter(current=True, vehicle="v1").where()
    for sql, bound in (
        (f"SELECT {_REVISED_BY} FROM alerts AS a", []),
        (f"SELECT a.id FROM alerts AS a{where}", args),
    ):
        plan = [r[3] for r in con.execute("EXPLAIN QUERY PLAN " + sql, bound)]
        searches = [p for p in plan if p.startswith("SEARCH c")]
        assert searches and all("alerts_revises" in p for p in searches), plan
    con.close()


def test_alerts_command_lists_stages_and_builds_sites_from_standing_alerts(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    db = tmp_path / "wayside.sqlite"
    store = AlertStore(db)
    far = alert("e2", 1.0, stage="early", odo=5000.0)
    store.insert([EARLY, FINAL, far, alert("w2", 1.2, stage="withdrawn", revises="e2", odo=5000.0)])
    store.close()

    def cli(*args: str) -> str:
        r = subprocess.run(
            [sys.executable, "-m", "railfbg.cli", "alerts", "--db", str(db), *args],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        return r.stdout

    sites = [json.loads(line) for line in cli("--sites", "--json").splitlines()]
    # The early break at 1000 m was concluded as a crack; the one at 5000 m was withdrawn.
    assert [(round(s["odometer_m"]), s["kind"], s["alerts"]) for s in sites] == [(1000, "crack", 1)]
    table = cli()
    assert "stage" in table.splitlines()[0] and "withdrawn" in table and "early" in table
