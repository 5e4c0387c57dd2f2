"""The house rules of docs/architecture.md, checked on the source: no import cycles between
modules or packages, nothing on the car reaching the bench, the simulator or the wayside's web
server, and one root for every railfbg exception.

The import graph is read with ``ast`` from python/railfbg, not by importing: module-level and
function-level imports both count (a lazy import is still a dependency; it only moves the cost).
``if TYPE_CHECKING:`` imports count too. Dynamic imports by name (cli.py's COMMANDS and EXTENSIONS)
are not seen; cli.py loads the ``commands`` modules by name and none imports it back.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from collections.abc import Iterator
from pathlib import Path

import pytest

import railfbg
from railfbg.errors import RailfbgError

ROOT = Path(railfbg.__file__).resolve().parent

CAR = ("edge", "ingest", "dsp", "detect", "alerts", "vehicle")
"""Packages that run on the car (railfbg run)."""

OFF_CAR = ("testbed", "sim", "dashboard")
"""The bench, the simulator and the wayside's web server: no car package imports them."""

DETECT_OFFLINE = {
    # The detector's offline side (corpus generation, training data, the train/evaluate
    # commands) reads the simulator's results and labels. The car's path (railfbg.detect.detector
    # and what it imports) does not reach them; test_car_entry_points_reach_no_bench_code checks
    # that on the whole closure.
    "railfbg.detect.corpus",
    "railfbg.detect.dataset",
    "railfbg.detect.commands",
    "railfbg.detect.routes",  # the route corpus for track-memory evaluation
}

CAR_ENTRY_POINTS = (
    "railfbg.edge.runtime",
    "railfbg.edge.check",
    "railfbg.edge.commands",
    "railfbg.edge.recording",
    "railfbg.alerts.publisher",
    "railfbg.vehicle.bus",
)


