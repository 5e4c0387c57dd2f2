"""``railfbg trackmap`` (import an asset register, show, export, diff, mark a map: map files,
or a fleet's map in the collector's SQLite file) and ``railfbg evaluate-routes`` (the route
evaluation of railfbg.detect.routes)."""

from __future__ import annotations

import argparse
import csv
import io
import json
import re
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from railfbg.detect.trackmap import TrackMap


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``trackmap`` and ``evaluate-routes`` to the ``railfbg`` parser."""
    tm = sub.add_parser(
        "trackmap",
        help="track maps: import an asset register, show, export, diff, mark sites",
        description="Track maps (railfbg.detect.TrackMap, JSON): the sites of a line.",
    )
    ops = tm.add_subparsers(dest="op", metavar="OP", required=True)
    imp = ops.add_parser(
        "import",
        help="a map from an asset register (CSV chainage_m,kind[,rail]), to a file or a fleet",
        description=(
            "Write the asset register as a map file (-o), or merge it into a fleet's map in "
            "the collector's SQLite file (--db --fleet: learned and defect sites are kept, "
            "the map's version goes up by one)."
        ),
    )
    imp.add_argument("assets", type=Path)
    imp.add_argument("-o", "--output", type=Path, default=None, help="map file to write")
    _db_options(imp)
    imp.add_argument(
        "--create", action="store_true", help="with --db: start the map of a fleet that has none"
    )
    imp.add_argument("--max-sites", type=int, default=None, help="bound on the map's sites")
    imp.set_defaults(handler=_import)
    show = ops.add_parser("show", help="print a map's sites as a table (a file or a fleet's)")
    show.add_argument("map", type=Path, nargs="?", default=None)
    _db_options(show)
    show.set_defaults(handler=_show)
    exp = ops.add_parser("export", help="write a map's sites as CSV or JSON")
    exp.add_argument("map", type=Path, nargs="?", default=None)
    _db_options(exp)
    exp.add_argument("-o", "--output", type=Path, default=None, help="file (default: stdout)")
    exp.add_argument(
        "--format", choices=("csv", "json"), default=None, help="default: from the suffix, else csv"
    )
    exp.set_defaults(handler=_export)
    diff = ops.add_parser(
        "diff",
        help="sites added, removed or changed from map A to map B",
        description=(
            "diff A B: from map file A to map file B; diff --db DB --fleet F B: from the "
            "fleet's map to map file B."
        ),
    )
    diff.add_argument("maps", type=Path, nargs="+", metavar="MAP")
    _db_options(diff)
    diff.set_defaults(handler=_diff)
    mark = ops.add_parser("mark", help="mark a site known (false alarm, feature) or repaired")
    mark.add_argument("map", type=Path)
    mark.add_argument("chainage_m", type=float)
    mark.add_argument("what", choices=("known", "repaired"))
    mark.add_argument("--rail", choices=("left", "right", ""), default="")
    mark.set_defaults(handler=_mark)

    ev = sub.add_parser(
        "evaluate-routes",
        help="alarms on a line run many times, with track memory; Markdown + PNG report",
        description=(
            "Simulate one 400 m line run many times (railfbg.detect.routes), replay 0, 1, 2, 4 "
            "and 8 history runs into a track map (empty, or from the asset register; with or "
            "without the maintenance team marking every false alarm after each run), and "
            "judge the test runs with new defects. Writes routes.md, routes.json and "
            "routes.png."
        ),
    )
    ev.add_argument("-o", "--output", type=Path, required=True, help="report directory")
    ev.add_argument("--model", type=Path, default=None, help="model .npz (default: shipped)")
    ev.add_argument("--history", type=int, default=8, help="history runs (default 8)")
    ev.add_argument("--tests", type=int, default=3, help="test runs with defects (default 3)")
    ev.add_argument("--lines", type=int, default=3, help="lines (seeds) simulated (default 3)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument(
        "--physics",
        choices=("presets", "randomised"),
        default="presets",
        help="the freight presets (default), or each line's track and car drawn from the "
        "training corpus's ranges (held-out physics for the map's rules)",
    )
    ev.add_argument(
        "--struck",
        choices=("all", "breaks", "off"),
        default="all",
        help="the map's struck-like-a-feature calls: all (default, as shipped), breaks (the "
        "break form alone) or off (the vigilant point alone)",
    )
    ev.set_defaults(handler=_evaluate_routes)


def _db_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--db", type=Path, default=None, help="the collector's SQLite file (railfbg collect --db)"
    )
    p.add_argument("--fleet", default=None, help="with --db: the fleet whose map to use")


# -- fleet maps in the collector's file -------------------------------------------------------
#
# The collector keeps each fleet's map in its SQLite file, table fleet_maps (the wayside
# contract, docs/detection.md "Track memory"): one row per fleet, its version +1 at every
# change, the map as json.dumps(TrackMap.to_dict()). The collector creates and writes the
# table; this command (an operator importing an asset register) and the dashboard (reading)
# follow the same rules. The helpers live here, beside the command, and the dashboard imports
# them (railfbg.detect may not import the wayside's packages).

FLEET_MAPS_SCHEMA = """
CREATE TABLE IF NOT EXISTS fleet_maps (
    fleet TEXT PRIMARY KEY,
    version INTEGER NOT NULL,
    updated_ns INTEGER NOT NULL,
    map_json TEXT NOT NULL
)
"""
_FLEET = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


@dataclass(frozen=True)
class FleetMap:
    """A fleet's row of ``fleet_maps``: ``version`` (+1 at every change), ``updated_ns`` (UTC
    ns of the last change) and the map."""

    fleet: str
    version: int
    updated_ns: int
    map: TrackMap


def fleet_map_versions(db: sqlite3.Connection) -> dict[str, int]:
    """fleet -> version of every row of ``fleet_maps`` ({} when the table is absent)."""
    try:
        rows = db.execute("SELECT fleet, version FROM fleet_maps ORDER BY fleet").fetchall()
    except sqlite3.OperationalError as exc:
        if "no such table" in str(exc):
            return {}
        raise
    return {str(f): int(v) for f, v in rows}


def read_fleet_map(db: sqlite3.Connection, fleet: str, where: str) -> FleetMap | None:
    """The fleet's map, or None when the table or the fleet's row is absent (no map yet). A
    row that does not hold a map is a :class:`TrackMapError` naming ``where`` and the fleet."""
    from railfbg.detect.trackmap import TrackMap, TrackMapError

    try:
        row = db.execute(
            "SELECT version, updated_ns, map_json FROM fleet_maps WHERE fleet = ?", (fleet,)
        ).fetchone()
    except sqlite3.OperationalError as exc:
        if "no such table" in str(exc):
            return None
        raise
    if row is None:
        return None
    at = f"{where}: fleet {fleet!r} map"
    try:
        data = json.loads(row[2])
    except (TypeError, ValueError) as exc:
        raise TrackMapError(f"{at}: not JSON ({exc})") from None
    return FleetMap(fleet, int(row[0]), int(row[1]), TrackMap.parse(data, at))


def _open_db(path: Path, write: bool) -> sqlite3.Connection:
    """The collector's file, opened without creating it; CommandError names what is wrong."""
    from railfbg.errors import CommandError

    if not path.is_file():
        raise CommandError(f"{path}: no such collector file (railfbg collect --db creates it)")
    mode = "rw" if write else "ro"
    try:
        db = sqlite3.connect(
            path.resolve().as_uri() + f"?mode={mode}", uri=True, isolation_level=None
        )
        db.execute("PRAGMA busy_timeout=5000")
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.Error as exc:
        raise CommandError(f"{path}: not a collector file ({exc})") from None
    if "alerts" not in tables:
        db.close()
        raise CommandError(f"{path}: not a collector file (no alerts table)")
    return db


