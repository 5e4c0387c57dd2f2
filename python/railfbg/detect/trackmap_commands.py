"""``railfbg trackmap`` (import an asset register, show, export, diff, mark a map) and
``railfbg evaluate-routes`` (the route evaluation of railfbg.detect.routes)."""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``trackmap`` and ``evaluate-routes`` to the ``railfbg`` parser."""
    tm = sub.add_parser(
        "trackmap",
        help="track maps: import an asset register, show, export, diff, mark sites",
        description="Track maps (railfbg.detect.TrackMap, JSON): the sites of a line.",
    )
    ops = tm.add_subparsers(dest="op", metavar="OP", required=True)
    imp = ops.add_parser("import", help="a map from an asset register (CSV chainage_m,kind[,rail])")
    imp.add_argument("assets", type=Path)
    imp.add_argument("-o", "--output", type=Path, required=True, help="map file to write")
    imp.add_argument("--max-sites", type=int, default=None, help="bound on the map's sites")
    imp.set_defaults(handler=_import)
    show = ops.add_parser("show", help="print a map's sites as a table")
    show.add_argument("map", type=Path)
    show.set_defaults(handler=_show)
    exp = ops.add_parser("export", help="write a map's sites as CSV or JSON")
    exp.add_argument("map", type=Path)
    exp.add_argument("-o", "--output", type=Path, default=None, help="file (default: stdout)")
    exp.add_argument(
        "--format", choices=("csv", "json"), default=None, help="default: from the suffix, else csv"
    )
    exp.set_defaults(handler=_export)
    diff = ops.add_parser("diff", help="sites added, removed or changed from map A to map B")
    diff.add_argument("a", type=Path)
    diff.add_argument("b", type=Path)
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
            "and 8 history runs into a track map (empty, marked by an operator, or from the "
            "asset register), and judge the test runs with new defects. Writes routes.md, "
            "routes.json and routes.png."
        ),
    )
    ev.add_argument("-o", "--output", type=Path, required=True, help="report directory")
    ev.add_argument("--model", type=Path, default=None, help="model .npz (default: shipped)")
    ev.add_argument("--history", type=int, default=8, help="history runs (default 8)")
    ev.add_argument("--tests", type=int, default=3, help="test runs with defects (default 3)")
    ev.add_argument("--lines", type=int, default=3, help="lines (seeds) simulated (default 3)")
    ev.add_argument("--seed", type=int, default=0)
    ev.set_defaults(handler=_evaluate_routes)


def _load(path: Path) -> Any:
    from railfbg.detect.trackmap import TrackMap, TrackMapError
    from railfbg.errors import CommandError

    try:
        return TrackMap.load(path)
    except TrackMapError as exc:
        raise CommandError(str(exc)) from None


def _import(args: argparse.Namespace) -> int:
    from railfbg.detect.trackmap import TrackMap, TrackMapError
    from railfbg.errors import CommandError, UsageError

    kwargs = {} if args.max_sites is None else {"max_sites": args.max_sites}
    try:
        tm = TrackMap.from_assets(args.assets, **kwargs)
    except TrackMapError as exc:
        raise CommandError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    try:
        tm.save(args.output)
    except OSError as exc:
        raise CommandError(f"{args.output}: cannot write ({exc.strerror or exc})") from None
    print(f"{args.output}: {len(tm)} sites from {args.assets}")
    return 0


COLUMNS = ("chainage_m", "rail", "kind", "source", "runs_seen", "runs_passed", "confidence")


def _rows(tm: Any) -> list[dict[str, Any]]:
    out = []
    for s in tm.sites:
        d = s.to_dict()
        d["confidence"] = round(s.confidence, 3)
        d["peak_log10_g"] = [round(m, 3) for m in s.mean]
        d["spread_log10_g"] = [round(float(v), 3) for v in s.spread()] if s.mean else []
        out.append(d)
    return out


def _show(args: argparse.Namespace) -> int:
    tm = _load(args.map)
    print(f"{args.map}: {len(tm)} sites, {tm.runs} runs, {len(tm.defects())} defect sites")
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

    tm = _load(args.map)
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


def diff_maps(a: Any, b: Any) -> list[tuple[str, float, str]]:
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
    a, b = _load(args.a), _load(args.b)
    rows = diff_maps(a, b)
    for what, pos, detail in rows:
        print(f"{what} {pos:10.2f}  {detail}")
    print(f"{len(rows)} differences ({args.a} -> {args.b})")
    return 0


def _mark(args: argparse.Namespace) -> int:
    from railfbg.errors import CommandError

    tm = _load(args.map)
    if args.what == "known":
        s = tm.mark_known(args.chainage_m, args.rail)
    else:
        s = tm.mark_repaired(args.chainage_m, args.rail)
        if s is None:
            raise CommandError(
                f"{args.map}: no defect site within {tm.tolerance_m} m of {args.chainage_m} m"
            )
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
    lines = []
    show = bar(n * args.lines, "runs")
    for k in range(args.lines):

        def step(i: int, k: int = k) -> None:
            show(k * n + i)

        runs = routes.route_runs(args.history, args.tests, args.seed + k, step)
        lines.append(routes.evaluate_routes(det, runs, args.history))
    result = routes.combine(lines)
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "routes.json").write_text(json.dumps(result, indent=1))
    what = (
        f"{args.lines} lines x ({args.history} history + {args.tests} test runs), seed {args.seed}"
    )
    (args.output / "routes.md").write_text(routes.report(result, what))
    routes.plot(result, args.output / "routes.png")
    print((args.output / "routes.md").read_text())
    return 0