def module_names(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under ``root`` (a package directory)."""
    names: dict[str, Path] = {}
    for path in root.rglob("*.py"):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    # The compiled core is a module too (a leaf: it imports nothing of railfbg's but errors).
    names.setdefault(f"{root.name}._core", root / "_core.pyi")
    return names


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports anywhere in its body (``import a.b``,
    ``from a import b`` where b is a module, ``from a.b import name``, relative forms)."""
    mods = module_names(root)
    top = root.name

    def owner(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        if path.suffix != ".py":
            graph[mod] = set()
            continue
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        out: set[str | None] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                out.update(owner(a.name) for a in node.names if a.name.split(".")[0] == top)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                if source.split(".")[0] != top:
                    continue
                for a in node.names:
                    full = f"{source}.{a.name}"
                    out.add(full if full in mods else owner(source))
        out.discard(None)
        out.discard(mod)
        graph[mod] = {m for m in out if m is not None}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def package_of(mod: str) -> str:
    """``railfbg.edge.pipeline`` -> ``edge``; top-level modules are their own package."""
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for mod, deps in graph.items():
        src = package_of(mod)
        out.setdefault(src, set()).update(package_of(d) for d in deps if package_of(d) != src)
    # railfbg/__init__ holds only the version: importing `railfbg` (for _core) is no dependency
    # on the packages that import it.
    out.pop("railfbg", None)
    for deps in out.values():
        deps.discard("railfbg")
    return out


def closure(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = {start}, [start]
    while todo:
        for w in graph.get(todo.pop(), ()):
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return seen


GRAPH = import_graph(ROOT)


def test_the_graph_sees_what_the_source_imports() -> None:
    # Spot checks that the reader finds module-level, function-level and `from pkg import mod`
    # imports (a reader that found nothing would pass every other test here).
    assert "railfbg.edge.pipeline" in GRAPH["railfbg.edge.runtime"]
    assert "railfbg.vehicle.bus" in GRAPH["railfbg.edge.runtime"]  # inside a method
    assert "railfbg._core" in GRAPH["railfbg.edge.engine"]  # from railfbg import _core
    assert "railfbg.sim.shard" in GRAPH["railfbg.sim.sweep_pool"]


def test_no_module_imports_one_that_imports_it() -> None:
    assert cycles(GRAPH) == []


def test_no_package_imports_one_that_imports_it() -> None:
    assert cycles(package_graph(GRAPH)) == []


@pytest.mark.parametrize("package", CAR)
def test_car_packages_do_not_import_bench_sim_or_dashboard(package: str) -> None:
    bad = sorted(
        f"{mod} -> {dep}"
        for mod, deps in GRAPH.items()
        if package_of(mod) == package and mod not in DETECT_OFFLINE
        for dep in deps
        if package_of(dep) in OFF_CAR
    )
    assert bad == []


@pytest.mark.parametrize("entry", CAR_ENTRY_POINTS)
def test_car_entry_points_reach_no_bench_code(entry: str) -> None:
    reached = closure(GRAPH, entry)
    assert entry in GRAPH
    assert sorted(m for m in reached if package_of(m) in OFF_CAR) == []


def test_the_checks_catch_a_cycle(tmp_path: Path) -> None:
    # The same reader on a small package with a function-level cycle and a package cycle.
    pkg = tmp_path / "pkg"
    (pkg / "a").mkdir(parents=True)
    (pkg / "b").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a" / "__init__.py").write_text("")
    (pkg / "b" / "__init__.py").write_text("")
    (pkg / "a" / "x.py").write_text("def f():\n    from pkg.b import y\n")
    (pkg / "b" / "y.py").write_text("from ..a.z import g\n")
    (pkg / "a" / "z.py").write_text("from pkg.a import x\n")
    graph = import_graph(pkg)
    assert graph["pkg.a.x"] == {"pkg.b.y"}
    assert graph["pkg.b.y"] == {"pkg.a.z"}
    assert cycles(graph) == [["pkg.a.x", "pkg.a.z", "pkg.b.y"]]
    assert cycles(package_graph(graph)) == [["a", "b"]]


def railfbg_modules() -> Iterator[str]:
    """Every importable railfbg module (the package walked, as pkgutil finds it)."""
    yield "railfbg"
    for info in pkgutil.walk_packages(railfbg.__path__, "railfbg."):
        yield info.name


def exception_classes() -> dict[str, type[BaseException]]:
    """Every exception class defined by a railfbg module (by its ``__module__``), found by
    importing each module; a module that cannot import here (an optional dependency) is
    skipped only if that dependency is not railfbg's own."""
    found: dict[str, type[BaseException]] = {}
    for name in railfbg_modules():
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:
            if (exc.name or "").startswith("railfbg"):
                raise
            continue
        for obj in vars(mod).values():
            if (
                inspect.isclass(obj)
                and issubclass(obj, BaseException)
                and obj.__module__.startswith("railfbg")
            ):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_railfbg_exception_is_a_railfbg_error() -> None:
    classes = exception_classes()
    # The walk finds the known ones (so an empty walk cannot pass), from Python and from Rust.
    for known in (
        "railfbg.errors.CommandError",
        "railfbg.detect.rbf.ModelFileError",
        "railfbg.edge.config.ConfigError",
        "railfbg.errors.FrameError",
        "railfbg.ingest.capture.CaptureError",
    ):
        assert known in classes
    assert sorted(n for n, c in classes.items() if not issubclass(c, RailfbgError)) == []


def test_the_core_raises_the_classes_of_railfbg_errors() -> None:
    from railfbg import _core, errors

    for name in ("FrameError", "CalibrationError", "EngineError", "EndOfStream"):
        assert getattr(_core, name) is getattr(errors, name)
    # Still the builtins callers caught before the root existed.
    assert issubclass(errors.FrameError, ValueError)
    assert issubclass(errors.CalibrationError, ValueError)
    assert issubclass(errors.EngineError, RuntimeError)


def test_a_damaged_capture_raises_a_railfbg_error(tmp_path: Path) -> None:
    from railfbg.ingest import read_capture

    bad = tmp_path / "bad.rfbg"
    bad.write_bytes(b"not a capture at all")
    with pytest.raises(RailfbgError, match=r"bad\.rfbg: not a railfbg capture"):
        read_capture(bad)