def _fleet_of(args: argparse.Namespace) -> str:
    from railfbg.errors import UsageError

    if args.fleet is None:
        raise UsageError("--db needs --fleet NAME")
    if not _FLEET.match(args.fleet):
        raise UsageError(f"--fleet {args.fleet!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return str(args.fleet)


def _no_map(path: Path, db: sqlite3.Connection, fleet: str) -> str:
    have = sorted(fleet_map_versions(db))
    return f"{path}: fleet {fleet!r} has no map (" + (
        f"maps of: {', '.join(have)})" if have else "no fleet has one yet)"
    )


def _load_fleet(path: Path, fleet: str) -> FleetMap:
    from railfbg.detect.trackmap import TrackMapError
    from railfbg.errors import CommandError

    db = _open_db(path, write=False)
    try:
        found = read_fleet_map(db, fleet, str(path))
        if found is None:
            raise CommandError(_no_map(path, db, fleet))
        return found
    except TrackMapError as exc:
        raise CommandError(str(exc)) from None
    except sqlite3.Error as exc:
        raise CommandError(f"{path}: {exc}") from None
    finally:
        db.close()


def merge_assets(tm: TrackMap, assets: TrackMap) -> dict[str, int]:
    """Merge an asset register's sites into ``tm`` (in place) and count what happened: a site
    with nothing of ``tm`` within its tolerance is ``added``; a learned benign site there
    becomes the asset (``promoted``: its place, signature and runs are kept, its kind is the
    register's); an asset there takes the register's kind (``updated``, or ``unchanged``); a
    defect site stays a defect and will be the asset again when repaired (``defect``). Each
    site of ``tm`` takes one asset at most: two assets closer than the tolerance are two sites,
    as :meth:`TrackMap.from_assets` makes them."""
    counts = dict.fromkeys(("added", "promoted", "updated", "unchanged", "defect"), 0)
    taken: set[int] = set()
    added = []
    for a in assets.sites:
        s = tm.near(a.chainage_m, a.rail)
        if s is None or id(s) in taken:
            added.append(a)
            continue
        taken.add(id(s))
        if not s.rail:
            s.rail = a.rail
        if s.is_defect:
            # What it was before the defect: the repaired site comes back as this asset.
            s.was = a.kind
            counts["defect"] += 1
        elif s.source == "learned":
            s.source, s.kind = "asset", a.kind
            counts["promoted"] += 1
        elif s.kind != a.kind:
            s.kind = a.kind
            counts["updated"] += 1
        else:
            counts["unchanged"] += 1
    tm.sites.extend(added)
    counts["added"] = len(added)
    tm.sites.sort(key=lambda x: x.chainage_m)
    return counts


def import_into_fleet(
    path: Path, fleet: str, assets: TrackMap, *, create: bool = False, max_sites: int | None = None
) -> tuple[FleetMap, dict[str, int]]:
    """Merge ``assets`` into ``fleet``'s map in the collector file ``path``, in one
    transaction (the row's version +1, ``updated_ns`` now), as the collector writes it.
    A fleet without a map is an error unless ``create``."""
    from railfbg.detect.trackmap import TrackMap, TrackMapError
    from railfbg.errors import CommandError, UsageError

    db = _open_db(path, write=True)
    try:
        db.execute("BEGIN IMMEDIATE")  # the collector may write the row meanwhile: take the lock
        db.execute(FLEET_MAPS_SCHEMA)
        old = read_fleet_map(db, fleet, str(path))
        if old is None and not create:
            raise CommandError(_no_map(path, db, fleet) + "; --create starts one")
        tm = TrackMap() if old is None else old.map
        if max_sites is not None:
            if max_sites < 1:
                raise UsageError(f"--max-sites must be >= 1, got {max_sites}")
            tm.max_sites = max_sites
        counts = merge_assets(tm, assets)
        if len(tm) > tm.max_sites:
            raise UsageError(
                f"{path}: fleet {fleet!r} map would hold {len(tm)} sites > max_sites "
                f"{tm.max_sites} (raise it with --max-sites)"
            )
        version = 1 if old is None else old.version + 1
        now = time.time_ns()
        db.execute(
            "INSERT INTO fleet_maps(fleet, version, updated_ns, map_json) VALUES (?, ?, ?, ?) "
            "ON CONFLICT(fleet) DO UPDATE SET version = excluded.version, "
            "updated_ns = excluded.updated_ns, map_json = excluded.map_json",
            (fleet, version, now, json.dumps(tm.to_dict())),
        )
        db.execute("COMMIT")
        return FleetMap(fleet, version, now, tm), counts
    except TrackMapError as exc:
        raise CommandError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except sqlite3.Error as exc:
        raise CommandError(f"{path}: {exc}") from None
    finally:
        if db.in_transaction:
            db.execute("ROLLBACK")
        db.close()


# -- the operations ---------------------------------------------------------------------------


def _load(path: Path) -> TrackMap:
    from railfbg.detect.trackmap import TrackMap, TrackMapError
    from railfbg.errors import CommandError

    try:
        return TrackMap.load(path)
    except TrackMapError as exc:
        raise CommandError(str(exc)) from None


def _source(args: argparse.Namespace, path: Path | None) -> tuple[TrackMap, str]:
    """The map an operation reads (a file, or ``--db --fleet``) and how to name it."""
    from railfbg.errors import UsageError

    if args.db is None:
        if args.fleet is not None:
            raise UsageError("--fleet needs --db COLLECTOR.sqlite")
        if path is None:
            raise UsageError("give a map file, or --db COLLECTOR.sqlite --fleet NAME")
        return _load(path), str(path)
    if path is not None:
        raise UsageError(f"give a map file ({path}) or --db, not both")
    fleet = _fleet_of(args)
    found = _load_fleet(args.db, fleet)
    return found.map, f"{args.db} fleet {fleet} (version {found.version})"


def _import(args: argparse.Namespace) -> int:
    from railfbg.detect.trackmap import TrackMap, TrackMapError
    from railfbg.errors import CommandError, UsageError

    if (args.output is None) == (args.db is None):
        raise UsageError("give -o MAP.json or --db COLLECTOR.sqlite --fleet NAME (one of them)")
    if args.db is None and (args.fleet is not None or args.create):
        raise UsageError("--fleet and --create go with --db")
    fleet = None if args.db is None else _fleet_of(args)
    kwargs = {} if args.max_sites is None else {"max_sites": args.max_sites}
    try:
        tm = TrackMap.from_assets(args.assets, **kwargs)
    except TrackMapError as exc:
        raise CommandError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if fleet is not None:
        found, counts = import_into_fleet(
            args.db, fleet, tm, create=args.create, max_sites=args.max_sites
        )
        said = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
        print(
            f"{args.db}: fleet {fleet} map version {found.version}, {len(found.map)} sites "
            f"({len(tm)} from {args.assets}: {said or 'none'})"
        )
        return 0
    try:
        tm.save(args.output)
    except OSError as exc:
        raise CommandError(f"{args.output}: cannot write ({exc.strerror or exc})") from None
    print(f"{args.output}: {len(tm)} sites from {args.assets}")
    return 0


COLUMNS = ("chainage_m", "rail", "kind", "source", "runs_seen", "runs_passed", "confidence")


def _rows(tm: TrackMap) -> list[dict[str, Any]]:
    out = []
    for s in tm.sites:
        d = s.to_dict()
        d["confidence"] = round(s.confidence, 3)
        d["peak_log10_g"] = [round(m, 3) for m in s.mean]
        d["spread_log10_g"] = [round(float(v), 3) for v in s.spread()] if s.mean else []
        out.append(d)
    return out


def _show(args: argparse.Namespace) -> int:
    tm, name = _source(args, args.map)
    print(f"{name}: {len(tm)} sites, {tm.runs} runs, {len(tm.defects())} defect sites")
    head = [*COLUMNS, "peak_log10_g"]
    print("  ".join(f"{h:>11}" for h in head))
    for d in _rows(tm):
        cells = [
            f"{d['chainage_m']:11.2f}",
            f"{d['rail'] or '-':>11}",
            f"{d['kind']:>11}",
            f"{d['source']:>11}",
            f"{d['runs_seen']:11d}",
            f"{d['runs_passed']:11d}",
            f"{d['confidence']:11.3f}",
            " ".join(f"{v:.2f}" for v in d["peak_log10_g"]) or "-",
        ]
        print("  ".join(cells))
    return 0


def _export(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError

    tm, _ = _source(args, args.map)
    fmt = args.format or ("json" if args.output and args.output.suffix == ".json" else "csv")
    rows = _rows(tm)
    if fmt == "json":
        text = json.dumps(rows, indent=1)
    else:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow([*COLUMNS, "first_run", "last_run", "peak_log10_g", "spread_log10_g"])
        for d in rows:
            w.writerow(
                [d[c] for c in COLUMNS]
                + [d["first_run"], d["last_run"]]
                + [" ".join(map(str, d["peak_log10_g"])), " ".join(map(str, d["spread_log10_g"]))]
            )
        text = buf.getvalue()
    if args.output is None:
        print(text, end="" if text.endswith("\n") else "\n")
        return 0
    try:
        args.output.write_text(text)
    except OSError as exc:
        raise CommandError(f"{args.output}: cannot write ({exc.strerror or exc})") from None
    return 0


def diff_maps(a: TrackMap, b: TrackMap) -> list[tuple[str, float, str]]:
    """(what, chainage m, detail) for every site added ("+"), removed ("-") or changed ("~",
    kind or source) from map ``a`` to map ``b``, sites matched within ``b``'s tolerance."""
    out = []
    matched: set[int] = set()
    for s in a.sites:
        t = b.near(s.chainage_m, s.rail)
        if t is None or id(t) in matched:
            out.append(("-", s.chainage_m, f"{s.kind} ({s.source})"))
            continue
        matched.add(id(t))
        if (s.kind, s.source) != (t.kind, t.source):
            out.append(("~", t.chainage_m, f"{s.kind} ({s.source}) -> {t.kind} ({t.source})"))
    for t in b.sites:
        if id(t) not in matched:
            out.append(("+", t.chainage_m, f"{t.kind} ({t.source})"))
    return sorted(out, key=lambda r: r[1])


def _diff(args: argparse.Namespace) -> int:
    from railfbg.errors import UsageError

    want = 1 if args.db is not None else 2
    if len(args.maps) != want:
        raise UsageError(
            f"diff A B takes two map files; diff --db DB --fleet F B one (got {len(args.maps)})"
        )
    a, name_a = _source(args, None if args.db is not None else args.maps[0])
    b, name_b = _load(args.maps[-1]), str(args.maps[-1])
    rows = diff_maps(a, b)
    for what, pos, detail in rows:
        print(f"{what} {pos:10.2f}  {detail}")
    print(f"{len(rows)} differences ({name_a} -> {name_b})")
    return 0


def _mark(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError

    tm = _load(args.map)
    if args.what == "known":
        s = tm.mark_known(args.chainage_m, args.rail)
    else:
        cleared = tm.mark_repaired(args.chainage_m, args.rail)
        if cleared is None:
            raise CommandError(
                f"{args.map}: no defect site within {tm.tolerance_m} m of {args.chainage_m} m"
            )
        s = cleared
    tm.save(args.map)
    print(f"{args.map}: site at {s.chainage_m:.2f} m marked {args.what}")
    return 0


def _evaluate_routes(args: argparse.Namespace) -> int:
    from railfbg.detect import routes
    from railfbg.detect.detector import Detector
    from railfbg.detect.rbf import ModelFileError
    from railfbg.errors import CommandError, UsageError
    from railfbg.progress import bar

    if args.history < 0 or args.tests < 1 or args.lines < 1:
        raise UsageError("--history must be >= 0, --tests and --lines >= 1")
    try:
        det = Detector.load(args.model)
    except (FileNotFoundError, ModelFileError) as exc:
        raise CommandError(str(exc)) from None
    n = args.history + args.tests
    lines, drawn = [], []
    show = bar(n * args.lines, "runs")
    for k in range(args.lines):

        def step(i: int, k: int = k) -> None:
            show(k * n + i)

        runs = routes.route_runs(args.history, args.tests, args.seed + k, step, args.physics)
        lines.append(routes.evaluate_routes(det, runs, args.history, struck=args.struck))
        drawn.append(routes.describe(runs[0]))
    result = routes.combine(lines)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "routes.json").write_text(json.dumps(result, indent=1))
    what = (
        f"{args.lines} lines x ({args.history} history + {args.tests} test runs), seed {args.seed}"
        f", {args.physics} physics"
    )
    if args.physics == "randomised":
        what += " (the lines' track and car: " + "; ".join(drawn) + ")"
    what += f"; the map's struck calls: {args.struck}"
    (args.output / "routes.md").write_text(routes.report(result, what))
    routes.plot(result, args.output / "routes.png")
    print((args.output / "routes.md").read_text())
    return 0
