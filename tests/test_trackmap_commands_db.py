"""``railfbg trackmap ... --db COLLECTOR.sqlite --fleet F``: the fleet's map in the collector's
SQLite file (table ``fleet_maps``), imported into, shown, exported and diffed, on real files."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from railfbg.alerts import AlertStore
from railfbg.cli import main
from railfbg.detect.trackmap import Observation, TrackMap
from railfbg.detect.trackmap_commands import FLEET_MAPS_SCHEMA, read_fleet_map

UPDATED_NS = 1_700_000_000_000_000_000


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "collector.sqlite"
    AlertStore(path).close()
    return path


def fleet_map(db: Path, fleet: str = "f1") -> tuple[int, int, TrackMap]:
    con = sqlite3.connect(db)
    try:
        found = read_fleet_map(con, fleet, str(db))
    finally:
        con.close()
    assert found is not None
    return found.version, found.updated_ns, found.map


def seed(db: Path, version: int = 4) -> TrackMap:
    """A learned map as the collector would hold it: three runs saw features at 100.3 and
    500.0, and the last one alarmed a break at 820.0."""
    tm = TrackMap()
    peaks = np.array([-1.0, -0.9, -0.7, -0.6])
    for run in range(3):
        obs = [Observation(x, peaks, "none", "", 15.0) for x in (100.3, 500.0)]
        alarms = [(820.0, "break", "")] if run == 2 else []
        tm.observe(obs, (0.0, 1000.0), alarms=alarms)
    con = sqlite3.connect(db)
    con.execute(FLEET_MAPS_SCHEMA)
    con.execute(
        "INSERT INTO fleet_maps VALUES (?, ?, ?, ?)",
        ("f1", version, UPDATED_NS, json.dumps(tm.to_dict())),
    )
    con.commit()
    con.close()
    return tm


def test_import_merges_into_the_fleet_map_and_bumps_its_version(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    seeded = seed(db, version=4)
    assets = tmp_path / "assets.csv"
    # 100.0: the learned feature at 100.3 (promoted); 820.5: the break (stays a defect);
    # 300.0: nothing there (added).
    assets.write_text("chainage_m,kind,rail\n100.0,bolted_joint,left\n300,frog,\n820.5,switch,\n")
    assert main(["trackmap", "import", str(assets), "--db", str(db), "--fleet", "f1"]) == 0
    out = capsys.readouterr().out
    assert f"{db}: fleet f1 map version 5, 4 sites" in out
    assert "1 added, 1 promoted, 1 defect" in out
    version, updated_ns, tm = fleet_map(db)
    assert version == 5 and updated_ns > UPDATED_NS
    assert tm.runs == 3  # the learned history is kept
    assert tm.coverage == seeded.coverage and tm.coverage  # so are the stretches runs passed
    got = [(round(s.chainage_m, 1), s.kind, s.source, s.rail, s.runs_seen) for s in tm.sites]
    assert got == [
        (100.3, "bolted_joint", "asset", "left", 3),
        (300.0, "frog", "asset", "", 0),
        (500.0, "feature", "learned", "", 3),
        (820.0, "break", "defect", "", 0),
    ]
    # The break stays a defect until repaired, and then is the register's switch again.
    assert tm.sites[3].was == "switch"
    cleared = tm.mark_repaired(820.0)
    assert cleared is not None and (cleared.kind, cleared.source) == ("switch", "asset")
    # Importing the same register again changes nothing but the version.
    assert main(["trackmap", "import", str(assets), "--db", str(db), "--fleet", "f1"]) == 0
    assert "2 unchanged" in capsys.readouterr().out
    assert fleet_map(db)[0] == 6 and len(fleet_map(db)[2]) == 4


def test_show_export_and_diff_a_fleet_map(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tm = seed(db)
    assert main(["trackmap", "show", "--db", str(db), "--fleet", "f1"]) == 0
    out = capsys.readouterr().out
    assert f"{db} fleet f1 (version 4): 3 sites, 3 runs, 1 defect sites" in out
    assert main(["trackmap", "export", "--db", str(db), "--fleet", "f1", "--format", "json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["kind"], r["source"]) for r in rows] == [
        ("feature", "learned"),
        ("feature", "learned"),
        ("break", "defect"),
    ]
    other = tmp_path / "other.json"
    tm.mark_repaired(820.0)
    tm.save(other)
    assert main(["trackmap", "diff", "--db", str(db), "--fleet", "f1", str(other)]) == 0
    out = capsys.readouterr().out
    assert "-     820.00  break (defect)" in out
    assert f"1 differences ({db} fleet f1 (version 4) -> {other})" in out


def test_bad_db_and_fleet_are_one_line_errors(
    db: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assets = tmp_path / "assets.csv"
    assets.write_text("chainage_m,kind\n100,frog\n")
    missing = tmp_path / "nowhere.sqlite"

    def err(argv: list[str], status: int) -> str:
        assert main(argv) == status, argv
        text = capsys.readouterr().err.strip()
        assert "\n" not in text and "Traceback" not in text
        return text

    imp = ["trackmap", "import", str(assets)]
    assert f"{missing}: no such collector file" in err(
        [*imp, "--db", str(missing), "--fleet", "f1"], 1
    )
    assert not missing.exists()  # a typo does not make an empty collector file
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 10)
    assert f"{junk}: not a collector file" in err(
        ["trackmap", "show", "--db", str(junk), "--fleet", "f1"], 1
    )
    other = tmp_path / "other.sqlite"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.close()
    assert "no alerts table" in err([*imp, "--db", str(other), "--fleet", "f1"], 1)
    # No table yet, then a table without this fleet.
    assert f"{db}: fleet 'f1' has no map (no fleet has one yet)" in err(
        ["trackmap", "show", "--db", str(db), "--fleet", "f1"], 1
    )
    seed(db)
    assert f"{db}: fleet 'f9' has no map (maps of: f1); --create starts one" in err(
        [*imp, "--db", str(db), "--fleet", "f9"], 1
    )
    assert "fleet 'f9' has no map (maps of: f1)" in err(
        ["trackmap", "export", "--db", str(db), "--fleet", "f9"], 1
    )
    # Usage: exit 2.
    assert "--db needs --fleet" in err([*imp, "--db", str(db)], 2)
    assert "--fleet 'a b'" in err([*imp, "--db", str(db), "--fleet", "a b"], 2)
    assert "one of them" in err([*imp, "-o", str(tmp_path / "m.json"), "--db", str(db)], 2)
    assert "one of them" in err(imp, 2)
    assert "--fleet needs --db" in err(
        ["trackmap", "show", str(tmp_path / "m.json"), "--fleet", "f1"], 2
    )
    assert "not both" in err(
        ["trackmap", "show", str(tmp_path / "m.json"), "--db", str(db), "--fleet", "f1"], 2
    )
    assert "one" in err(
        ["trackmap", "diff", "--db", str(db), "--fleet", "f1", "a.json", "b.json"], 2
    )
    # A failed import changed nothing.
    assert fleet_map(db)[0] == 4
    # --create starts a fleet's map at version 1.
    assert main([*imp, "--db", str(db), "--fleet", "f9", "--create"]) == 0
    version, _, tm = fleet_map(db, "f9")
    assert version == 1 and [(s.chainage_m, s.kind, s.source) for s in tm.sites] == [
        (100.0, "frog", "asset")
    ]


def test_two_assets_closer_than_the_tolerance_stay_two_sites(db: Path, tmp_path: Path) -> None:
    seed(db)
    assets = tmp_path / "assets.csv"
    # Both within 1.5 m of the learned feature at 500.0: the first register row takes it, the
    # second is a site of its own.
    assets.write_text("chainage_m,kind\n500.4,frog\n501.0,switch\n")
    assert main(["trackmap", "import", str(assets), "--db", str(db), "--fleet", "f1"]) == 0
    got = [(round(s.chainage_m, 1), s.kind, s.source) for s in fleet_map(db)[2].sites]
    assert got[1:3] == [(500.0, "frog", "asset"), (501.0, "switch", "asset")]
    assert len(got) == 4
